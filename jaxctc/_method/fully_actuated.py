"""Inverse dynamics of fully actuated systems, n = m + l (docs/theory.md, section 4C).

With as many geometric and servo-constraints as coordinates, [phi; sigma](q, t) = 0 determines
q(t) by Newton at each time; q' and q'' follow by implicit differentiation of that identity, and
(lam, u) from the square system [phi_q^T, -H] [lam; u] = -C - M q'' of (3.1) (the constrained
analogue of (3.4)-(3.6)).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp

from .. import _checks as checks
from .base import InverseDynamicsMethod
from .._kinematics import levels, time_derivative
from .._numerics.newton import newton
from .._simulate import Trajectory
from .._status import Status

__all__ = ["FullyActuated"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FullyActuated(InverseDynamicsMethod):
    """Newton on ``[phi; sigma](q, t) = 0`` at every time of the grid (docs/theory.md, section 4C).

    Arguments:
        tol, max_iter: Newton tolerance on the scaled residual and iteration bound (static).

    q0 is only the first guess of the position solve (qd0 is not used).  Raises ValueError for
    an underactuated model.
    """

    needs_consistent_start: ClassVar[bool] = False

    tol: float = dataclasses.field(default=1e-10, metadata=dict(static=True))
    max_iter: int = dataclasses.field(default=20, metadata=dict(static=True))

    def check(self, model, servo, ts, q0, qd0, dims) -> None:
        checks.positive_int(self.max_iter, "max_iter", "FullyActuated")
        checks.positive_tol(self.tol, "tol", "FullyActuated")
        if dims.n != dims.m + dims.l:
            raise ValueError(
                f"inverse_dynamics: method=jaxctc.FullyActuated() needs a fully actuated model (n = m + l), got "
                f"n = {dims.n}, m = {dims.m}, l = {dims.l} ({dims.n - dims.m} DoF, {dims.l} inputs); "
                f"use method=jaxctc.DerivativeArray(), jaxctc.Discretization() or jaxctc.Multipliers() for "
                f"underactuated systems"
            )

    def solve(self, model, servo, ts, q0, qd0):
        dims = model.dims(q0)
        tol, max_iter = self.tol, self.max_iter
        def g(q, t):
            return jnp.concatenate([model.phi(q, t), servo(q, t)])

        def at(q_guess, t):
            sol = newton(lambda q: g(q, t), q_guess, tol=tol, max_iter=max_iter)
            q = sol.z
            B = jax.jacfwd(g)(q, t)
            g_t = time_derivative(g)(q, jnp.zeros_like(q), t)
            qd = jnp.linalg.solve(B, -g_t)  # implicit differentiation of g(q(t), t) = 0
            qdd = jnp.linalg.solve(B, -levels(g, q, qd, t).gamma)
            A = B[: dims.m]
            K = jnp.concatenate([A.T, -model.H(q)], axis=1)  # n x (m + l), square
            y = jnp.linalg.solve(K, -model.C(q, qd, t) - model.M(q) @ qdd)
            finite = jnp.all(jnp.isfinite(y)) & jnp.all(jnp.isfinite(qdd))
            status = jnp.where(sol.status != 0, sol.status, jnp.where(finite, Status.SUCCESS, Status.NONFINITE))
            return q, qd, y[: dims.m], y[dims.m :], status.astype(jnp.int32), sol.iterations

        def step(q_prev, t):
            q, qd, lam, u, st, it = at(q_prev, t)
            return q, (q, qd, u, lam, st, it)

        _, (q, qd, u, lam, st, it) = jax.lax.scan(step, q0, ts)
        return Trajectory(t=ts, q=q, qd=qd, u=u, lam=lam, status=st), dict(iterations=it)
