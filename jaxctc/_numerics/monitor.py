"""The accuracy monitor of the direct discretization (docs/theory.md, section 4B): estimates of
the error of sampled inputs from their differences (truncation) and their high-frequency content
(round-off noise)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["input_error_estimate", "MONITOR_WINDOW"]

Array = jax.Array


def _stencil(u: Array, weights) -> Array:
    """sum_i w_i u[k - c + i] along axis 0 (c the centre of the stencil), edge-padded to len(u)."""
    c = (len(weights) - 1) // 2
    up = jnp.pad(u, [(c, len(weights) - 1 - c)] + [(0, 0)] * (u.ndim - 1), mode="edge")
    N = u.shape[0]
    return sum(w * up[i : i + N] for i, w in enumerate(weights))


def input_error_estimate(u: Array, scheme: str) -> tuple[Array, Array]:
    """Estimated error of sampled inputs u (N, l): (truncation, noise), each (N, l).

    Truncation, the leading error term of the scheme from the differences of u:
    |u_{k+1} - u_{k-1}| / 2 (about h |u'|, the lag uncertainty of an aligned input) for backward
    Euler (order 1); |u_{k+1} - 2 u_k + u_{k-1}| (about h^2 |u''|) for BDF2 (order 2).  Noise,
    the high-frequency content |D4 u| / 16 (4th difference): O(h^4) for a smooth u, about the
    standard deviation of round-off noise in u (docs/theory.md, section 4B).  The truncation
    and noise estimates are spread by a sliding maximum over ``MONITOR_WINDOW`` samples each side;
    the noise estimate, which does not depend on the local motion, is at least three times its
    median over the grid.
    """
    trunc = jnp.abs(_stencil(u, (-1.0, 0.0, 1.0) if scheme == "be" else (1.0, -2.0, 1.0)))
    # round-off noise in u is a 4th difference of the task's noise, so correlated: |D4 u| / 16 is
    # about its standard deviation; x 4 (BE) or x 64 (BDF2, whose amplification is 4^r) covers its
    # peaks (calibrated on the trolley crane against exact inputs, tests/test_discretization.py)
    noise = jnp.abs(_stencil(u, (1.0, -4.0, 6.0, -4.0, 1.0))) * (0.25 if scheme == "be" else 4.0)
    # round-off noise does not depend on the local motion (a kink of the task does): three times
    # the median estimate over the grid is a floor everywhere
    floor = 3.0 * jnp.median(noise, axis=0, keepdims=True)
    return _window_max(trunc, MONITOR_WINDOW), jnp.maximum(_window_max(noise, MONITOR_WINDOW), floor)


#: Half-width (samples) of the sliding maximum of the error estimates: the error of an input near
#: a kink of the task or a burst of round-off spreads over a few samples, its estimate does not.
MONITOR_WINDOW = 4


def _window_max(x: Array, w: int) -> Array:
    """max of x[k - w .. k + w] along axis 0 (edge-padded)."""
    N = x.shape[0]
    xp = jnp.pad(x, [(w, w)] + [(0, 0)] * (x.ndim - 1), mode="edge")
    out = xp[:N]
    for i in range(1, 2 * w + 1):
        out = jnp.maximum(out, xp[i : i + N])
    return out
