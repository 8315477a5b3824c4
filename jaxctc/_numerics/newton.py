"""Bounded, scaled, batch-safe Newton for the nonlinear systems of the CTC methods (docs/theory.md, section 4B, 4C).

- Jacobian by forward-mode autodiff (`jax.jacfwd`), never by hand or by finite differences.
- Row and column equilibration of the Jacobian (computed at the first guess and then frozen), so
  the badly scaled direct-discretization matrix (dynamics rows ~ M/h, servo rows ~ h, inputs that
  reach the servo-constraints only through h^4) is solved on a well-scaled system.
- The convergence test is on the *scaled* residual; iterations are bounded; the outcome is an
  integer `Status` (SUCCESS, NOT_CONVERGED, SINGULAR, NONFINITE), never a Python branch, so the
  solve jits and vmaps, and one member of a batch cannot change another's result.
- Differentiable by the implicit function theorem (`jax.lax.custom_root`): reverse mode does one
  transposed linear solve with the Jacobian at the root instead of unrolling the iterations.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp

from .loops import entangle
from .._status import Status

__all__ = ["NewtonSolution", "newton", "equilibrate", "PIVOT_TOL"]

Array = jax.Array

#: A scaled LU pivot smaller than this (relative to the largest) marks the Jacobian singular.
PIVOT_TOL = 1e-14


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NewtonSolution:
    """Result of `newton` (a frozen dataclass pytree).

    Fields:
        z: the solution (or the last iterate when the solve failed).
        status: int32 `Status` code.
        iterations: Newton iterations taken.
        residual: max |R F(z)| (scaled residual) at z.
        rcond: smallest / largest |pivot| of the scaled Jacobian at the last iterate: a cheap
            estimate of the reciprocal condition number after scaling (loss-of-accuracy monitor).
        value, jacobian: F(z) and dF/dz at z, unscaled, as the last iteration evaluated them (for
            monitors: no further pass; not differentiated).
    """

    z: Array
    status: Array
    iterations: Array
    residual: Array
    rcond: Array
    value: Array = None
    jacobian: Array = None


def equilibrate(J: Array) -> tuple[Array, Array]:
    """Row and column scales (r, c) so that diag(r) J diag(c) has entries of order one.

    Columns first (largest entry of each column -> 1), then rows; powers of two so the scaling
    itself introduces no rounding.
    """

    def pow2(x):
        x = jnp.where((x > 0) & jnp.isfinite(x), x, 1.0)
        return jnp.exp2(-jnp.round(jnp.log2(x)))

    c = pow2(jnp.max(jnp.abs(J), axis=0))
    r = pow2(jnp.max(jnp.abs(J * c[None, :]), axis=1))
    return r, c


def _lu_solve_scaled(Js: Array, b: Array) -> tuple[Array, Array]:
    """Solve Js x = b by LU with partial pivoting (LAPACK getrf/getrs); also the pivot ratio
    min |U_jj| / max |U_jj|."""
    lu, piv = jax.scipy.linalg.lu_factor(Js)
    d = jnp.abs(jnp.diag(lu))
    rcond = jnp.min(d) / jnp.maximum(jnp.max(d), jnp.finfo(Js.dtype).tiny)
    return jax.scipy.linalg.lu_solve((lu, piv), b), rcond


def newton(
    F: Callable[[Array], Array],
    z0: Array,
    *,
    tol: float = 1e-10,
    xtol: float = 1e-13,
    max_iter: int = 20,
    scale: bool = True,
) -> NewtonSolution:
    """Solve F(z) = 0 by Newton's method with frozen row/column equilibration.

    Arguments:
        F: residual function R^k -> R^k (may close over arrays; gradients with respect to them are
            taken implicitly at the root).
        z0: initial guess (warm start), (k,).
        tol: tolerance on max |R F(z)|, R the row scales found at z0.
        xtol: relative tolerance on the scaled Newton step; iterations also stop once the step
            stops shrinking (round-off floor) after the residual test passed.
        max_iter: iteration bound (a batched solve runs as long as its slowest member; converged
            members are frozen by the loop's masks).
        scale: equilibrate rows and columns (recommended; False gives the plain Newton matrix).

    Returns:
        `NewtonSolution`.
    """
    return _newton(F, None, z0, tol=tol, xtol=xtol, max_iter=max_iter, scale=scale)


def _value_and_jacfwd(F: Callable[..., Array], argnums=0) -> Callable[..., tuple[Array, Any]]:
    """(*args) -> (F(*args), its `jax.jacfwd` in `argnums`) from one forward-mode pass, one trace
    of F (the primal of the JVPs is F(*args))."""

    def both(*args):
        y = F(*args)
        return y, y

    def fj(*args):
        J, y = jax.jacfwd(both, argnums=argnums, has_aux=True)(*args)
        return y, J

    return fj


def _newton(F, value_and_jac, z0, *, tol=1e-10, xtol=1e-13, max_iter=20, scale=True) -> NewtonSolution:
    """`newton`, with an optional structured ``value_and_jac(z) -> (F(z), dF/dz(z))`` (None: one
    `jax.jacfwd` pass of F, `_value_and_jacfwd`).  Each iterate's residual and Jacobian come from
    one evaluation, so an iteration costs one Jacobian pass: the residual at the new iterate (for
    the convergence test) and the Jacobian there (for the next step) are the same pass, and the
    Jacobian at the first guess serves both the equilibration and the first step.  The iterates,
    tests and statuses are those of the plain loop (Jacobian at z, step, residual at z + dz).
    value_and_jac is used by the forward iterations only; the implicit derivative (custom_root's
    tangent_solve) linearises F itself."""
    z0 = jnp.asarray(z0)
    fj = _value_and_jacfwd(F) if value_and_jac is None else value_and_jac

    def solve(f, guess):
        Fz0, J0 = fj(guess)
        if scale:
            r, c = equilibrate(J0)
        else:
            r = jnp.ones(guess.shape[0], guess.dtype)
            c = r

        def res_norm(Fz):
            return jnp.max(jnp.abs(r * Fz))

        def cond(state):
            return (state[3] < max_iter) & ~state[5]

        def body(state):
            z, Fz, J, k, _, _, prev_step = state
            dz, rc = _lu_solve_scaled(r[:, None] * J * c[None, :], -r * Fz)
            z_new = z + c * dz
            F_new, J_new = fj(z_new)
            step = jnp.max(jnp.abs(dz))
            bad = ~jnp.all(jnp.isfinite(z_new)) | ~jnp.all(jnp.isfinite(F_new)) | (rc < PIVOT_TOL)
            # Converged: residual small AND the step has reached round-off level (tiny, or no
            # longer shrinking quadratically).  Polishing past the residual test matters here:
            # inputs that reach sigma only through h^4 are resolved by the step, not the residual.
            small = res_norm(F_new) <= tol
            done = bad | (small & ((step <= xtol * (1.0 + jnp.max(jnp.abs(z_new / c)))) | (step > 0.5 * prev_step)))
            z_new = jnp.where(bad, z, z_new)  # keep the last good iterate
            F_new = jnp.where(bad, Fz, F_new)
            J_new = jnp.where(bad, J, J_new)
            return z_new, F_new, J_new, k + 1, rc, done, step

        one = jnp.ones((), guess.dtype)
        init = (guess, Fz0, J0, jnp.asarray(0), one, jnp.asarray(False), jnp.asarray(jnp.inf, guess.dtype))
        init = entangle(init, guess, Fz0, J0)  # batched as the iterations will be: vmap traces the body once
        z, Fz, Jz, k, rc, _, _ = jax.lax.while_loop(cond, body, init)
        resid = res_norm(Fz)
        # Fz is F(z) (the residual is carried with its iterate)
        finite = jnp.all(jnp.isfinite(z)) & jnp.all(jnp.isfinite(Fz)) & jnp.isfinite(resid)
        # A singular Jacobian is reported even when the residual is small: the root is then not
        # isolated (e.g. redundant constraints leave the multipliers undetermined).
        status = jnp.where(
            ~finite,
            Status.NONFINITE,
            jnp.where(rc < PIVOT_TOL, Status.SINGULAR, jnp.where(resid <= tol, Status.SUCCESS, Status.NOT_CONVERGED)),
        )
        # a non-finite first guess or residual
        status = jnp.where(jnp.all(jnp.isfinite(Fz0)) & jnp.all(jnp.isfinite(guess)), status, Status.NONFINITE)
        # aux leaves of custom_root must be floating point: its JVP rule builds aux tangents with
        # zeros_like, which for integer leaves is not the float0 JAX expects (grad would fail).
        return z, (status.astype(z.dtype), k.astype(z.dtype), resid, rc, Fz, Jz)

    def tangent_solve(g, y):
        # implicit function theorem: one linear solve with the Jacobian at the root, on the same
        # equilibrated system as the forward iterations (the raw matrix can be ill-conditioned)
        J = jax.jacfwd(g)(y)
        if scale:
            r, c = equilibrate(J)
            return c * jnp.linalg.solve(r[:, None] * J * c[None, :], r * y)
        return jnp.linalg.solve(J, y)

    z, (status, k, resid, rc, Fz, Jz) = jax.lax.custom_root(F, z0, solve, tangent_solve, has_aux=True)
    status = jax.lax.stop_gradient(status).astype(jnp.int32)
    k = jax.lax.stop_gradient(k).astype(jnp.asarray(0).dtype)
    Fz, Jz = jax.lax.stop_gradient(Fz), jax.lax.stop_gradient(Jz)
    return NewtonSolution(z, status, k, resid, rc, Fz, Jz)
