"""`feasibility`: screen a task set against input bounds before running it (docs/theory.md,
section "Input bounds: saturation as temporary underactuation", *Screening a task set*).

For every task the UNBOUNDED open-loop inverse dynamics (`inverse_dynamics`'s method: by
default `Multipliers` for an orthogonal task, `DerivativeArray` for a tangential or mixed one,
the shared rule of `jaxctc._auto`) gives the input history u(t) that realises the task exactly;
the task is feasible when that history stays within the bounds.  A cable whose required tension
goes below 0 would have to push: the task needs a slack cable, and every controller with those
bounds must relax it.  The tasks are vmapped in chunks under one `jax.jit` (one compile per chunk
size), like `jaxctc.evaluate`, so thousands of tasks are screened in a few compiled calls.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks as checks, _config
from .._bounds import bounds_field, resolve_bounds
from .._model import Model, ServoConstraint
from .tasks import TaskSet

__all__ = ["feasibility", "FeasibilityResult"]

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class FeasibilityResult:
    """Per task of a screened `TaskSet` (B tasks, l inputs), numpy arrays (`feasibility`).

    Fields:
        feasible: (B,) bool, the unbounded inverse dynamics stays within the bounds (to `tol`) at
            every sample, and its solve succeeded (status 0).
        first_violation: (B,) float, the first grid time at which an input is outside the bounds
            (NaN where none is).
        first_index: (B,) int, its grid index (-1 where none).
        worst: (B, l) float, per input the largest violation over the grid,
            max_k max(lower - u_k, u_k - upper, 0) (0: never outside).
        share: (B,) float, the share of grid samples with any input outside the bounds.
        u_min, u_max: (B, l) the extremes of each input over the grid (u_min: the smallest cable
            tension).
        status: (B,) int32, the worst `jaxctc.Status` of the task's inverse dynamics (a task whose
            solve failed is not called feasible).
        method: the name of the inverse-dynamics method that ran.
    """

    feasible: np.ndarray
    first_violation: np.ndarray
    first_index: np.ndarray
    worst: np.ndarray
    share: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    status: np.ndarray
    method: str

    @property
    def infeasible(self) -> np.ndarray:
        """(k,) the indices of the tasks that are not feasible."""
        return np.flatnonzero(~self.feasible)

    def summary(self) -> str:
        """One line, e.g. "tasks needing an input beyond its bounds (a slack cable): 2 of 5 [1, 4]"."""
        bad = self.infeasible
        shown = bad[:20].tolist()
        more = "" if bad.size <= 20 else f" ... (+{bad.size - 20})"
        return (f"tasks needing an input beyond its bounds (a slack cable): {bad.size} of {self.feasible.size}"
                + (f" {shown}{more}" if bad.size else ""))


def _screen_one(method, model, servo, ts, lower, upper, tol, q0, qd0, sp, pp):
    """The screen of one task (traced under vmap): the unbounded history and its violations."""
    from .._method.inverse import _solve_complete

    m = model if pp is None else model.replace(params=pp)
    s = servo if sp is None else servo.replace(params=sp)
    traj = _solve_complete(method, m, s, ts, q0, qd0)
    u = traj.u
    viol = jnp.maximum(jnp.maximum(lower - u, u - upper), 0.0)  # (N, l); inf bounds give 0
    out = jnp.any(viol > tol, axis=1)  # (N,)
    k = jnp.argmax(out)
    anyout = jnp.any(out)
    status = jnp.max(traj.status)
    return dict(feasible=~anyout & (status == 0), first_index=jnp.where(anyout, k, -1),
                first_violation=jnp.where(anyout, ts[k], jnp.nan), worst=jnp.max(viol, axis=0),
                share=jnp.mean(out.astype(u.dtype)), u_min=jnp.min(u, axis=0), u_max=jnp.max(u, axis=0),
                status=status)


@_config.jit
def _screen_chunk(method, model, servo, ts, lower, upper, tol, q0, qd0, sp, pp):
    return jax.vmap(lambda a, b, c, d: _screen_one(method, model, servo, ts, lower, upper, tol, a, b, c, d))(
        q0, qd0, sp, pp)


def _unbounded(method):
    """The method with its own bounds removed (the screen compares the UNBOUNDED inputs)."""
    if dataclasses.is_dataclass(method) and any(f.name == "bounds" for f in dataclasses.fields(method)):
        return dataclasses.replace(method, bounds=None, priority=None)
    return method


def feasibility(
    model: Model,
    servo: ServoConstraint,
    tasks: TaskSet,
    ts,
    *,
    bounds="model",
    method=None,
    tol: float = 1e-9,
    chunk_size: Optional[int] = None,
) -> FeasibilityResult:
    """Which tasks of a task set ever need an input beyond its bounds (a slack cable), from the
    unbounded open-loop inverse dynamics of each task (docs/theory.md, section "Input bounds:
    saturation as temporary underactuation", *Screening a task set*).

    A task is feasible when the input history that realises it exactly, u(t) of
    `inverse_dynamics` without bounds, stays within `lower - tol <= u <= upper + tol` at every
    grid time.  An infeasible task will saturate a bounded controller (`LagrangeCTC(...,
    bounds=...)`): its servo error then leaves (3.31) while the input is held.  Screening costs
    one open-loop solve per task, vmapped in chunks under one jit: far less than the closed loop.

    Arguments:
        model, servo: the model (3.1)-(3.2) and the task (3.3) whose params the task set varies.
        tasks: a `TaskSet`: per task q0, qd0 (consistent, on the reference at ts[0]), and
            optionally servo_params and plant_params (then the model's params are the task's:
            the screen asks what the PLANT would need).  Its keys are not used.
        ts: (N,) increasing time grid.
        bounds: "model" (default: `model.input_bounds`, e.g. the cables' lower bound 0 from the
            `Mechanism` builder) or an `InputBounds`.
        method: an unbounded `InverseDynamicsMethod`; None (default): chosen at the first task by
            the rule of `inverse_dynamics` (`Multipliers` for an orthogonal task,
            `DerivativeArray` for a tangential or mixed one) and used for all tasks.  A method's
            own `bounds` are dropped.
        tol: absolute tolerance on a violation, in the input's units (round-off at a bound is
            not a violation).
        chunk_size: tasks per compiled call (default min(B, 64)); the last chunk is padded with
            its first task.

    Returns:
        `FeasibilityResult` (numpy arrays per task; ``result.summary()`` one printable line).
    """
    from .._auto import choose
    from .._method.base import method_object

    if not isinstance(tasks, TaskSet):
        raise TypeError(f"feasibility: argument 'tasks' must be a jaxctc.TaskSet, got {type(tasks).__name__}")
    B = len(tasks)
    if B == 0:
        raise ValueError("feasibility: argument 'tasks' is empty")
    b = resolve_bounds(bounds_field(bounds, "feasibility"), model)
    if b is None:
        raise ValueError("feasibility: no bounds: the model has no input_bounds; pass bounds=jaxctc.InputBounds(...)")
    first = tasks.task(0)
    m0 = model if first["plant_params"] is None else model.replace(params=first["plant_params"])
    s0 = servo if first["servo_params"] is None else servo.replace(params=first["servo_params"])
    q0, qd0 = checks.state(m0, first["q0"], first["qd0"], "feasibility")
    ts = checks.time_grid(ts, "feasibility", dtype=q0.dtype)
    dims = m0.dims(q0)
    b.check(dims.l, "feasibility")
    if method is None:
        method = choose(m0, s0, q0, qd0, ts[0], where="feasibility(method=None)")[0]
    method = _unbounded(method_object(method))
    ts = checks.time_grid(ts, "feasibility", dtype=q0.dtype, uniform=method.uniform_grid)
    method.check(m0, s0, ts, q0, qd0, dims)
    if method.needs_consistent_start:  # the first task's start (the others: the method's status)
        checks.consistent(m0, q0, qd0, ts[0], "feasibility", servo=s0)
    method = method.prepare(m0, s0, ts, q0, qd0)  # static options (e.g. the array order) from task 0
    lower, upper = (jnp.asarray(x, q0.dtype) for x in b.arrays(dims.l))
    chunk = checks.positive_int(chunk_size, "chunk_size", "feasibility") if chunk_size is not None else min(B, 64)
    parts = []
    for c in range(int(math.ceil(B / chunk))):
        idx = np.arange(c * chunk, (c + 1) * chunk)
        idx[idx >= B] = c * chunk  # pad with the chunk's first task: one trace for every chunk
        sub = tasks[idx]
        out = _screen_chunk(method, model, servo, ts, lower, upper, jnp.asarray(tol, q0.dtype), sub.q0, sub.qd0,
                            sub.servo_params, sub.plant_params)
        n = min(chunk, B - c * chunk)
        parts.append({k: np.asarray(v)[:n] for k, v in out.items()})
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return FeasibilityResult(**cat, method=type(method).__name__)
