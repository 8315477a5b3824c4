"""The registry of the shipped example models: `available` and `get`."""

from __future__ import annotations

import inspect
from typing import Callable

from . import cartpole, crane, fivebar, planar_arm, trolley_crane
from ._base import Example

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
