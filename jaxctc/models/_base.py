"""The `Example` container and the smooth rest-to-rest reference shared by the example models."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Optional

import jax
import jax.numpy as jnp

from .._model import Model, ServoConstraint
from ..natural import Mechanism

__all__ = ["Example", "smoothstep9", "rest_to_rest", "CLI_DEFAULT_KEYS"]

#: keys of `Example.cli_defaults` (each optional; the command line has a fallback for each)
CLI_DEFAULT_KEYS = ("disturbance", "noise", "horizon", "dt", "gains")

Array = jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class Example:
    """A ready-to-run example: model, default task and consistent initial state.

    Fields:
        name: registry name.
        model: the `jaxctc.Model` (3.1)-(3.2).
        servo: the default task, a `jaxctc.ServoConstraint` (3.3).
        q0, qd0: (n,) initial state ON the default reference at t = 0: phi = phi' = 0 and
            sigma = sigma' = 0 (to round-off).
        t_final: suggested horizon in seconds (the reference motion ends before it).
        tasks: {name: ServoConstraint}, alternative task forms (the default is one of them).
        mechanism: the `jaxctc.natural.Mechanism` that built the model (for drawings:
            ``mechanism.drawing()``).
        description: one paragraph: what it is, its inputs and task.
        extras: model-specific extras (e.g. selector matrices, closed-form exact inputs).
        structure: {task name: {"relative_degree": (r_1, ..., r_l), "realisation": "orthogonal" |
            "tangential" | "mixed"}}, the `jaxctc.task_structure` of each task at (q0, qd0, 0)
            stored as static metadata (no compilation to read it; tests/test_cli.py checks it
            against `jaxctc.task_structure`).  `jaxctc models` prints it and
            ``jaxctc evaluate --controller auto`` chooses from it (docs/theory.md, section 4D).
        cli_defaults: the command line's defaults for this model (`CLI_DEFAULT_KEYS`):
            "disturbance" and "noise" (std, generalised force / measurement), "horizon" and "dt"
            (s; horizon default: t_final) and "gains" ({controller: {gain name: value}}, controller
            "lagrange", "derivative_array" or "discretization"), chosen so that
            ``jaxctc evaluate --model NAME`` with defaults succeeds.  The settling threshold is
            not per model: `jaxctc.DEFAULT_SETTLE_TOL`.
    """

    name: str
    model: Model
    servo: ServoConstraint
    q0: Array
    qd0: Array
    t_final: float
    tasks: Mapping[str, ServoConstraint]
    mechanism: Optional[Mechanism] = None
    description: str = ""
    extras: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    structure: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)
    cli_defaults: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def replace(self, **changes) -> "Example":
        """A copy with some fields replaced."""
        return dataclasses.replace(self, **changes)

    def task_info(self, task: Optional[str] = None) -> Mapping[str, Any]:
        """The stored `structure` entry of task `task` (default: the default task), plus
        "controller": the one ``--controller auto`` picks ("lagrange" for an orthogonal
        realisation, "derivative_array" otherwise) and "why" (one line)."""
        name = self.default_task if task is None else task
        if name not in self.structure:
            raise ValueError(f"Example {self.name!r}: no stored structure for task {name!r}; tasks: {list(self.tasks)}")
        return task_info(self.structure[name])

    @property
    def default_task(self) -> str:
        """Name of the default task (the entry of `tasks` that is `servo`)."""
        for k, v in self.tasks.items():
            if v is self.servo:
                return k
        return "custom"

    @property
    def dims(self):
        """`jaxctc.Dims` (n, m, l) of the model at q0."""
        return self.model.dims(self.q0)


def task_info(entry: Mapping[str, Any]) -> dict:
    """A `Example.structure` entry plus "controller", the one ``--controller auto`` picks
    ("lagrange" for an orthogonal realisation, "derivative_array" otherwise), and "why" (one line)."""
    info = dict(entry)
    rd = tuple(info["relative_degree"])
    if info["realisation"] == "orthogonal":
        info["controller"] = "lagrange"
        info["why"] = f"orthogonal realisation, relative degrees {rd}: acceleration-level CTC applies"
    else:
        info["controller"] = "derivative_array"
        info["why"] = (f"{info['realisation']} realisation, relative degrees {rd}: sigma_q N H is singular, "
                       "LagrangeCTC cannot produce the input")
    return info


def smoothstep9(tau: Array) -> Array:
    """s(tau) = 126 tau^5 - 420 tau^6 + 540 tau^7 - 315 tau^8 + 70 tau^9 on [0, 1], clamped outside.

    s(0) = 0, s(1) = 1 and the derivatives 1..4 vanish at both ends, so a motion built from it is
    C^4 (rest to rest, with zero jerk and snap at the ends): 4 derivatives, as needed by a
    relative-degree-4 (non-collocated crane) output.
    """
    x = jnp.minimum(1.0, jnp.maximum(0.0, tau))  # jnp.clip's arithmetic, without its jitted wrapper
    return x**5 * (126.0 + x * (-420.0 + x * (540.0 + x * (-315.0 + 70.0 * x))))


def rest_to_rest(t, start: Array, target: Array, T) -> Array:
    """Point-to-point reference p(t) = start + (target - start) s(t / T), s = `smoothstep9`.

    Arguments:
        t: time (scalar); the motion starts at t = 0 and ends at t = T, constant outside.
        start, target: (k,) arrays.
        T: duration > 0.
    Returns:
        (k,) array.  Differentiate in t with jax.jvp / jax.jacfwd (C^4 everywhere).
    """
    start = jnp.asarray(start)
    target = jnp.asarray(target)
    return start + (target - start) * smoothstep9(t / T)


def circle_intersection(c1: Array, r1, c2: Array, r2, side: float = 1.0) -> Array:
    """The point p with |p - c1| = r1 and |p - c2| = r2 on the side sign(cross(c2 - c1, p - c1)) = side.

    Used for closed-form inverse kinematics of two-bar chains (initial states).  NaN when the
    circles do not intersect (target out of reach).
    """
    c1 = jnp.asarray(c1)
    c2 = jnp.asarray(c2)
    v = c2 - c1
    dist = jnp.sqrt(jnp.sum(v * v))
    e = v / dist
    a = (r1**2 - r2**2 + dist**2) / (2.0 * dist)
    h = jnp.sqrt(r1**2 - a**2)
    return c1 + a * e + side * h * jnp.stack([-e[1], e[0]])
