"""`inverse_dynamics`: the one entry point of the inverse-dynamics methods (docs/theory.md, section 4).

A method is a small frozen pytree object that carries its options, as a solver in diffrax or
optimistix does: `Multipliers` (4A), `Discretization` (4B), `FullyActuated` (4C),
`DerivativeArray` (4D).  Each subclasses `InverseDynamicsMethod`; `inverse_dynamics` validates the
arguments, asks the method for its own eager checks and for the options it finds from concrete
values (`InverseDynamicsMethod.prepare`), runs `method.solve` under one `jax.jit` per
configuration and applies ``throw``.  A new method plugs in by subclassing, without touching
`inverse_dynamics`.  The names "multipliers", "discretization", "newton" and "derivative_array"
stay accepted as shorthands for the default objects (keyword options then go to the method's
constructor).
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any, ClassVar, Union

import jax

from .. import _config, _checks as checks
from .._model import Dims, Model, ServoConstraint, validate_servo
from .._simulate import Trajectory
from .._status import raise_on_failure
from .._structure import warn_if_non_minimum_phase

__all__ = ["InverseDynamicsMethod", "inverse_dynamics", "method_from"]

Array = jax.Array


class InverseDynamicsMethod(abc.ABC):
    """Base of the inverse-dynamics methods taken by `inverse_dynamics`.

    Subclasses are frozen dataclasses registered as pytrees and implement `solve`.  Class
    attributes: `name`, the shorthand string accepted by `inverse_dynamics` (empty: none);
    `uniform_grid`, whether the method needs a constant step; `needs_consistent_start`, whether
    (q0, qd0) must satisfy phi, phi', sigma, sigma' at ts[0] (checked eagerly);
    `float64_required`, whether float32 data are converted to float64 with a warning (the
    badly conditioned direct-discretization Newton matrix).
    """

    name: ClassVar[str] = ""
    uniform_grid: ClassVar[bool] = False
    needs_consistent_start: ClassVar[bool] = True
    float64_required: ClassVar[bool] = False
    _registry: ClassVar[dict[str, type]] = {}

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if cls.__dict__.get("name"):
            InverseDynamicsMethod._registry[cls.name] = cls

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
        """Pure, jit-able: the `Trajectory` (u[k] the input acting at ts[k], per-step status) and a
        dict of per-step diagnostics (stored as `Trajectory.stats`)."""


def method_from(method: Union[str, InverseDynamicsMethod], options: dict[str, Any]) -> InverseDynamicsMethod:
    """The method object for `inverse_dynamics`: `method` itself, or the default object named by
    the shorthand string, built with `options`."""
    if isinstance(method, InverseDynamicsMethod):
        if options:
            raise TypeError(
                f"inverse_dynamics: options {sorted(options)} are given both as keywords and through the "
                f"method object {type(method).__name__}; set them on the object"
            )
        return method
    registry = InverseDynamicsMethod._registry
    if method not in registry:
        raise ValueError(
            f"inverse_dynamics: method must be one of {tuple(sorted(registry))} or a "
            f"jaxctc.InverseDynamicsMethod, got {method!r}"
        )
    cls = registry[method]
    fields = {f.name for f in dataclasses.fields(cls)}
    bad = sorted(set(options) - fields)
    if bad:
        raise TypeError(f"inverse_dynamics: method={method!r} takes no option(s) {bad}; its options: {sorted(fields)}")
    return cls(**options)


def _solve(method: InverseDynamicsMethod, model: Model, servo: ServoConstraint, ts, q0, qd0):
    """`method.solve` under one `jax.jit` per configuration (the method's, the model's and the
    task's static fields and callables, the shapes): a second eager call with other values reuses
    the compiled program; under an outer jit / vmap / grad it is inlined.  A method that is not a
    registered pytree (a leaf of itself) runs eagerly."""
    leaves = jax.tree_util.tree_leaves(method)
    if len(leaves) == 1 and leaves[0] is method:
        return method.solve(model, servo, ts, q0, qd0)
    return _solve_jit(method, model, servo, ts, q0, qd0)


@_config.jit
def _solve_jit(method, model, servo, ts, q0, qd0):
    return method.solve(model, servo, ts, q0, qd0)


def inverse_dynamics(
    model: Model,
    servo: ServoConstraint,
    ts: Array,
    q0: Array,
    qd0: Array,
    *,
    method: Union[str, InverseDynamicsMethod] = "discretization",
    throw: bool = True,
    return_info: bool = False,
    **options,
) -> Trajectory:
    """Inputs u(t) that make the model realise the servo-constraints sigma(q, t) = 0 along ts.

    Arguments:
        model: the `Model` (3.1)-(3.2); servo: the task (3.3), one servo-constraint per input.
        ts: (N,) increasing time grid; q0, qd0: (n,) initial state, consistent with phi and sigma.
        method: an `InverseDynamicsMethod` object (`Multipliers`, `Discretization`,
            `FullyActuated`, `DerivativeArray`, or your own), or the shorthand "multipliers",
            "discretization", "newton" (fully actuated) or "derivative_array" for the default
            object; with a shorthand, `**options` are passed to its constructor (e.g.
            ``method="multipliers", k_alpha=10.0``).
        throw: raise `SolverError` (naming the step and the failure) if any step fails
            (`jaxctc.jit` under jit); with throw=False inspect `Trajectory.status` instead.
        return_info: also return ``trajectory.stats`` (kept for older code: the same dict).

    Returns:
        `Trajectory` with u[k] the input acting at ts[k] (and lam[k], q[k], qd[k] at ts[k]),
        status[k] a `jaxctc.Status` code, stats the method's per-step diagnostics.
    """
    method = method_from(method, options)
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
    traj, stats = _solve(method, model, servo, ts, q0, qd0)
    traj = dataclasses.replace(traj, stats=dict(stats))
    checks.cable_tensions(model, ts, traj.u, f"inverse_dynamics(method={type(method).__name__})")
    if throw:
        raise_on_failure(traj.status, f"inverse_dynamics(method={type(method).__name__})")
    return (traj, traj.stats) if return_info else traj
