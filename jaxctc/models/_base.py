"""The `Example` container and the smooth rest-to-rest reference shared by the example models."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Optional

import jax
import jax.numpy as jnp

from .._model import Model, ServoConstraint
from ..natural import Mechanism

__all__ = ["Example", "smoothstep9", "rest_to_rest"]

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

    def replace(self, **changes) -> "Example":
        """A copy with some fields replaced."""
        return dataclasses.replace(self, **changes)

    @property
    def dims(self):
        """`jaxctc.Dims` (n, m, l) of the model at q0."""
        return self.model.dims(self.q0)


def smoothstep9(tau: Array) -> Array:
    """s(tau) = 126 tau^5 - 420 tau^6 + 540 tau^7 - 315 tau^8 + 70 tau^9 on [0, 1], clamped outside.

    s(0) = 0, s(1) = 1 and the derivatives 1..4 vanish at both ends, so a motion built from it is
    C^4 (rest to rest, with zero jerk and snap at the ends): 4 derivatives, as needed by a
    relative-degree-4 (non-collocated crane) output.
    """
    x = jnp.clip(tau, 0.0, 1.0)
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
