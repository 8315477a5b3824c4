"""Per-task saturation metrics of `jaxctc.evaluate` (docs/theory.md, section "Input bounds:
saturation as temporary underactuation"): functions of one task's `Trajectory`, computed inside
the jitted chunk like the other `METRICS`."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from .._trajectory import Trajectory

__all__ = ["SATURATION_METRICS"]

Array = jax.Array


def _held(r: Trajectory) -> Array:
    """(N, l) bool: the inputs held at a bound (all False when the history records none)."""
    return jnp.zeros(r.u.shape, bool) if r.saturated is None else r.saturated


def _saturated_share(r: Trajectory, tol) -> Array:
    return jnp.mean(_held(r).astype(r.u.dtype), axis=0)


def _u_min(r: Trajectory, tol) -> Array:
    return jnp.min(r.u, axis=0)


def _servo_max_saturated(r: Trajectory, tol) -> Array:
    held = jnp.any(_held(r), axis=-1)
    norm = jnp.sqrt(jnp.sum(r.servo_error**2, axis=-1))
    return jnp.max(jnp.where(held, norm, 0.0), initial=0.0)


#: name -> (function of (rollout, settle_tol), description), merged into `METRICS`.
SATURATION_METRICS: dict[str, tuple[Callable, str]] = {
    "saturated_share": (_saturated_share, "share of samples at which input i is held at a bound "
                                          "(jaxctc.InputBounds), (l,); zeros without bounds"),
    "u_min": (_u_min, "min over time of u_i per input, (l,): the smallest cable tension"),
    "servo_max_saturated": (_servo_max_saturated, "max of |sigma(q, t)| over the samples with an input held at a "
                                                  "bound (0: none)"),
}
