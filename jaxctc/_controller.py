"""The controller protocol of `closed_loop`, `evaluate` and `tune` (docs/theory.md, section 5).

A controller is a small frozen pytree (a `dataclasses.dataclass` registered with
`jax.tree_util.register_dataclass`) that subclasses `Controller`: gains and models are leaves, so
they batch with `jax.vmap` and differentiate with `jax.grad`; options that change the traced
program are static fields.  `closed_loop` relies on this protocol only, so a new controller plugs
in without touching the loop.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any

import jax

from ._model import ServoConstraint

__all__ = ["Controller", "ControlOutput"]

Array = jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ControlOutput:
    """What `Controller.step` returns: the input for the coming sample, the new controller state,
    and an int32 `jaxctc.Status` (0 = success), optionally `saturated`: (l,) bool, the inputs
    held at a bound (None, the default: none; docs/theory.md, section "Input bounds: saturation as
    temporary underactuation").  A frozen dataclass pytree (read the fields by name: ``out.u``,
    ``out.state``, ``out.status``, ``out.saturated``)."""

    u: Array
    state: Any
    status: Array
    saturated: Any = None


class Controller(abc.ABC):
    """A sampled feedback controller for `closed_loop`.

    Subclasses provide a `servo` attribute (the task, a `ServoConstraint`: `closed_loop` records
    sigma(q, t) of it at the true state), `init` and `step`; `check` is optional.
    """

    servo: ServoConstraint

    @abc.abstractmethod
    def init(self, q0: Array, qd0: Array, t0) -> Any:
        """The controller state before the first sample (a pytree; ``()`` if none)."""

    @abc.abstractmethod
    def step(self, state: Any, q: Array, qd: Array, t, dt) -> ControlOutput:
        """The input for [t, t + dt) from the measured state (q, qd) at time t.  Pure and
        jit-able: no Python branching on traced values; failures go into the status."""

    def check(self, q0: Array, qd0: Array, t0, dt) -> None:
        """Eager checks before a run, on concrete values (raise ValueError with a clear message
        when the controller cannot work for this start or sample time).  Default: none."""
