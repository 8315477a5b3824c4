"""Input validation shared by the public entry points: clear errors naming argument and shapes.

Checks on shapes run at trace time (shapes are static); checks on values (finiteness,
monotonicity) run only when the value is concrete, so the same functions stay jit/vmap-able.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import _config
from ._callables import callable_error, callable_signature, describe  # noqa: F401 (shared: re-exported)
from ._model import Model, mass_shape

__all__ = ["state", "time_grid", "is_concrete", "consistent", "consistency_status", "warn_float32", "positive_int",
           "positive_tol", "gain", "gain_shape", "controller_gains", "per_output_gains", "task", "controller_task",
           "independent_constraints", "describe", "callable_signature", "callable_error", "failure_note",
           "cable_tensions", "CONSISTENCY_TOL"]

#: Max |phi|, |phi'| at the start beyond which a closed loop's initial state is inconsistent.
CONSISTENCY_TOL = 1e-6


def is_concrete(x) -> bool:
    """True when x is a concrete array (not a tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def positive_int(value, name: str, where: str) -> int:
    """int(value), or ValueError "<where>: '<name>' must be a positive integer, got <value>"."""
    try:
        ok = float(value) == int(value) and int(value) >= 1
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise ValueError(f"{where}: '{name}' must be a positive integer, got {value!r}")
    return int(value)


def positive_tol(value, name: str, where: str) -> None:
    """ValueError "<where>: '<name>' must be a positive finite number, got <value>" (concrete only)."""
    if is_concrete(value):
        v = np.asarray(value)
        if not (np.all(np.isfinite(v)) and np.all(v > 0)):
            raise ValueError(f"{where}: '{name}' must be a positive finite number, got {value}")


def gain(value, name: str, where: str, *, allow_zero: bool = False) -> None:
    """ValueError "<where>: argument '<name>' must be > 0, got <value>" unless a concrete gain is
    positive (>= 0 with `allow_zero`) and finite: a scalar, a vector (elementwise) or a square
    matrix (symmetric positive (semi)definite).  Traced values (inside jit / vmap / grad) are not
    checked; shapes are `gain_shape`'s."""
    if value is None or not is_concrete(value):
        return
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{where}: argument '{name}' must be a number or an array (a gain), "
                        f"got {type(value).__name__}") from None
    expected = ">= 0" if allow_zero else "> 0"
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{where}: argument '{name}' must be finite, got {v.tolist()}")
    if v.ndim == 2:
        if v.shape[0] != v.shape[1] or not np.allclose(v, v.T, rtol=1e-12, atol=0.0):
            raise ValueError(f"{where}: argument '{name}' as a matrix must be square and symmetric positive "
                             f"definite, got {v.tolist()}")
        w = float(np.linalg.eigvalsh(v).min())
        if not (w >= 0 if allow_zero else w > 0):
            raise ValueError(f"{where}: argument '{name}' must be symmetric positive {'semi' if allow_zero else ''}"
                             f"definite, got {v.tolist()} (smallest eigenvalue {w:.6g})")
    elif v.ndim > 2:
        raise ValueError(f"{where}: argument '{name}' must be a scalar, a vector or a square matrix, got shape {v.shape}")
    elif not np.all(v >= 0 if allow_zero else v > 0):
        raise ValueError(f"{where}: argument '{name}' must be {expected}, got {v.tolist() if v.ndim else float(v)}")


#: Gain fields of the shipped controllers and the plant: name -> zero allowed.  Servo gains must
#: be positive (definite); Baumgarte gains may be zero (no stabilisation); the bandwidth of
#: `DerivativeArrayCTC` (its poles at -bandwidth) must be positive.
_GAINS = {"k_alpha": False, "k_beta": False, "kp": False, "kd": False, "alpha": True, "beta": True,
          "bandwidth": False}

#: What each gain field is sized by: "l" (one per servo-constraint), "m" (one per geometric
#: constraint) or None (a scalar only)
_GAIN_SIZE = {"k_alpha": "l", "k_beta": "l", "kp": "l", "kd": "l", "alpha": "m", "beta": "m", "bandwidth": None}

