"""`inverse_dynamics`: the one entry point of the inverse-dynamics methods (docs/theory.md, section 4).

A method is a small frozen pytree object that carries its options, as a solver in diffrax or
optimistix does: `Multipliers` (4A), `Discretization` (4B), `FullyActuated` (4C),
`DerivativeArray` (4D).  Each subclasses `InverseDynamicsMethod`; `inverse_dynamics` validates the
arguments, asks the method for its own eager checks and for the options it finds from concrete
values (`InverseDynamicsMethod.prepare`), runs `method.solve` under one `jax.jit` per
configuration and applies ``throw``.  A new method plugs in by subclassing, without touching
`inverse_dynamics`.  Only objects are accepted (no method names): the command line keeps its
names and maps them to objects (jaxctc/_cli/_common.py).
"""

from __future__ import annotations

import abc
import dataclasses
from typing import ClassVar, Optional

import jax

from .. import _config, _checks as checks
from .._model import Dims, Model, ServoConstraint, validate_servo
from .._simulate import Trajectory
from .._status import raise_on_failure
from .._structure import warn_if_non_minimum_phase

__all__ = ["InverseDynamicsMethod", "inverse_dynamics", "method_object"]

Array = jax.Array


class InverseDynamicsMethod(abc.ABC):
    """Base of the inverse-dynamics methods taken by `inverse_dynamics`.

    Subclasses are frozen dataclasses registered as pytrees and implement `solve`.  Class
    attributes: `uniform_grid`, whether the method needs a constant step;
    `needs_consistent_start`, whether (q0, qd0) must satisfy phi, phi', sigma, sigma' at ts[0]
    (checked eagerly); `float64_required`, whether float32 data are converted to float64 with a
    warning (the badly conditioned direct-discretization Newton matrix).
    """

    uniform_grid: ClassVar[bool] = False
    needs_consistent_start: ClassVar[bool] = True
    float64_required: ClassVar[bool] = False
    #: the method class `inverse_dynamics` uses when given none: `Discretization`, set by its module
    #: (importing it here would close an import cycle)
    default: ClassVar[Optional[type]] = None

    def check(self, model: Model, servo: ServoConstraint, ts: Array, q0: Array, qd0: Array, dims: Dims) -> None:
        """Eager, method-specific checks on concrete arguments (raise ValueError).  Default: none."""

    def prepare(self, model: Model, servo: ServoConstraint, ts: Array, q0: Array, qd0: Array) -> "InverseDynamicsMethod":
        """Eager, after `check`: the method with the options that are found from concrete values
        filled in (a task structure, relative degrees), so that `solve` needs none and runs under
        one `jax.jit` per configuration.  Called with traced arguments too (under an outer jit):
        then it must leave those options to `solve`'s traced fallback.  Default: self."""
        return self

    @abc.abstractmethod
    def solve(
        self, model: Model, servo: ServoConstraint, ts: Array, q0: Array, qd0: Array
    ) -> tuple[Trajectory, dict[str, Array]]:
        """Pure, jit-able: the `Trajectory` (t, q, qd, u, lam, status; u[k] the input acting at
        ts[k], per-step status) and a dict of per-step diagnostics (stored as `Trajectory.stats`).
        servo_error and constraint_error may be left None: `inverse_dynamics` computes them."""


#: the shipped method classes, as an error message names them
_SHIPPED = "jaxctc.Multipliers(), jaxctc.Discretization(), jaxctc.DerivativeArray(), jaxctc.FullyActuated()"


def method_object(method, where: str = "inverse_dynamics") -> InverseDynamicsMethod:
    """`method` itself if it is an `InverseDynamicsMethod` object; TypeError naming the classes otherwise."""
    return checks.method_instance(method, InverseDynamicsMethod, _SHIPPED, where)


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
            (`jaxctc.jit` under jit); with throw=False inspect `Trajectory.status` instead.

    Returns:
        `Trajectory` with u[k] the input acting at ts[k] (and lam[k], q[k], qd[k] at ts[k]),
        status[k] a `jaxctc.Status` code, servo_error sigma(q[k], t[k]) and constraint_error
        phi(q[k], t[k]) along the returned states, stats the method's per-step diagnostics
        (e.g. ``traj.stats["iterations"]``).
    """
    method = InverseDynamicsMethod.default() if method is None else method_object(method)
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
