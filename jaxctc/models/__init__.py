"""Example models in natural coordinates, each returning a ready-to-run `Example`.

    >>> import jaxctc.models
    >>> jaxctc.models.available()
    ('cartpole', 'crane', 'fivebar', 'planar_arm', 'trolley_crane')
    >>> ex = jaxctc.models.get("crane", m_payload=5.0)

Each model lives in a module of the same name (``jaxctc.models.crane``) holding a function of
the same name (``jaxctc.models.crane.crane(**overrides)``) whose docstring is the model's figure:
coordinates, constraints, inputs, parameter values and where they come from.

Shipped gain-tuning problems on these models (`jaxctc.tune`): `baumgarte_problem`,
`servo_problem`, `crane_servo_problem`, each a `TuningProblem` (``problem.run(steps=...)``).
"""

from __future__ import annotations

from typing import Callable

from ._base import Example, circle_intersection, rest_to_rest, smoothstep9
from . import cartpole, crane, fivebar, planar_arm, trolley_crane
from ._tuning import TuningProblem, baumgarte_problem, crane_servo_problem, servo_problem

__all__ = ["Example", "available", "get", "rest_to_rest", "smoothstep9", "circle_intersection",
           "TuningProblem", "baumgarte_problem", "servo_problem", "crane_servo_problem"]

_REGISTRY: dict[str, Callable[..., Example]] = {
    "cartpole": cartpole.cartpole,
    "crane": crane.crane,
    "fivebar": fivebar.fivebar,
    "planar_arm": planar_arm.planar_arm,
    "trolley_crane": trolley_crane.trolley_crane,
}


def available() -> tuple[str, ...]:
    """Names of the registered example models (sorted)."""
    return tuple(sorted(_REGISTRY))


_BUILT: dict = {}


def get(name: str, **overrides) -> Example:
    """Build example `name` with keyword overrides of its defaults (see the model's docstring).

    The same name and (hashable) overrides return the same `Example` object: its model and task
    functions are then the same Python objects, so jit caches (`closed_loop`'s, `evaluate`'s, a
    user's `jax.jit`) recognise them instead of tracing and compiling again.  Treat an Example
    as read-only (use ``model.replace(params=...)`` for variants).

    Raises:
        ValueError: unknown model name, or an override the model does not accept.
    """
    if name not in _REGISTRY:
        raise ValueError(f"jaxctc.models.get: unknown model {name!r}; available: {list(available())}")
    fn = _REGISTRY[name]
    import inspect

    accepted = [p for p in inspect.signature(fn).parameters]
    bad = [k for k in overrides if k not in accepted]
    if bad:
        raise ValueError(f"jaxctc.models.get: model {name!r} has no option(s) {bad}; options: {accepted}")
    try:
        key = (name, tuple(sorted(overrides.items())))
        hash(key)
    except TypeError:  # an array override: build afresh
        return fn(**overrides)
    if key not in _BUILT:
        _BUILT[key] = fn(**overrides)
    return _BUILT[key]