#: The gains that may also be square matrices (the stabilised constraints (3.27), (3.31) as
#: ``b = -gamma - K_vel g' - K_pos g`` with matrices): those of `LagrangeCTC`, `Multipliers` and
#: the `Plant`; `DiscretizationCTC` (kp, kd) and `DerivativeArrayCTC` (alpha, beta) take scalars
#: or vectors only.
MATRIX_GAINS = frozenset({"k_alpha", "k_beta", "alpha", "beta"})


def gain_shape(value, name: str, where: str, dims, *, matrix: bool = True) -> None:
    """ValueError "<where>: argument '<name>' must be a scalar, an (l,) vector or an (l, l) matrix
    (...), got shape <shape>" unless the gain's shape fits its size in `_GAIN_SIZE` (l inputs or
    m geometric constraints of `dims`; None: scalar only); `matrix`: whether a square matrix is
    allowed.  Shapes are static: traced gains are checked too."""
    if value is None:
        return
    shape = tuple(np.shape(value))
    size = _GAIN_SIZE.get(name, "l")
    if size is None:
        ok, allowed = shape == (), "a scalar"
    else:
        k = dims.l if size == "l" else dims.m
        what = (f"one per servo-constraint, l = {k} inputs" if size == "l"
                else f"one per geometric constraint, m = {k}")
        ok = shape in ((), (k,)) + (((k, k),) if matrix else ())
        allowed = f"a scalar, a ({k},) vector" + (f" or a ({k}, {k}) matrix" if matrix else "") + f" ({what})"
    if not ok:
        raise ValueError(f"{where}: argument '{name}' must be {allowed}, got shape {shape}")


def controller_gains(obj, where: str, dims=None, *, matrix=MATRIX_GAINS) -> None:
    """Check the gain fields (`_GAINS`) of a controller, `Plant` or method object, and a given
    sample time 'dt' (> 0), with `gain` (concrete values only); with `dims` (the model's `Dims`)
    also their shapes (`gain_shape`; `matrix`: the gains that may be square matrices)."""
    for name, zero_ok in _GAINS.items():
        if hasattr(obj, name):
            if dims is not None:
                gain_shape(getattr(obj, name), name, where, dims, matrix=name in matrix)
            gain(getattr(obj, name), name, where, allow_zero=zero_ok)
    dt = getattr(obj, "dt", None)
    if dt is not None and is_concrete(dt):
        if not (np.ndim(dt) == 0 and np.isfinite(float(dt)) and float(dt) > 0):
            raise ValueError(f"{where}: 'dt' must be a positive sample time in s (or None), got {dt!r}")


def per_output_gains(gains, l: int, relative_degree, where: str, name: str = "gains") -> None:
    """Check explicit per-output gains of the form of `DerivativeArrayCTC`: a sequence of l
    coefficient vectors (K_i0 .. K_i,r_i-1, r_i entries each when `relative_degree` is known) or
    an (l, r) array (r >= max r_i), each coefficient > 0 (those of a Hurwitz polynomial); the
    values only when concrete, the shapes always.  None: nothing to check."""
    if gains is None:
        return
    rd = None if relative_degree is None else tuple(int(r) for r in relative_degree)
    form = f"a sequence of l = {l} coefficient vectors (K_i0, ..., K_i,r_i-1; one per servo-constraint) or an (l, r) array"
    if hasattr(gains, "ndim"):
        shape = tuple(np.shape(gains))
        if len(shape) != 2 or shape[0] != l:
            raise ValueError(f"{where}: argument '{name}' must be {form}, got an array of shape {shape}")
        if rd is not None and shape[1] < max(rd):
            raise ValueError(f"{where}: argument '{name}' must have r = max r_i = {max(rd)} columns (relative degrees "
                             f"{rd}), got shape {shape}")
        rows = [gains[i, : (rd[i] if rd is not None else shape[1])] for i in range(l)]
        strict = rd is not None  # without the r_i, entries beyond them may be unused zeros
    else:
        try:
            rows = list(gains)
        except TypeError:
            raise TypeError(f"{where}: argument '{name}' must be {form}, got {type(gains).__name__}") from None
        if len(rows) != l:
            raise ValueError(f"{where}: argument '{name}' must be {form}, got {len(rows)} entries")
        shapes = tuple(np.shape(k) for k in rows)
        if any(len(s) != 1 for s in shapes):
            raise ValueError(f"{where}: argument '{name}' must be {form}, got entries of shapes {shapes}")
        lens = tuple(s[0] for s in shapes)
        if rd is not None and lens != rd:
            raise ValueError(f"{where}: argument '{name}' must have r_i = {rd} entries per output (the relative "
                             f"degrees), got {lens}")
        strict = True
    for i, k in enumerate(rows):
        if not is_concrete(k) or any(not is_concrete(x) for x in (k if isinstance(k, (list, tuple)) else ())):
            continue
        v = np.asarray(k, dtype=np.float64)
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{where}: argument '{name}' must be finite, got {v.tolist()} for output {i}")
        bad = ~(v > 0) if strict else (v < 0) | (np.arange(v.size) == 0) & ~(v > 0)
        if np.any(bad):
            raise ValueError(f"{where}: argument '{name}' must be > 0 (the coefficients of a stable polynomial), "
                             f"got {v.tolist()} for output {i}")


