"""Input validation shared by the public entry points: clear errors naming argument and shapes.

Checks on shapes run at trace time (shapes are static); checks on values (finiteness,
monotonicity) run only when the value is concrete, so the same functions stay jit/vmap-able.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._model import Model

__all__ = ["state", "time_grid", "is_concrete", "consistent", "warn_float32", "positive_int", "positive_tol"]


def is_concrete(x) -> bool:
    """True when x is a concrete array (not a tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def positive_int(value, name: str, where: str) -> int:
    """int(value), or ValueError "<where>: '<name>' must be a positive integer, got <value>"."""
    if int(value) < 1:
        raise ValueError(f"{where}: '{name}' must be a positive integer, got {value}")
    return int(value)


def positive_tol(value, name: str, where: str) -> None:
    """ValueError "<where>: '<name>' must be a positive finite number, got <value>" (concrete only)."""
    if is_concrete(value):
        v = np.asarray(value)
        if not (np.all(np.isfinite(v)) and np.all(v > 0)):
            raise ValueError(f"{where}: '{name}' must be a positive finite number, got {value}")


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
    if callable(model.mass):
        M0 = model.M(out[0])
        if is_concrete(M0):  # not under jit/vmap tracing
            from ._model import _check_spd

            _check_spd(np.asarray(M0), f"{where}: the mass matrix mass(q0, params)")
    return tuple(out)


def consistent(model: Model, q0, qd0, t0, where: str, *, tol: float = 1e-6, servo=None) -> None:
    """Raise ValueError when a concrete initial state violates phi = 0, phi' = 0 (and, if `servo`
    is given, sigma = 0, sigma' = 0) by more than `tol` (max abs), naming the residual."""
    from ._kinematics import constraint_levels, servo_levels

    lv = constraint_levels(model, q0, qd0, t0)
    if not (is_concrete(lv.value) and is_concrete(lv.vel)):  # traced (jit/vmap): skip
        return
    res = [("phi", lv.value), ("phi'", lv.vel)]
    if servo is not None:
        sl = servo_levels(servo, q0, qd0, t0)
        if is_concrete(sl.value) and is_concrete(sl.vel):
            res += [("sigma", sl.value), ("sigma'", sl.vel)]
    for name, r in res:
        r = np.asarray(r)
        if r.size and np.max(np.abs(r)) > tol:
            k = int(np.argmax(np.abs(r)))
            raise ValueError(
                f"{where}: inconsistent initial conditions: max |{name}(q0, qd0, t0)| = "
                f"{float(np.abs(r[k])):.3e} (entry {k}) exceeds tol {tol:.0e}; project the state with "
                f"jaxctc.consistent_initial_conditions(model, q0, qd0)"
                + ("" if name.startswith("phi") else " and start on the task's reference")
            )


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
        # uniform up to the rounding of the grid points themselves (a few ulps of max |t|)
        tol = 16 * np.finfo(np.asarray(ts).dtype).eps * float(np.max(np.abs(np.asarray(ts)))) + 1e-9 * abs(d[0])
        if uniform and not np.all(np.abs(d - d[0]) <= tol):
            raise ValueError(
                f"{where}: argument '{name}' must be uniform (constant step); steps range from "
                f"{d.min():.6g} to {d.max():.6g}"
            )
    return ts


def warn_float32(arrays, where: str):
    """Warn when the direct-discretization method is fed float32 data, and return the arrays in
    float64 when x64 is enabled (so the solve itself runs in float64).

    Its Newton matrix has cond ~ h^-4..h^-5 for relative-degree-4 outputs: in float32 (eps ~ 1e-7)
    the inputs come out wrong at any practical step size.
    """
    import warnings

    arrays = tuple(jnp.asarray(a) for a in arrays)
    if any(a.dtype == jnp.float32 for a in arrays):
        x64 = bool(jax.config.jax_enable_x64)
        warnings.warn(
            f"{where}: float32 data. The direct-discretization Newton matrix is badly conditioned "
            f"(cond ~ h^-5 for relative-degree-4 outputs), and float32 gives wrong inputs; "
            + ("the data are converted to float64." if x64 else
               "float64 is disabled (JAXCTC_DISABLE_X64): expect wrong inputs."),
            RuntimeWarning,
            stacklevel=3,
        )
        if x64:
            arrays = tuple(a.astype(jnp.float64) if a.dtype == jnp.float32 else a for a in arrays)
    return arrays
