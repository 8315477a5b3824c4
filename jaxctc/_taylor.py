"""Taylor-mode time derivatives for the derivative arrays (docs/theory.md, section 4D (derivative
arrays)).

Every quantity of the derivative array is a time derivative of a position-level function along
a path: with x(s) = x_0 + x_1 s + x_2 s^2 / 2! + ... (x_k the k-th DERIVATIVE at s = 0, not the
normalised Taylor coefficient), ``taylor_derivatives(f, (x_0,), ((x_1, ..., x_K),))`` returns
f(x_0) and d^k/ds^k f(x(s)) at s = 0 for k = 1..K, all orders from ONE pass of Taylor-mode
autodiff (`jax.experimental.jet`, whose default ``factorial_scaled=True`` uses exactly this
derivative convention; checked in the tests: jet(exp, (0,), ((1, 0, 0),)) = (1, [1, 1, 1])).
Time enters as an ordinary primal with series (1, 0, ..., 0).  ``mode="jvp"`` computes the same
numbers by K nested forward-mode JVPs (cost ~3^K, a fallback for primitives jet lacks).
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
from jax.experimental import jet as _jet

__all__ = ["taylor_derivatives", "time_series", "taylor_shift", "MODES"]

Array = jax.Array

MODES = ("jet", "jvp")


def time_series(t, K: int) -> list:
    """The derivative series (1, 0, ..., 0) of K terms of the time itself along s -> t + s."""
    t = jnp.asarray(t)
    return ([jnp.ones_like(t)] + [jnp.zeros_like(t) for _ in range(K - 1)]) if K > 0 else []


def taylor_derivatives(
    f: Callable, primals: Sequence, series: Sequence[Sequence], *, mode: str = "jet"
) -> tuple[Array, list]:
    """Time derivatives of f along a path given by its derivatives (docs/theory.md, section 4D).

    Arguments:
        f: ``f(*primals) -> array`` (any jnp/lax function: forces by ``jax.grad`` of a potential,
            norms, atan2, ... are fine for both modes).
        primals: tuple of arrays x_0 (one per argument of f).
        series: one sequence per primal of K arrays (x_1, ..., x_K): the DERIVATIVES
            d^k x / ds^k at s = 0 (same shape as the primal).  Use `time_series` for time.
        mode: "jet" (one Taylor-mode pass, `jax.experimental.jet`) or "jvp" (K nested JVPs).

    Returns:
        (f(x_0), [f^(1), ..., f^(K)]): the value and the K derivatives of s -> f(x(s)) at s = 0.
    """
    if mode not in MODES:
        raise ValueError(f"taylor_derivatives: mode must be one of {MODES}, got {mode!r}")
    primals = tuple(jnp.asarray(p) for p in primals)
    series = [[jnp.asarray(c, p.dtype) for c in s] for p, s in zip(primals, series)]
    if len(series) != len(primals):
        raise ValueError(f"taylor_derivatives: {len(primals)} primals but {len(series)} series")
    K = len(series[0]) if series else 0
    if any(len(s) != K for s in series):
        raise ValueError(f"taylor_derivatives: every series needs the same number of terms, got {[len(s) for s in series]}")
    if K == 0:
        return f(*primals), []
    if mode == "jet":
        y, ys = _jet.jet(f, primals, tuple(tuple(s) for s in series))
        return y, list(ys)
    return _nested_jvp(f, primals, series, K)


def _nested_jvp(f, primals, series, K):
    dtype = jnp.result_type(*primals)

    def path(s):
        # x(s) = x_0 + sum_k x_k s^k / k!  (a polynomial: its derivatives at 0 are the x_k)
        return tuple(
            p + sum(c * (s**k / math.factorial(k)) for k, c in enumerate(ser, start=1))
            for p, ser in zip(primals, series)
        )

    def nest(k):
        if k == 0:
            return lambda s: [f(*path(s))]
        inner = nest(k - 1)

        def outer(s):
            p, t = jax.jvp(inner, (s,), (jnp.ones_like(s),))
            return p + [t[-1]]

        return outer

    out = nest(K)(jnp.zeros((), dtype))
    return out[0], out[1:]


def taylor_shift(X: Array, h) -> Array:
    """Derivatives at t + h of the polynomial with derivatives X[0..K] at t (top one held):

        X_j(t + h) = sum_{i >= j} X_i h^(i - j) / (i - j)!

    Arguments:
        X: (K + 1, ...) derivatives x, x', ..., x^(K) at t.
        h: the shift (scalar, may be traced).
    Returns:
        (K + 1, ...) the shifted derivatives (the predictor of the next solve).
    """
    K1 = X.shape[0]
    h = jnp.asarray(h, X.dtype)
    rows = []
    for j in range(K1):
        acc = X[j]
        for i in range(j + 1, K1):
            acc = acc + X[i] * (h ** (i - j) / math.factorial(i - j))
        rows.append(acc)
    return jnp.stack(rows) if K1 else X