def _n_of(model: Model, q0) -> int:
    """n from the model: the mass matrix's size (evaluated by shape at q0 for a callable); -1
    when it cannot be found."""
    if not callable(model.mass):
        return int(model.mass.shape[0])
    shape = mass_shape(model, q0)
    if len(shape) == 2 and shape[0] == shape[1]:
        return int(shape[0])
    return int(jnp.shape(q0)[0]) if jnp.ndim(q0) == 1 else -1


def state(model: Model, q0, qd0, where: str, names=("q0", "qd0")):
    """Validate an initial state against `model`: shapes (n,) and finite values.

    Returns (q0, qd0) as float arrays (float64 unless x64 is disabled: float32 data are then
    converted, with the warning of `warn_float32`).
    """
    if not isinstance(model, Model):
        raise TypeError(f"{where}: argument 'model' must be a jaxctc.Model, got {type(model).__name__}")
    _config.require_x64(where)
    q0, qd0 = jnp.asarray(q0), jnp.asarray(qd0)
    if bool(jax.config.jax_enable_x64) and jnp.float32 in (q0.dtype, qd0.dtype):
        q0, qd0 = warn_float32((q0, qd0), where, reason="jaxctc computes in float64 (the model's data are float64)")
    if not jnp.issubdtype(q0.dtype, jnp.floating):
        q0 = q0.astype(jnp.result_type(float))
    n = _n_of(model, q0)
    out = []
    for name, x in zip(names, (q0, qd0)):
        x = jnp.asarray(x, dtype=q0.dtype)
        if x.ndim != 1 or (n >= 0 and x.shape[0] != n):
            size = f"({n},) (n = {n} coordinates of the model)" if n >= 0 else "(n,) (a 1-D array, one entry per coordinate)"
            hint = "; one start per call (a batch of starts goes into jaxctc.evaluate as a TaskSet)" if x.ndim == 2 else ""
            raise ValueError(f"{where}: argument '{name}' must have shape {size}, got shape {x.shape}{hint}")
        if is_concrete(x) and not np.all(np.isfinite(np.asarray(x))):
            bad = np.flatnonzero(~np.isfinite(np.asarray(x))).tolist()
            raise ValueError(f"{where}: argument '{name}' has non-finite entries at indices {bad}")
        out.append(x)
    model.dims(out[0])  # validates every callable's output shape
    # at top level only: inside a caller's trace every operation is staged into the caller's
    # program, so M could not be inspected there
    if callable(model.mass) and not _config.staging() and all(is_concrete(x) for x in jax.tree_util.tree_leaves((out[0], model.params))):
        from ._model import _check_spd, mass_matrix

        _check_spd(np.asarray(mass_matrix(model, out[0])), f"{where}: the mass matrix mass(q0, params)")  # one program
    return tuple(out)


def _start_residuals(model: Model, q0, qd0, t0, servo=None) -> dict:
    """{"phi": phi, "phi'": phi', "sigma": sigma, "sigma'": sigma'} at the start (`value_and_velocity`,
    (3.2), (3.25); (3.3), (3.29)); the sigma entries only when `servo` is given."""
    from ._kinematics import value_and_velocity

    out = {}
    if model.constraints is not None:
        out["phi"], out["phi'"] = value_and_velocity(model.phi, q0, qd0, t0)
    if servo is not None:
        out["sigma"], out["sigma'"] = value_and_velocity(servo, q0, qd0, t0)
    return out


