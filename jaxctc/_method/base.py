"""`InverseDynamicsMethod`: the base of the inverse-dynamics methods (docs/theory.md, section 4);
their entry point is `inverse_dynamics` (`inverse.py`).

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
from typing import ClassVar

import jax

from .. import _checks as checks
from .._model import Dims, Model, ServoConstraint
from .._simulate import Trajectory

__all__ = ["InverseDynamicsMethod", "method_object"]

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
