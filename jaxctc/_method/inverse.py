"""`inverse_dynamics`: the one entry point of the inverse-dynamics methods (docs/theory.md,
section 4).  It validates the arguments, asks the method for its eager checks and for the options
found from concrete values (`InverseDynamicsMethod.prepare`), runs `method.solve` under one
`jax.jit` per configuration, fills the residuals every method shares and applies ``throw``.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax

from .. import _config, _checks as checks
from .._model import Model, ServoConstraint, validate_servo
from .._simulate import Trajectory
from .._status import raise_on_failure
from .._structure import warn_if_non_minimum_phase
from .base import InverseDynamicsMethod, method_object
from .discretization import Discretization

__all__ = ["inverse_dynamics"]

Array = jax.Array


def _solve(method: InverseDynamicsMethod, model: Model, servo: ServoConstraint, ts, q0, qd0):
    """`method.solve` under one `jax.jit` per configuration (the method's, the model's and the
    task's static fields and callables, the shapes): a second eager call with other values reuses
    the compiled program; under an outer jit / vmap / grad it is inlined.  A method that is not a
    registered pytree (a leaf of itself) runs eagerly."""
    leaves = jax.tree_util.tree_leaves(method)
    if len(leaves) == 1 and leaves[0] is method:
        return _solve_complete(method, model, servo, ts, q0, qd0)
    return _solve_jit(method, model, servo, ts, q0, qd0)


@_config.jit
def _solve_jit(method, model, servo, ts, q0, qd0):
    return _solve_complete(method, model, servo, ts, q0, qd0)


def _solve_complete(method, model, servo, ts, q0, qd0) -> Trajectory:
    """`method.solve` and the fields every method shares, computed here once and not by each
    method: the residuals along the returned history, servo_error = sigma(q[k], t[k]) and
    constraint_error = phi(q[k], t[k]) (one `jax.vmap` over the grid each), and the stats."""
    traj, stats = method.solve(model, servo, ts, q0, qd0)
    servo_error = jax.vmap(servo)(traj.q, traj.t)
    constraint_error = jax.vmap(model.phi)(traj.q, traj.t)
    return dataclasses.replace(traj, servo_error=servo_error, constraint_error=constraint_error, stats=dict(stats))


def inverse_dynamics(
    model: Model,
    servo: ServoConstraint,
    ts: Array,
    q0: Array,
    qd0: Array,
    method: Optional[InverseDynamicsMethod] = None,
    *,
    throw: bool = True,
) -> Trajectory:
    """Inputs u(t) that make the model realise the servo-constraints sigma(q, t) = 0 along ts.

    Arguments:
        model: the `Model` (3.1)-(3.2); servo: the task (3.3), one servo-constraint per input.
        ts: (N,) increasing time grid; q0, qd0: (n,) initial state, consistent with phi and sigma.
        method: an `InverseDynamicsMethod` object carrying its options: `Multipliers()` (4A),
            `Discretization()` (4B, the default when None), `FullyActuated()` (4C),
            `DerivativeArray()` (4D), or your own subclass (e.g.
            ``method=jaxctc.Multipliers(k_alpha=10.0)``); a method name is a TypeError.
        throw: raise `SolverError` (naming the step and the failure) if any step fails
            (eagerly; under a `jax.jit` of yours inside JAX's runtime error); with throw=False
            inspect `Trajectory.status` instead.

    Returns:
        `Trajectory` with u[k] the input acting at ts[k] (and lam[k], q[k], qd[k] at ts[k]),
        status[k] a `jaxctc.Status` code, servo_error sigma(q[k], t[k]) and constraint_error
        phi(q[k], t[k]) along the returned states, stats the method's per-step diagnostics
        (e.g. ``traj.stats["iterations"]``).
    """
    method = Discretization() if method is None else method_object(method)
    if method.float64_required:
        q0, qd0 = checks.warn_float32((q0, qd0), f"inverse_dynamics(method={type(method).__name__})")
    q0, qd0 = checks.state(model, q0, qd0, "inverse_dynamics")
    ts = checks.time_grid(ts, "inverse_dynamics", dtype=q0.dtype, uniform=method.uniform_grid)
    dims = model.dims(q0)
    validate_servo(servo, q0, dims)
    method.check(model, servo, ts, q0, qd0, dims)
    warn_if_non_minimum_phase(model, servo, q0, qd0, ts[0], f"inverse_dynamics(method={type(method).__name__})")
    if method.needs_consistent_start:
        checks.consistent(model, q0, qd0, ts[0], "inverse_dynamics", servo=servo)
    method = method.prepare(model, servo, ts, q0, qd0)
    traj = _solve(method, model, servo, ts, q0, qd0)
    checks.cable_tensions(model, ts, traj.u, f"inverse_dynamics(method={type(method).__name__})")
    if throw:
        raise_on_failure(traj.status, f"inverse_dynamics(method={type(method).__name__})")
    return traj
