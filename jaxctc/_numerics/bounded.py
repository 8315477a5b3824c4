"""Box-constrained (and lexicographic) least squares for bounded computed torque control
(docs/theory.md, section "Input bounds: saturation as temporary underactuation"; private).

At the measured state the servo-constraint accelerations are affine in the inputs,
sigma'' - v = G u - r (G = sigma_q N H the coupling matrix of section 4A, r the right-hand side
of its solve, v the stabilised target (3.31)); the unbounded CTC input solves G u* = r.  With
bounds lower <= u <= upper the input is

    u = argmin ||G u - r||^2  subject to  lower <= u <= upper,

or, with a priority order of the rows, the lexicographic minimum: first the error of the first
row, then that of the next subject to keeping the first, and so on.

Method: exact active-set ENUMERATION.  Each input is free, held at its lower or held at its upper
bound: 3^l patterns (81 for l = 4), all solved at once in closed form (the free inputs by the
normal equations of the held-input problem, or by the recursive projector for the lexicographic
order) and the best feasible one kept (smallest objective; lexicographic: compared row by row in
priority order).  It is branch-free (one fixed program under jit and vmap, no iteration count to
choose, no convergence test) and exact: the problem is convex and G nonsingular, so the optimum
is the unique solution of its own pattern.  A fixed-iteration projected Newton would be cheaper
for large l but is only approximately converged at a fixed count, and the systems here have
l <= MAX_INPUTS inputs.  Differentiable almost everywhere: the chosen pattern is piecewise
constant, its closed-form solution smooth.
"""

from __future__ import annotations

import itertools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import small as _small

__all__ = ["box_least_squares", "MAX_INPUTS"]

Array = jax.Array

#: Largest number of inputs for the enumeration (3^6 = 729 patterns).
MAX_INPUTS = 6


def _patterns(l: int) -> np.ndarray:
    """(3^l, l) int: 0 free, 1 held at lower, 2 held at upper; the all-free pattern first."""
    return np.asarray(list(itertools.product((0, 1, 2), repeat=l)), dtype=np.int32).reshape(-1, l)


def _lexicographic(G, r, x, free, order):
    """Per pattern (leading axis): the free inputs that minimise the row errors of G u - r one row
    at a time in `order`, each keeping the previous ones (recursive projector onto the free
    directions that leave the rows so far unchanged)."""
    P = free[:, :, None] * jnp.eye(G.shape[1], dtype=G.dtype)[None] * free[:, None, :]
    for i in order:
        g = G[i]
        a = jnp.einsum("pjk,k->pj", P, g)
        den = jnp.sum(a * a, axis=1)
        upd = den > 1e-12 * jnp.sum(g * g)
        safe = jnp.where(upd, den, 1.0)
        res = r[i] - x @ g
        x = x + jnp.where(upd, res / safe, 0.0)[:, None] * a
        P = P - jnp.where(upd, 1.0 / safe, 0.0)[:, None, None] * a[:, :, None] * a[:, None, :]
    return x


def box_least_squares(
    G: Array, r: Array, u_free: Array, lower: Array, upper: Array, priority: Optional[tuple] = None
) -> tuple[Array, Array]:
    """The bounded input and its saturation mask (module docstring).

    Arguments:
        G: (l, l) coupling matrix (nonsingular); r: (l,) right-hand side (G u* = r).
        u_free: (l,) the unbounded solution u*: returned bitwise when it lies in the box.
        lower, upper: (l,) bounds (-inf / +inf allowed).
        priority: None (least squares of all rows) or a tuple of row indices, highest first
            (static); rows not listed follow in index order.

    Returns:
        (u, saturated): (l,) input within the bounds and (l,) bool, the inputs held at a bound
        (all False when u* is inside).
    """
    l = G.shape[1]
    if l > MAX_INPUTS:
        raise ValueError(f"bounded CTC: at most {MAX_INPUTS} inputs are supported (enumeration of 3^l patterns), got l = {l}")
    pats = jnp.asarray(_patterns(l))
    at_lo, at_up = pats == 1, pats == 2
    free = (pats == 0).astype(G.dtype)
    fin_lo, fin_up = jnp.isfinite(lower), jnp.isfinite(upper)
    lo0, up0 = jnp.where(fin_lo, lower, 0.0), jnp.where(fin_up, upper, 0.0)  # no inf in the arithmetic
    possible = ~jnp.any(at_lo & ~fin_lo, axis=1) & ~jnp.any(at_up & ~fin_up, axis=1)
    x_held = jnp.where(at_lo, lo0, jnp.where(at_up, up0, 0.0))  # (p, l)
    if priority is None:
        c = r[None, :] - x_held @ G.T  # (p, l)
        GtG = G.T @ G
        K = free[:, :, None] * GtG[None] * free[:, None, :] + jax.vmap(jnp.diag)(1.0 - free)
        y = jax.vmap(lambda K_, b_: _small.solve_pivots(K_, b_)[0])(K, free * (c @ G))
        u = x_held + free * y
    else:
        order = tuple(int(i) for i in priority) + tuple(i for i in range(G.shape[0]) if i not in priority)
        u = _lexicographic(G, r, x_held, free, order)
    tol = 1e-12 * (1.0 + jnp.abs(u))
    inside_free = (u >= jnp.where(fin_lo, lo0, -jnp.inf) - tol) & (u <= jnp.where(fin_up, up0, jnp.inf) + tol)
    feasible = possible & jnp.all(inside_free | (free == 0), axis=1) & jnp.all(jnp.isfinite(u), axis=1)
    res = u @ G.T - r[None, :]  # (p, l) servo acceleration errors
    if priority is None:
        k = jnp.argmin(jnp.where(feasible, jnp.sum(res * res, axis=1), jnp.inf))
    else:
        scale = jnp.abs(r) + jnp.abs(G) @ jnp.where(jnp.isfinite(u_free), jnp.abs(u_free), 0.0)
        cand = feasible
        for i in order:
            e = jnp.abs(res[:, i])
            best = jnp.min(jnp.where(cand, e, jnp.inf))
            cand = cand & (e <= best + 1e-10 * scale[i] + jnp.finfo(G.dtype).tiny)
        k = jnp.argmax(cand)
    u_b = jnp.clip(u[k], lower, upper)
    sat = pats[k] != 0
    inside = jnp.all(u_free >= lower) & jnp.all(u_free <= upper)
    return jnp.where(inside, u_free, u_b), jnp.where(inside, jnp.zeros_like(sat), sat)
