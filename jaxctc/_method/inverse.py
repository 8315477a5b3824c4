"""`inverse_dynamics`: the one entry point of the inverse-dynamics methods (docs/theory.md,
section 4).  It validates the arguments, chooses the method when none is given (the shared rule of
`jaxctc._auto`), asks the method for its eager checks and for the options
found from concrete values (`InverseDynamicsMethod.prepare`), runs `method.solve` under one
`jax.jit` per configuration, fills the residuals every method shares and applies ``throw``.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp

from .. import _config, _checks as checks
from .._model import Model, ServoConstraint, validate_servo
from .._simulate import Trajectory
from .._status import raise_on_failure
from .._structure import warn_if_non_minimum_phase
from .base import InverseDynamicsMethod, method_object

__all__ = ["inverse_dynamics"]

Array = jax.Array


class _Note(str):
    """A string in `Trajectory.stats` (the method's name and the reason for it) that is static
    pytree metadata, not a leaf: `jax.tree_util.tree_map` over a trajectory, a `jax.jit` returning
    it and `jax.vmap` pass it through unchanged."""


jax.tree_util.register_pytree_node(_Note, lambda s: ((), str(s)), lambda text, _: _Note(text))


def _auto_method(model, servo, ts, q0, qd0):
    """method=None: validate what the choice reads (state, grid, task, consistent start), then the
    shared rule `jaxctc._auto.choose` at (q0, qd0, ts[0]).  Returns (method, reason, q0, qd0)."""
    from .._auto import _require_concrete, choose

    _require_concrete("inverse_dynamics(method=None)", model, servo, ts, q0, qd0)
    q0, qd0 = checks.state(model, q0, qd0, "inverse_dynamics")
    ts = checks.time_grid(ts, "inverse_dynamics", dtype=q0.dtype)
    validate_servo(servo, q0, model.dims(q0), "inverse_dynamics")
    checks.consistent(model, q0, qd0, ts[0], "inverse_dynamics", servo=servo)
    method, _, reason = choose(model, servo, q0, qd0, ts[0], where="inverse_dynamics(method=None)")
    return method, reason, q0, qd0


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
    saturated = jnp.zeros(traj.u.shape, bool) if traj.saturated is None else traj.saturated  # no bounds: none held
    return dataclasses.replace(traj, servo_error=servo_error, constraint_error=constraint_error, saturated=saturated,
                               stats=dict(stats))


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
            `Discretization()` (4B), `FullyActuated()` (4C), `DerivativeArray()` (4D), or your
            own subclass (e.g. ``method=jaxctc.Multipliers(k_alpha=10.0)``); a method name is a
            TypeError.  None (default): chosen from `task_structure` at (q0, qd0, ts[0]) by the
            rule `jaxctc.auto_controller` and ``jaxctc evaluate --controller auto`` share
            (docs/theory.md, section 4): `FullyActuated()` for an orthogonal, fully actuated
            task (n = m + l), `Multipliers()` for another orthogonal one, `DerivativeArray()` for
            a tangential or mixed one; a non-minimum-phase task is a ValueError naming the
            unstable eigenvalue.  Needs concrete arguments: under jax.jit / vmap / grad pass a
            method (ValueError otherwise).
        throw: raise `SolverError` (naming the step and the failure) if any step fails
            (eagerly; under a `jax.jit` of yours inside JAX's runtime error); with throw=False
            inspect `Trajectory.status` instead.

    Returns:
        `Trajectory` with u[k] the input acting at ts[k] (and lam[k], q[k], qd[k] at ts[k]),
        status[k] a `jaxctc.Status` code, servo_error sigma(q[k], t[k]) and constraint_error
        phi(q[k], t[k]) along the returned states, stats the method's per-step diagnostics
        (e.g. ``traj.stats["iterations"]``) and, on every call, ``stats["method"]`` (the class
        name of the method that ran) and ``stats["method_reason"]`` (the automatic choice's
        one-line reason, or "given by the caller (method=...)"); both are strings that are
        static pytree metadata (no leaves).
    """
    auto = method is None
    if auto:
        method, reason, q0, qd0 = _auto_method(model, servo, ts, q0, qd0)
    else:
        method, reason = method_object(method), "given by the caller (method=...)"
    if method.float64_required:
        q0, qd0 = checks.warn_float32((q0, qd0), f"inverse_dynamics(method={type(method).__name__})")
    q0, qd0 = checks.state(model, q0, qd0, "inverse_dynamics")
    ts = checks.time_grid(ts, "inverse_dynamics", dtype=q0.dtype, uniform=method.uniform_grid)
    dims = model.dims(q0)
    validate_servo(servo, q0, dims, "inverse_dynamics")
    method.check(model, servo, ts, q0, qd0, dims)
    if not auto:  # the automatic choice has refused a non-minimum-phase task already
        warn_if_non_minimum_phase(model, servo, q0, qd0, ts[0], f"inverse_dynamics(method={type(method).__name__})")
    if method.needs_consistent_start:
        checks.consistent(model, q0, qd0, ts[0], "inverse_dynamics", servo=servo)
    method = method.prepare(model, servo, ts, q0, qd0)
    traj = _solve(method, model, servo, ts, q0, qd0)
    traj = dataclasses.replace(traj, stats={**traj.stats, "method": _Note(type(method).__name__),
                                            "method_reason": _Note(reason)})
    checks.cable_tensions(model, ts, traj.u, f"inverse_dynamics(method={type(method).__name__})")
    if throw:
        raise_on_failure(traj.status, f"inverse_dynamics(method={type(method).__name__})",
                         note=checks.failure_note((("", model),), traj.q))
    return traj
