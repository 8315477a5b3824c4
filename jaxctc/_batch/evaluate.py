"""Batch evaluation of task sets: jit + vmap of `closed_loop`, chunked, sharded (docs/theory.md, section 5).

`evaluate(plant, controller, tasks, ts)` runs one closed loop (`jaxctc.closed_loop`) per task of
a `TaskSet` and keeps per-task metrics only (plus, on request, the full trajectories of a few
tasks), so memory stays bounded at any batch size:

- the tasks are cut into chunks of `chunk_size` (a multiple of the device count); the last chunk
  is padded with copies of its first task, so the jitted chunk function is traced and compiled
  once per configuration (the padding rows are dropped);
- each chunk's task axis is sharded over all devices (`jax.sharding.Mesh` with one axis "tasks",
  `NamedSharding(mesh, PartitionSpec("tasks"))`); plant and controller are replicated.  Nothing
  is ever reduced across tasks, so a task that diverges, hits a singular matrix or goes
  non-finite is flagged in its own `status` and leaves every other task's result bitwise
  unchanged (vmap semantics);
- with `checkpoint=DIR` every finished chunk is written to DIR atomically (DIR locked, each
  chunk's sha256 and rows in its manifest); `resume=True` skips the verified chunks already
  there, so an interrupted evaluation continues where it stopped and gives the same result as
  an uninterrupted one.  The result (`BatchResult`), its files and the
  checkpoint files are in `results` and `checkpoint`.

Several hosts
-------------
Start one process per host with the same command line and the same arguments, and call
``jax.distributed.initialize()`` before anything else touches JAX (on SLURM / Cloud TPU it finds
the coordinator by itself; elsewhere pass
``jax.distributed.initialize(coordinator_address="host0:1234", num_processes=P, process_id=i)``,
or set JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID and use
``jaxctc evaluate --distributed ...``).  `jax.devices()` then lists the devices of every host;
`evaluate` shards each chunk over all of them (each process builds only its own shards with
`jax.make_array_from_callback`, from the same TaskSet, which every process samples from the same
seed) and gathers the per-task metrics on every process (`process_allgather`).  Only process 0
writes result and checkpoint files.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import math
import os
from typing import Any, Callable, Mapping, Optional, Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np

from .. import _config, _checks as checks
from .._version import __version__
from .._controller import Controller
from .._model import Model
from .results import FORMAT_VERSION, TRAJECTORY, BatchResult, ResultFileError, json_default, load, new_run_id
from .checkpoint import open_checkpoint, save_chunk
from .saturation import SATURATION_METRICS
from .._options import LoopOptions
from .._simulate import Plant, Trajectory, closed_loop
from .._stepping import DEFAULT_DIVERGENCE
from .._status import SolverError, Status
from .tasks import TaskSet

__all__ = ["evaluate", "BatchResult", "load", "METRICS", "configure", "DEFAULT_SETTLE_TOL"]

Array = jax.Array

#: Default settling threshold on |servo error| (2-norm over the l servo-constraints, in the
#: task's units, e.g. metres): the one default of `evaluate`, the command line's --settle-tol
#: and the plots' threshold lines.
DEFAULT_SETTLE_TOL = 1e-2


# ------------------------------------------------------------------------------------------------
# Metrics: functions of one task's Trajectory (unbatched), computed inside the jitted chunk.


def _servo_norm(r: Trajectory) -> Array:
    return jnp.sqrt(jnp.sum(r.servo_error**2, axis=-1))


def _rms(r, tol):
    return jnp.sqrt(jnp.mean(jnp.sum(r.servo_error**2, axis=-1)))


def _rms_components(r, tol):
    return jnp.sqrt(jnp.mean(r.servo_error**2, axis=0))


def _max(r, tol):
    return jnp.max(_servo_norm(r))


def _final(r, tol):
    return _servo_norm(r)[-1]


def _constraint_max(r, tol):
    ce = r.constraint_error
    return jnp.max(jnp.abs(ce)) if ce.shape[-1] > 0 else jnp.zeros((), r.q.dtype)


def _u_peak(r, tol):
    return jnp.max(jnp.abs(r.u), axis=0)


def _settling(r, tol, t_end=None):
    """Settling time after the end of the reference motion t_end: the first sample time after
    which |servo error| stays below tol, minus t_end, clipped at 0 (0: inside the band from t_end
    on; inf: still outside at the last sample).  t_end None: the first sample time."""
    above = ~(_servo_norm(r) < tol)  # NaN counts as above
    N = above.shape[0]
    idx = jnp.arange(N)
    last_above = jnp.max(jnp.where(above, idx, -1))
    k = last_above + 1
    t_end = r.t[0] if t_end is None else t_end
    return jnp.where(k < N, jnp.maximum(r.t[jnp.minimum(k, N - 1)] - t_end, 0.0), jnp.inf)


_settling.motion_end = True  # called with the task's end of motion (`motion_end`)


def motion_end(servo_params, t0):
    """End time of a task's reference motion: the largest entry of servo_params["T"] (the
    rest-to-rest tasks of `jaxctc.models`, which start at t = 0), else t0."""
    if isinstance(servo_params, Mapping) and "T" in servo_params:
        return jnp.max(jnp.asarray(servo_params["T"]))
    return t0


def _status(r, tol):
    """The worst step status, except that a run whose first failing step is TANGENTIAL reports
    TANGENTIAL: the controller cannot produce the input there (a structural cause, docs/theory.md
    section 4A), and the NaN input that follows makes every later step NONFINITE."""
    bad = r.status != 0
    first = r.status[jnp.argmax(bad)]
    return jnp.where(first == Status.TANGENTIAL, first, jnp.max(r.status)).astype(jnp.int32)


def _first_failure(r, tol):
    bad = r.status != 0
    return jnp.where(jnp.any(bad), jnp.argmax(bad), -1).astype(jnp.int32)


#: Built-in per-task metrics: name -> (function of (rollout, settle_tol), description).
METRICS: dict[str, tuple[Callable, str]] = {
    "servo_rms": (_rms, "RMS over time of the servo error 2-norm |sigma(q, t)|"),
    "servo_rms_components": (_rms_components, "RMS over time of each servo-constraint, (l,)"),
    "servo_max": (_max, "max over time of |sigma(q, t)|"),
    "servo_final": (_final, "|sigma(q, t)| at the last sample"),
    "constraint_max": (_constraint_max, "max over time and constraints of |phi(q, t)| of the plant"),
    "u_peak": (_u_peak, "max over time of |u_i| per input, (l,)"),
    "settling_time": (_settling, "time after the end of the reference motion (servo params 'T') until |sigma| "
                                 "stays below settle_tol (0: already inside; inf: never)"),
    "status": (_status, "worst step status (jaxctc.Status code, 0 = success); TANGENTIAL when the first failing "
                        "step is TANGENTIAL (the structural cause)"),
    "first_failure": (_first_failure, "index of the first failing step (-1: none)"),
}
METRICS.update(SATURATION_METRICS)  # saturated_share, u_min, servo_max_saturated (input bounds)
_ALWAYS = ("status", "first_failure")

# ------------------------------------------------------------------------------------------------


def configure(plant: Plant, controller, servo_params=None, plant_params=None):
    """The plant and controller of one task: plant params and the controller's servo params set.

    Arguments:
        plant: `Plant`; controller: a controller with a `servo` field (LagrangeCTC,
            DiscretizationCTC, ...).
        servo_params, plant_params: the task's `ServoConstraint.params` and plant `Model.params`
            (None keeps the existing ones).
    Returns:
        (plant, controller).
    """
    if plant_params is not None:
        plant = dataclasses.replace(plant, model=plant.model.replace(params=plant_params))
    if servo_params is not None:
        controller = dataclasses.replace(controller, servo=controller.servo.replace(params=servo_params))
    return plant, controller


def _chunk(plant, controller, ts, q0, qd0, sp, pp, keys, slots, *, substeps, disturbance, disturbance_std,
           noise_std, metrics, settle_tol, sharding, unroll=1, divergence=DEFAULT_DIVERGENCE, delay=0):
    """Metrics of every task of a chunk, and the full Trajectories of the rows `slots` (K,)."""
    d_std = np.asarray(disturbance_std, np.float64) if isinstance(disturbance_std, tuple) else disturbance_std
    n_std = np.asarray(noise_std, np.float64) if isinstance(noise_std, tuple) else noise_std

    def one(q0, qd0, sp, pp, key):
        pl, ct = configure(plant, controller, sp, pp)
        opts = LoopOptions(disturbance=disturbance, disturbance_std=d_std, noise_std=n_std, divergence=divergence,
                           delay=delay, unroll=unroll)
        roll = closed_loop(pl, ct, q0, qd0, ts, substeps=substeps, options=opts, key=key, throw=False)  # per-task status: a failing task must not stop the batch
        t_end = motion_end(ct.servo.params, ts[0])
        out = {name: (fn(roll, settle_tol, t_end) if getattr(fn, "motion_end", False) else fn(roll, settle_tol))
               for name, fn in metrics}
        return out, roll

    out, rolls = jax.vmap(one)(q0, qd0, sp, pp, keys)
    if sharding is not None:
        out = jax.tree_util.tree_map(lambda x: jax.lax.with_sharding_constraint(x, sharding), out)
    kept = jax.tree_util.tree_map(lambda x: jnp.take(x, slots, axis=0), rolls)
    return out, kept


_chunk_jit = _config.jit(
    _chunk,
    static_argnames=("substeps", "disturbance", "disturbance_std", "noise_std", "metrics", "settle_tol", "sharding",
                     "unroll", "divergence", "delay"),
)


def _hashable(x):
    if x is None:
        return 0.0
    a = np.asarray(x, dtype=np.float64)
    return float(a) if a.ndim == 0 else tuple(a.ravel().tolist())


def _to_host(x) -> np.ndarray:
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def _put(x: np.ndarray, sharding):
    """A global array sharded along its first axis, built from the (identical) host copy."""
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


# ------------------------------------------------------------------------------------------------


def _controller_meta(controller) -> dict:
    out = {"name": type(controller).__name__}
    if dataclasses.is_dataclass(controller):
        for f in dataclasses.fields(controller):
            v = getattr(controller, f.name)
            if isinstance(v, (int, float, np.ndarray, jax.Array)) and not isinstance(v, bool):
                a = np.asarray(v)
                if a.size <= 64 and np.issubdtype(a.dtype, np.number):
                    out[f.name] = a.tolist()
    return out


def _fingerprint(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        for leaf in jax.tree_util.tree_leaves(p):
            a = np.asarray(leaf)
            h.update(str((a.dtype.str, a.shape)).encode())
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def evaluate(
    plant: Union[Plant, Model],
    controller: Any,
    tasks: TaskSet,
    ts: Array,
    *,
    substeps: int = 1,
    options: LoopOptions | None = None,
    chunk_size: Optional[int] = None,
    metrics: Optional[Sequence[str]] = None,
    settle_tol: float = DEFAULT_SETTLE_TOL,
    keep: Optional[Sequence[int]] = None,
    progress: bool = True,
    devices: Optional[Sequence[Any]] = None,
    checkpoint: Union[str, os.PathLike, None] = None,
    resume: bool = False,
    on_chunk: Optional[Callable[[int, int], None]] = None,
    metadata: Optional[Mapping[str, Any]] = None,
    throw: bool = False,
) -> BatchResult:
    """Run `closed_loop` for every task of `tasks` (jit + vmap, chunked, sharded); keep metrics.

    Task i runs the closed loop of docs/theory.md, section 5, with the plant params `tasks.plant_params[i]`,
    the controller's servo-constraint (3.3) with params `tasks.servo_params[i]`, the initial state
    (tasks.q0[i], tasks.qd0[i]) and the disturbance / noise key `tasks.keys[i]`.

    Arguments:
        plant: the `Plant` (or a `Model`); its params are replaced per task (if the TaskSet has them).
        controller: `LagrangeCTC`, `DiscretizationCTC` or any controller with a `servo` field.
        tasks: the `TaskSet` (B tasks).
        ts: (N,) control sample times.
        substeps, options: as in `closed_loop` (`LoopOptions`; a random disturbance or noise
            needs `tasks.keys`; ``options.save`` must be "all": the metrics read the whole
            history).  The divergence bounds apply per task, from its own start and reference.
        chunk_size: tasks per jitted call (rounded up to a multiple of the device count);
            default min(B, 64) rounded.  Memory is O(chunk_size * N), independent of B.
        metrics: names of the `METRICS` to compute (default all; "status" and "first_failure"
            are always included).
        settle_tol: threshold on |sigma| of the "settling_time" metric.
        keep: task indices whose full `Trajectory`s are stored (gathered inside the same jitted chunk
            call that computes the metrics, so they are exactly the runs the metrics describe;
            the number of kept tasks per chunk is a static shape: changing it retraces).
        progress: show a tqdm progress bar (tasks done).
        devices: devices to shard the task axis over (default `jax.devices()`: all devices of
            all processes).
        checkpoint: a folder: every finished chunk is written there atomically
            (chunk_00000.npz, ...) with a manifest fingerprinting the evaluation and recording
            each chunk's sha256 and rows.  The folder is locked for the whole call: a second
            writer (another process) gets `jaxctc.ResultFileError` naming the holder (pid, host,
            start time); a lock left by a killed process is taken over with a warning.  The
            chunks stay after the call (the command line removes them once result.npz is written).
        resume: with `checkpoint`, reuse the finished chunks found there (they must belong to the
            same evaluation: same tasks, ts, plant, controller and options, else
            `jaxctc.ResultFileError`, a ValueError).  Only chunks whose file matches the recorded
            sha256, run id, index and rows are reused; any other is recomputed with a warning
            naming its file; chunk files without a manifest raise `ResultFileError` (nothing is
            deleted).  The result then carries the checkpoint's ``meta["run_id"]``.
        on_chunk: called as on_chunk(chunk_index, n_chunks) after each chunk is finished (and
            checkpointed); an exception raised there stops the evaluation (the checkpoint stays).
        metadata: extra JSON-able entries for `BatchResult.meta` (e.g. {"model": "crane"}).
        throw: raise `SolverError` if any task failed (after the whole batch ran).

    Every task gets the checks `closed_loop` applies to one start, as its status instead of an
    exception: a start off phi = 0, phi' = 0 is INCONSISTENT, a non-finite one NONFINITE; the
    other tasks' results are bitwise those of a batch without it.  float32 starts are converted
    to float64 with a warning; the gains, `ts` and the options are checked before anything runs.

    Returns:
        `BatchResult` (metrics (B, ...) per task, status per task, kept trajectories, metadata).
    """
    _config.require_x64("evaluate")
    plant = Plant.of(plant, "evaluate")
    if not isinstance(tasks, TaskSet):
        raise TypeError(f"evaluate: argument 'tasks' must be a jaxctc.TaskSet, got {type(tasks).__name__}")
    if not isinstance(controller, Controller):
        raise TypeError(f"evaluate: argument 'controller' must be a jaxctc.Controller, got {type(controller).__name__}")
    B = len(tasks)
    if B == 0:
        raise ValueError("evaluate: the TaskSet is empty")
    ts_host = np.asarray(ts, dtype=np.float64)
    if ts_host.ndim != 1 or ts_host.shape[0] < 2 or not np.all(np.diff(ts_host) > 0):
        raise ValueError(f"evaluate: 'ts' must be a strictly increasing 1-D grid of at least 2 times, got shape {ts_host.shape}")
    names = list(METRICS) if metrics is None else list(metrics)
    bad = [m for m in names if m not in METRICS]
    if bad:
        raise ValueError(f"evaluate: unknown metric(s) {bad}; available: {list(METRICS)}")
    for m in _ALWAYS:
        if m not in names:
            names.append(m)
    metric_fns = tuple((m, METRICS[m][0]) for m in names)
    opts = LoopOptions.of(options, "evaluate").only(
        ("disturbance", "disturbance_std", "noise_std", "divergence", "delay", "unroll"), "evaluate")
    disturbance, disturbance_std, noise_std = opts.disturbance, opts.disturbance_std, opts.noise_std
    unroll, delay, divergence, random = opts.unroll, opts.delay, opts.divergence, opts.random
    if random and tasks.keys is None:
        raise ValueError("evaluate: a nonzero LoopOptions.disturbance_std or noise_std needs per-task keys (TaskSet.keys)")
    substeps = checks.positive_int(substeps, "substeps", "evaluate")
    checks.controller_gains(controller, f"evaluate: {type(controller).__name__}")
    checks.controller_gains(plant, "evaluate: plant")
    keep_idx = np.zeros((0,), np.int64) if keep is None else np.asarray(sorted(set(int(k) for k in keep)), np.int64)
    if keep_idx.size and (keep_idx.min() < 0 or keep_idx.max() >= B):
        raise ValueError(f"evaluate: 'keep' indices must be in [0, {B}), got {keep_idx.tolist()}")

    devices = list(jax.devices() if devices is None else devices)
    D = len(devices)
    if chunk_size is None:
        chunk_size = min(B, 64)
    chunk = int(math.ceil(checks.positive_int(chunk_size, "chunk_size", "evaluate") / D) * D)
    n_chunks = int(math.ceil(B / chunk))
    mesh = jax.sharding.Mesh(np.asarray(devices), ("tasks",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("tasks"))
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())

    host = tasks.to_numpy()
    q0_host, qd0_host = np.asarray(host.q0), np.asarray(host.qd0)
    if bool(jax.config.jax_enable_x64) and np.float32 in (q0_host.dtype, qd0_host.dtype):
        q0_host, qd0_host = (np.asarray(a) for a in checks.warn_float32(
            (q0_host, qd0_host), "evaluate", reason="jaxctc computes in float64 (the model's data are float64)"))
        host = host.replace(q0=q0_host, qd0=qd0_host)
    if not random:
        host = host.replace(keys=None)
    static = dict(substeps=substeps, unroll=unroll, disturbance=disturbance,
                  disturbance_std=_hashable(disturbance_std) if random else 0.0,
                  noise_std=_hashable(noise_std) if random else 0.0,
                  settle_tol=float(settle_tol), divergence=divergence,
                  **({"delay": delay} if delay else {}))  # delay=0 keeps older fingerprints
    ts_dev = jax.device_put(jnp.asarray(ts_host), replicated)
    plant_dev = jax.device_put(plant, replicated)
    ctrl_dev = jax.device_put(controller, replicated)
    is_main = jax.process_index() == 0

    fingerprint = _fingerprint(host.q0, host.qd0, host.servo_params, host.plant_params, host.keys, ts_host,
                               plant, controller, np.asarray([chunk]), keep_idx,
                               np.frombuffer(json.dumps([names, repr(static), type(controller).__name__,
                                                         B]).encode(), np.uint8))

    chunk_of_kept = keep_idx // chunk
    n_slots = int(np.bincount(chunk_of_kept).max()) if keep_idx.size else 0
    ckdir = None if checkpoint is None else os.fspath(checkpoint)
    run_id = new_run_id()
    ckpt = None  # locked (process 0), verified, resumed with the checkpoint's run id: checkpoint.open_checkpoint
    if ckdir is not None:
        ckpt = open_checkpoint(ckdir, fingerprint, n_chunks, resume=resume, write=is_main, run_id=run_id,
                               rows=[min(chunk, B - i * chunk) for i in range(n_chunks)],
                               kept=[keep_idx[chunk_of_kept == i].tolist() for i in range(n_chunks)],
                               tasks=B, chunk_size=chunk, chunks=n_chunks)
        run_id = ckpt.run_id
    done = {} if ckpt is None else ckpt.done

    from tqdm.auto import tqdm

    # labelled "compiling" (with tqdm's elapsed time) until the first computed chunk returns
    bar = tqdm(total=B, unit="task", desc="evaluate (compiling)", disable=not progress or not is_main, leave=False)
    bar.update(sum(min(chunk, B - i * chunk) for i in done))
    try:
        for i in range(n_chunks):
            if i in done:
                continue
            lo, hi = i * chunk, min((i + 1) * chunk, B)
            idx = np.arange(lo, lo + chunk)
            idx[idx >= hi] = lo  # pad with the chunk's first task: same shapes, one trace
            part = host[idx]
            args = [jax.tree_util.tree_map(lambda x: _put(x, sharding), leaf)
                    for leaf in (part.q0, part.qd0, part.servo_params, part.plant_params, part.keys)]
            mine = keep_idx[chunk_of_kept == i] - lo
            slots = np.zeros((n_slots,), np.int32)
            slots[: mine.size] = mine
            out, rolls = _chunk_jit(plant_dev, ctrl_dev, ts_dev, *args, jax.device_put(jnp.asarray(slots), replicated),
                                    metrics=metric_fns, sharding=sharding, **static)
            res = {k: _to_host(v)[: hi - lo] for k, v in out.items()}
            for name in Trajectory.ARRAYS:  # not stats (empty in a closed loop)
                res[TRAJECTORY + name] = _to_host(getattr(rolls, name))[: mine.size]
            res["kept"] = (mine + lo).astype(np.int64)
            done[i] = res
            if ckpt is not None:
                save_chunk(ckpt, i, res)
            bar.set_description_str("evaluate", refresh=False)
            bar.update(hi - lo)
            if on_chunk is not None:
                on_chunk(i, n_chunks)
    finally:
        bar.close()
        if ckpt is not None:
            ckpt.close()  # release the folder's lock (the chunks stay until the caller removes them)

    def gather(key):  # the chunks' rows in task order (kept tasks: in the sorted order of keep_idx)
        return np.concatenate([done[i][key] for i in range(n_chunks)], axis=0)

    result_metrics = {k: gather(k) for k, _ in metric_fns}
    trajectories = {}
    if keep_idx.size:
        if any("kept" not in done[i] for i in range(n_chunks)) or not np.array_equal(gather("kept"), keep_idx):
            raise ResultFileError(ckdir, "evaluate: the checkpoint's chunks do not hold the kept trajectories (written "
                                         "by another version); use another folder or resume=False to start over")
        trajectories = {name: gather(TRAJECTORY + name) for name in Trajectory.ARRAYS}

    meta = dict(
        format=FORMAT_VERSION,
        jaxctc_version=__version__,
        jax_version=jax.__version__,
        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        tasks=B,
        chunk_size=chunk,
        chunks=n_chunks,
        devices=D,
        processes=jax.process_count(),
        platform=devices[0].platform,
        controller=_controller_meta(controller),
        plant=dict(alpha=_hashable(plant.alpha), beta=_hashable(plant.beta), method=type(plant.method).__name__),
        ts=dict(t0=float(ts_host[0]), t_final=float(ts_host[-1]), samples=int(ts_host.shape[0]),
                dt=float(ts_host[1] - ts_host[0])),
        substeps=int(substeps),
        disturbance_std=_hashable(disturbance_std),
        noise_std=_hashable(noise_std),
        deterministic_disturbance=None if disturbance is None else getattr(disturbance, "__name__", repr(disturbance)),
        settle_tol=float(settle_tol),
        divergence=None if divergence is None else dataclasses.asdict(divergence),
        metrics=names,
        fingerprint=fingerprint,
        run_id=run_id,
    )
    meta.update({k: v for k, v in tasks.meta})
    if metadata:
        meta.update(dict(metadata))
    meta = json.loads(json.dumps(meta, default=json_default))
    result = BatchResult(metrics=result_metrics, ts=ts_host, kept=keep_idx, trajectories=trajectories, meta=meta)
    if throw and not np.all(result.ok):
        bad = np.flatnonzero(~result.ok)
        code = Status(int(result.status[bad[0]]))
        raise SolverError(
            f"evaluate: {bad.size} of {B} tasks failed; first: task {int(bad[0])} at step "
            f"{int(result.metrics['first_failure'][bad[0]])}: {code.name} ({code.explanation})", code, (int(bad[0]),))
    return result

