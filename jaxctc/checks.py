"""Input validation shared by the public entry points: clear errors naming argument and shapes.

Checks on shapes run at trace time (shapes are static); checks on values (finiteness,
monotonicity) run only when the value is concrete, so the same functions stay jit/vmap-able.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .model import Model

__all__ = ["state", "time_grid", "is_concrete"]


def is_concrete(x) -> bool:
    """True when x is a concrete array (not a tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def _n_of(model: Model, q0) -> int:
    if not callable(model.mass):
        return int(model.mass.shape[0])
    return int(jnp.shape(q0)[0]) if jnp.ndim(q0) == 1 else -1


def state(model: Model, q0, qd0, where: str, names=("q0", "qd0")):
    """Validate an initial state against `model`: shapes (n,) and finite values.

    Returns (q0, qd0) as float arrays (float64 unless x64 is disabled).
    """
    if not isinstance(model, Model):
        raise TypeError(f"{where}: argument 'model' must be a jaxctc.Model, got {type(model).__name__}")
    q0 = jnp.asarray(q0)
    if not jnp.issubdtype(q0.dtype, jnp.floating):
        q0 = q0.astype(jnp.result_type(float))
    n = _n_of(model, q0)
    out = []
    for name, x in zip(names, (q0, qd0)):
        x = jnp.asarray(x, dtype=q0.dtype)
        if x.ndim != 1 or (n >= 0 and x.shape[0] != n):
            raise ValueError(
                f"{where}: argument '{name}' must have shape ({n},) (n = {n} coordinates of the "
                f"model), got shape {x.shape}"
            )
        if is_concrete(x) and not np.all(np.isfinite(np.asarray(x))):
            bad = np.flatnonzero(~np.isfinite(np.asarray(x))).tolist()
            raise ValueError(f"{where}: argument '{name}' has non-finite entries at indices {bad}")
        out.append(x)
    model.dims(out[0])  # validates every callable's output shape
    return tuple(out)


def time_grid(ts, where: str, *, dtype=None, uniform: bool = False, name: str = "ts"):
    """Validate a time grid: 1-D, at least 2 points, strictly increasing (and uniform if asked)."""
    ts = jnp.asarray(ts, dtype=dtype)
    if ts.ndim != 1 or ts.shape[0] < 2:
        raise ValueError(f"{where}: argument '{name}' must be a 1-D grid of at least 2 times, got shape {ts.shape}")
    if is_concrete(ts):
        d = np.diff(np.asarray(ts))
        if not np.all(d > 0):
            k = int(np.flatnonzero(~(d > 0))[0])
            raise ValueError(
                f"{where}: argument '{name}' must be strictly increasing; {name}[{k}] = {float(ts[k])} "
                f">= {name}[{k + 1}] = {float(ts[k + 1])}"
            )
        if uniform and not np.allclose(d, d[0], rtol=1e-9, atol=0):
            raise ValueError(
                f"{where}: argument '{name}' must be uniform (constant step); steps range from "
                f"{d.min():.6g} to {d.max():.6g}"
            )
    return ts


def warn_float32(x, where: str) -> None:
    """Warn when the direct-discretization method is fed float32 data.

    Its Newton matrix has cond ~ h^-4..h^-5 for relative-degree-4 outputs: in float32 (eps ~ 1e-7)
    the inputs come out wrong at any practical step size.
    """
    import warnings

    if jnp.asarray(x).dtype == jnp.float32:
        warnings.warn(
            f"{where}: float32 data. The direct-discretization Newton matrix is badly conditioned "
            f"(cond ~ h^-5 for relative-degree-4 outputs), and float32 gives wrong inputs; enable "
            f"float64 (jaxctc does so on import unless JAXCTC_DISABLE_X64 is set) and pass float64 arrays.",
            RuntimeWarning,
            stacklevel=3,
        )