def _start_checks(model: Model, q0, qd0, t0, servo=None) -> dict:
    """`_start_residuals` and, for a model with constraints, the constraint Jacobian "phi_q" at
    q0 (for `independent_constraints`)."""
    from ._kinematics import constraint_jacobian

    out = _start_residuals(model, q0, qd0, t0, servo)
    if model.constraints is not None:
        out["phi_q"] = constraint_jacobian(model, q0, t0)
    return out


#: `_start_checks` as one compiled program, for the eager checks (op by op it would be about a
#: hundred small compilations per process); the traced check inlines the plain `_start_residuals`
_start_checks_jit = _config.jit(_start_checks)


def consistency_status(model: Model, q0, qd0, t0, *, tol: float = CONSISTENCY_TOL):
    """`Status.INCONSISTENT` (int32) when max |phi(q0, t0)| or max |phi'(q0, qd0, t0)| exceeds
    `tol` (or is not finite), else SUCCESS: the check of `consistent` as data, for traced starts
    (one bad task of a vmapped batch is flagged without stopping the others)."""
    from ._status import Status

    res = [jnp.ravel(r) for r in _start_residuals(model, q0, qd0, t0).values()]
    if not res or not sum(r.size for r in res):
        return jnp.asarray(Status.SUCCESS, jnp.int32)
    bad = ~jnp.all(jnp.abs(jnp.concatenate(res)) <= tol)
    return jnp.where(bad, Status.INCONSISTENT, Status.SUCCESS).astype(jnp.int32)


def consistent(model: Model, q0, qd0, t0, where: str, *, tol: float = CONSISTENCY_TOL, servo=None) -> None:
    """Raise ValueError when a concrete initial state violates phi = 0, phi' = 0 (and, if `servo`
    is given, sigma = 0, sigma' = 0) by more than `tol` (max abs), naming the residual
    (`_start_residuals`); skipped under tracing (`consistency_status` is the traced check)."""
    if not all(is_concrete(x) for x in jax.tree_util.tree_leaves((model, servo, q0, qd0, t0))):
        return
    t0 = jnp.asarray(t0, jnp.asarray(q0).dtype)
    res = _start_checks_jit(model, q0, qd0, t0, servo)
    jac = res.pop("phi_q", None)
    for name, r in res.items():
        if not is_concrete(r):  # inside a caller's trace: skip
            return
        r = np.asarray(r)
        if r.size and np.max(np.abs(r)) > tol:
            k = int(np.argmax(np.abs(r)))
            raise ValueError(
                f"{where}: inconsistent initial conditions: max |{name}(q0, qd0, t0)| = "
                f"{float(np.abs(r[k])):.3e} (entry {k}) exceeds tol {tol:.0e}; project the state with "
                f"jaxctc.consistent_initial_conditions(model, q0, qd0)"
                + ("" if name.startswith("phi") else " and start on the task's reference")
            )
    if jac is not None and is_concrete(jac):
        independent_constraints(model, np.asarray(jac), where, at="q0")


def independent_constraints(model: Model, jac, where: str, at: str = "q0") -> None:
    """ValueError naming the rank and the dependent rows when the constraint Jacobian `jac` =
    phi_q (m x n, concrete) of `model` at the configuration `at` has rank < m: redundant
    (dependent) constraints, whose multipliers are not unique (every solver then reports
    SINGULAR, or an acceleration-level method TANGENTIAL)."""
    A = np.asarray(jac, dtype=np.float64)
    m = A.shape[0]
    if m == 0 or not np.all(np.isfinite(A)):
        return
    sv = np.linalg.svd(A, compute_uv=False)
    tol = sv[0] * max(A.shape) * np.finfo(np.float64).eps
    rank = int(np.sum(sv > tol)) if sv[0] > 0 else 0
    if rank >= m:
        return
    kept, dependent = [], []  # greedy: a row that adds no rank to the rows before it depends on them
    for i in range(m):
        trial = A[kept + [i]]
        if sv[0] > 0 and int(np.sum(np.linalg.svd(trial, compute_uv=False) > tol)) > len(kept):
            kept.append(i)
        else:
            dependent.append(i)
    names = model.name_of("phi", m) if model.names is not None and "phi" in model.names.mapping else None
    rows = ", ".join(f"{i} ({names[i]})" if names else str(i) for i in dependent)
    raise ValueError(
        f"{where}: redundant constraints: the constraint Jacobian phi_q ({m} x {A.shape[1]}) must have full row "
        f"rank m = {m} at {at}, got rank {rank}: constraint row(s) {rows} depend on the others, so the "
        f"multipliers are not unique (solvers would report SINGULAR or TANGENTIAL); remove the dependent rows "
        f"from the model's 'constraints' ({describe(model.constraints)})"
    )


