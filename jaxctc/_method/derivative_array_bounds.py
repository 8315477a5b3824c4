"""Input bounds for `DerivativeArrayCTC` (docs/theory.md, section "Input bounds: saturation as
temporary underactuation", *The higher-order law*; private).

The controller's array at the measured (q, q') has the unknowns y = (X, u^(0), u^(1..r-2)) with
X = (q^(2..r), lam^(0..r-2)), and the rows: E (the dynamics (3.1) and the stabilised constraints
(3.27), differentiated: as many rows as X has entries, the block hyper-matrices of section 4A) and
the servo rows, first per output i its stabilised law L_i = sigma_i^(r_i) + sum_p K_ip sigma_i^(p)
(the highest servo derivative at the sample), then that law differentiated when r_i < r.

With the input derivatives u^(1..r-2) held (the zero-order hold has none: the closure keeps them
at their solved, minimum-norm values), a change du of u^(0) moves X by dX = -E_X^-1 E_u du and the
laws by  dL = (L_u - L_X E_X^-1 E_u) du = G du,  the (l, l) map from u^(0) to the highest servo
derivatives, read off the array's Jacobian at the unbounded solution y*.  The bounded input is the
box-constrained (or lexicographic) least squares of `jaxctc._numerics.bounded` on
L(y*) + G (u - u*):  G u - r with r = G u* - L(y*).  For r_i = 2 for all outputs the laws are
affine in u^(0) and this is exactly the bounded `LagrangeCTC` step; for r_i > 2 they are not
(q^(3..) depend on q'' quadratically through the derivatives of M and C), and G is their
linearisation at the unbounded solution: first order in the size of the saturation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._numerics.bounded import box_least_squares

__all__ = ["bounded_input"]

Array = jax.Array


def law_rows(lay, rdeg) -> list:
    """Row indices of the laws L_i (k = 0) among the controller array's rows (after the
    n(r-1) + m(r-1) dynamics and constraint rows; output i has r - r_i + 1 servo rows)."""
    start = (lay.r - 1) * (lay.n + lay.m)
    rows, at = [], start
    for ri in rdeg:
        rows.append(at)
        at += lay.r - ri + 1
    return rows


def bounded_input(F, args, y, lay, rdeg, bounds, priority) -> tuple[Array, Array]:
    """(u, saturated): the bounded u^(0) and its (l,) mask at the unbounded solution y (module
    docstring); bitwise the unbounded u^(0) when that lies within the bounds."""
    a, b = lay.u_cols  # X = y[:a], u^(0) = y[a:b]
    u_star = y[a:b]
    f = lambda x, u: F(jnp.concatenate([x, u, y[b:]]), args)  # noqa: E731
    res = F(y, args)
    J_x, J_u = jax.jacfwd(f, argnums=(0, 1))(y[:a], u_star)
    rows = jnp.asarray(law_rows(lay, rdeg))
    G = J_u[rows] - J_x[rows] @ jnp.linalg.solve(J_x[:a], J_u[:a])  # E_X square: a rows, a columns
    lower, upper = bounds.arrays(lay.l)
    return box_least_squares(G, G @ u_star - res[rows], u_star, lower.astype(y.dtype), upper.astype(y.dtype), priority)
