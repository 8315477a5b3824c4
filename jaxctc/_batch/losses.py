"""Per-task losses of a closed-loop `Trajectory` for gradient tuning (docs/theory.md, section 5).

Each loss is a function loss(rollout) -> scalar of one task's `Trajectory`; `jaxctc.tune` takes the
masked batch mean over a task set.  `tracking_loss` (servo error sigma (3.3)),
`constraint_drift_loss` (phi (3.2)), `effort_loss` (u, optionally about a reference) and
`input_rate_loss` ((u[k+1] - u[k]) / dt) are time means; `weighted(...)` combines them.  Any
callable loss(rollout) -> scalar works in `tune`.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from .._simulate import Trajectory

__all__ = ["tracking_loss", "constraint_drift_loss", "effort_loss", "input_rate_loss", "weighted"]

Array = jax.Array


def _time_mean(x: Array) -> Array:
    """Mean over the time axis (axis 0) of a per-step quantity."""
    return jnp.mean(x, axis=0)


def tracking_loss(rollout: Trajectory, weights=None) -> Array:
    """Time-mean weighted squared servo error: mean_k sum_i w_i sigma_i(q_k, t_k)^2 (3.3).

    Arguments:
        rollout: a `Trajectory` (one task).
        weights: None (all ones), an (l,) vector or an (l, l) matrix W (then sigma^T W sigma).
    Returns:
        scalar.
    """
    e = rollout.servo_error
    if weights is None:
        per = jnp.sum(e * e, axis=-1)
    else:
        w = jnp.asarray(weights, e.dtype)
        per = jnp.einsum("ki,ij,kj->k", e, w, e) if w.ndim == 2 else jnp.sum(w * e * e, axis=-1)
    return _time_mean(per)


def constraint_drift_loss(rollout: Trajectory, weights=None) -> Array:
    """Time-mean squared geometric constraint drift mean_k sum_j w_j phi_j(q_k, t_k)^2 (3.2).

    Arguments:
        rollout: a `Trajectory`; weights: None or (m,).
    Returns:
        scalar.
    """
    c = rollout.constraint_error
    w = 1.0 if weights is None else jnp.asarray(weights, c.dtype)
    return _time_mean(jnp.sum(w * c * c, axis=-1))


def effort_loss(rollout: Trajectory, weights=None, u_ref=None) -> Array:
    """Time-mean weighted squared input mean_k sum_i w_i (u_i - u_ref_i)^2.

    Arguments:
        rollout: a `Trajectory`; weights: None or (l,).
        u_ref: None (zero), an (l,) array, or "mean" (the rollout's own time-mean input, i.e. the
            input variance: penalises effort beyond the static load, e.g. gravity compensation).
    Returns:
        scalar.
    """
    u = rollout.u
    if isinstance(u_ref, str):
        if u_ref != "mean":
            raise ValueError(f"effort_loss: u_ref must be None, an array or 'mean', got {u_ref!r}")
        u = u - jnp.mean(u, axis=0, keepdims=True)
    elif u_ref is not None:
        u = u - jnp.asarray(u_ref, u.dtype)
    w = 1.0 if weights is None else jnp.asarray(weights, u.dtype)
    return _time_mean(jnp.sum(w * u * u, axis=-1))


def input_rate_loss(rollout: Trajectory, weights=None) -> Array:
    """Time-mean weighted squared input rate mean_k sum_i w_i ((u_i[k+1] - u_i[k]) / dt_k)^2.

    Penalises aggressive gains (chattering, large jumps of the zero-order-held input).

    Arguments:
        rollout: a `Trajectory` (N >= 2 samples); weights: None or (l,).
    Returns:
        scalar.
    """
    du = jnp.diff(rollout.u, axis=0) / jnp.diff(rollout.t)[:, None]
    w = 1.0 if weights is None else jnp.asarray(weights, du.dtype)
    return _time_mean(jnp.sum(w * du * du, axis=-1))


class _Weighted:
    """sum_i w_i loss_i(rollout): hashable (jit caches on the terms)."""

    def __init__(self, terms):
        self.terms = tuple((float(w), fn) for w, fn in terms)

    def __call__(self, rollout):
        total = 0.0
        for w, fn in self.terms:
            total = total + w * fn(rollout)
        return total

    def __hash__(self):
        return hash(self.terms)

    def __eq__(self, other):
        return isinstance(other, _Weighted) and self.terms == other.terms

    def __repr__(self):
        return " + ".join(f"{w:g} * {getattr(fn, '__name__', repr(fn))}" for w, fn in self.terms)


def weighted(*terms, **options) -> Callable[[Trajectory], Array]:
    """Weighted sum of losses: ``weighted((1.0, tracking_loss), (1e-6, input_rate_loss))``.

    Arguments:
        terms: (weight, loss) pairs; a loss is any callable loss(rollout) -> scalar (use
            `functools.partial` for options, e.g. ``partial(effort_loss, u_ref="mean")``).
    Returns:
        callable loss(rollout) -> scalar.
    """
    if options:
        raise TypeError(f"weighted: unexpected keyword arguments {sorted(options)}; pass (weight, loss) pairs")
    if not terms:
        raise ValueError("weighted: give at least one (weight, loss) pair")
    for t in terms:
        if not (isinstance(t, tuple) and len(t) == 2 and callable(t[1])):
            raise TypeError(f"weighted: each term must be a (weight, loss) pair, got {t!r}")
    return _Weighted(terms)