def time_grid(ts, where: str, *, dtype=None, uniform: bool = False, name: str = "ts"):
    """Validate a time grid: 1-D, at least 2 points, strictly increasing (and uniform if asked:
    up to the rounding of the grid's own dtype, so a float32 linspace converted to float64 passes)."""
    given = jnp.asarray(ts)
    eps = float(np.finfo(given.dtype).eps) if jnp.issubdtype(given.dtype, jnp.floating) else 0.0
    ts = jnp.asarray(given, dtype=dtype)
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
        eps = max(eps, float(np.finfo(np.asarray(ts).dtype).eps))
        tol = 16 * eps * float(np.max(np.abs(np.asarray(ts)))) + 1e-9 * abs(d[0])
        if uniform and not np.all(np.abs(d - d[0]) <= tol):
            raise ValueError(
                f"{where}: argument '{name}' must be uniform (constant step); steps range from "
                f"{d.min():.6g} to {d.max():.6g}"
            )
    return ts


def warn_float32(arrays, where: str, reason: str | None = None):
    """Warn when float32 data are given, and return the arrays in float64 when x64 is enabled
    (so the computation itself runs in float64).

    Default `reason`: the direct-discretization Newton matrix has cond ~ h^-4..h^-5 for
    relative-degree-4 outputs: in float32 (eps ~ 1e-7) the inputs come out wrong at any practical
    step size.  `state` passes its own reason for every other entry point.
    """
    import warnings

    arrays = tuple(jnp.asarray(a) for a in arrays)
    if any(a.dtype == jnp.float32 for a in arrays):
        x64 = bool(jax.config.jax_enable_x64)
        why = reason or ("The direct-discretization Newton matrix is badly conditioned "
                         "(cond ~ h^-5 for relative-degree-4 outputs), and float32 gives wrong inputs")
        warnings.warn(
            f"{where}: float32 data. {why}; "
            + ("the data are converted to float64." if x64 else
               "float64 is disabled (JAXCTC_DISABLE_X64): expect wrong inputs."),
            RuntimeWarning,
            stacklevel=3,
        )
        if x64:
            arrays = tuple(a.astype(jnp.float64) if a.dtype == jnp.float32 else a for a in arrays)
    return arrays


def cable_tensions(model: Model, ts, u, where: str, *, rtol: float = 1e-9) -> None:
    """Warn (RuntimeWarning) when a cable input of `model` (``model.names["cables"]``, set by
    `jaxctc.natural.Mechanism` for its cables) goes below zero somewhere on the grid: a cable can
    pull but not push, so the task is not realisable by cables there.  Concrete u only; values
    above -rtol * (peak |u_j|) count as zero (round-off)."""
    import warnings

    names = getattr(model, "names", None)
    if names is None or "cables" not in names.mapping or not names.mapping["cables"] or not is_concrete(u):
        return
    u = np.asarray(u)
    inputs = list(names.mapping.get("u", ()))
    for cable in names.mapping["cables"]:
        if cable not in inputs or inputs.index(cable) >= u.shape[-1]:
            continue
        j = inputs.index(cable)
        uj = u[:, j]
        peak = float(np.max(np.abs(uj[np.isfinite(uj)]))) if np.any(np.isfinite(uj)) else 0.0
        neg = np.flatnonzero(uj < -rtol * peak)
        if neg.size:
            k = int(neg[np.argmin(uj[neg])])
            warnings.warn(
                f"{where}: cable '{cable}' (input {j}) would have to push: its tension is below zero at "
                f"{neg.size} of {uj.size} samples, min {float(uj[k]):.4g} at t = {float(np.asarray(ts)[k]):.4g} s "
                f"(step {k}); a cable cannot push, so the task is not realisable by cables there",
                RuntimeWarning, stacklevel=3)


def method_instance(obj, cls: type, shipped: str, where: str, argument: str = "method"):
    """`obj` itself if it is an instance of `cls`; TypeError otherwise (a name string, the class
    instead of an instance, anything else), naming the argument, the expected class and `shipped`
    (the shipped choices, e.g. "jaxctc.HyperMatrix(), ...")."""
    if isinstance(obj, cls):
        return obj
    if isinstance(obj, str):
        got = f"the string {obj!r}"
    elif isinstance(obj, type) and issubclass(obj, cls):
        got = f"the class {obj.__name__} (call it: {obj.__name__}())"
    else:
        got = type(obj).__name__
    raise TypeError(f"{where}: argument '{argument}' must be a{'n' if cls.__name__[0] in 'AEIOU' else ''} "
                    f"{cls.__name__} object ({shipped}), got {got}")


# ------------------------------------------------------------------------------------------------
# controllers


def task(model, servo, q, where: str):
    """The model (a `Model`, its callables at q: `Model.dims`) and the servo (its output of shape
    (l,): `validate_servo`), for an entry point or controller `where`; returns the `Dims`."""
    from ._model import validate_servo

    if not isinstance(model, Model):
        raise TypeError(f"{where}: argument 'model' must be a jaxctc.Model, got {type(model).__name__}")
    dims = model.dims(q)
    validate_servo(servo, q, dims, where)
    return dims


def controller_task(controller, q0, t0, where: str, *, matrix=MATRIX_GAINS):
    """The eager checks every shipped controller's `check` shares, on the controller's own model
    and task at the first state q0 (at t0): the model's callables (`Model.dims`), the servo's
    output shape (l,) (`validate_servo`), the gains' shapes and signs (`controller_gains`) and,
    when the values are concrete (not under a caller's trace), the mass matrix at q0
    (symmetric positive definite) and the independence of the constraints
    (`independent_constraints`).  Returns the model's `Dims`."""
    from ._model import _check_spd, mass_matrix

    model = getattr(controller, "model", None)
    q0 = jnp.asarray(q0)
    dims = task(model, getattr(controller, "servo", None), q0, where)
    controller_gains(controller, where, dims, matrix=matrix)
    leaves = jax.tree_util.tree_leaves((q0, t0, model.params))
    if _config.staging() or not all(is_concrete(x) for x in leaves):
        return dims
    if callable(model.mass):
        _check_spd(np.asarray(mass_matrix(model, q0)), f"{where}: the mass matrix of argument 'model', mass(q0, params)")
    if model.constraints is not None:
        t0 = jnp.asarray(t0, q0.dtype)
        jac = _start_checks_jit(model, q0, jnp.zeros_like(q0), t0, None)["phi_q"]  # closed_loop's program
        if is_concrete(jac):
            independent_constraints(model, np.asarray(jac), f"{where}: argument 'model'", at="q0")
    return dims


def failure_note(models, q_hist):
    """``note(index) -> str`` for `raise_on_failure`: for each distinct model of `models` ((label,
    model) pairs) whose callable mass matrix is not symmetric positive definite at the state
    q_hist[step] of the first failing step, a sentence saying so (a singular mass matrix makes
    the solvers report SINGULAR or TANGENTIAL, whose texts point elsewhere), else ""."""
    from ._model import _check_spd, mass_matrix

    def note(index) -> str:
        k, out, seen = int(index[-1]), "", []
        for label, model in models:
            if not isinstance(model, Model) or any(model is m for m in seen) or not callable(model.mass):
                continue
            seen.append(model)
            q = q_hist[k]
            if is_concrete(q) and not _config.staging() and bool(jnp.all(jnp.isfinite(q))):
                try:
                    _check_spd(np.asarray(mass_matrix(model, q)), f"the mass matrix mass(q, params) at the state of "
                                                                  f"step {k}{label}")
                except ValueError as e:
                    out += f" Note: {e}."
        return out

    return note
