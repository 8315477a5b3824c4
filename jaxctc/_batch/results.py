"""Result files of `jaxctc.evaluate`: `BatchResult`, `load`, atomic writes (checkpoints: `checkpoint`).

A result file is one .npz: ``metric/<name>`` (B, ...) per metric, ``ts``, ``kept`` (K,) and
``trajectory/<Trajectory array field>`` (K, N, ...) for the kept tasks, and ``meta.json`` (the metadata as
a JSON string, with the ``run_id`` of the evaluation that produced it and the layout's version
``format`` = `FORMAT_VERSION`).  `load` checks all of it (the format version, every metric has B
rows, every trajectory K) and raises `ResultFileError` naming the file and what is wrong.  `BatchResult.save` refuses to replace a result file of another run unless
``overwrite=True``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import tempfile
import uuid
import zipfile
import zlib
from typing import Callable, Mapping, Optional, Union

import jax
import numpy as np

from .._simulate import Trajectory
from .._status import Status

__all__ = ["BatchResult", "load", "ResultFileError", "FORMAT_VERSION", "TRAJECTORY", "json_default", "atomic_savez",
           "check_overwrite", "new_run_id"]

FORMAT_VERSION = 1


class ResultFileError(ValueError):
    """A result file or checkpoint that cannot be used as it is.

    Raised by `jaxctc.load` (truncated or empty file, bad CRC, missing entry, an array whose
    leading dimension is not the task count, bad metadata), by `jaxctc.evaluate` with a
    checkpoint (a folder in use by another process, a checkpoint of another evaluation, a
    truncated manifest, chunks without a manifest) and by `BatchResult.save` (a result file of
    another run in the way).  The message names the file and what is wrong; ``path`` and
    ``problem`` hold the two parts.  The command line prints it as one line and exits with 2.
    """

    def __init__(self, path, problem: str):
        self.path = os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):  # picklable (e.g. across multiprocessing) despite the two-part constructor
        return type(self), (self.path, self.problem)


def new_run_id() -> str:
    """A fresh run id (random, 16 hex digits) for one evaluation."""
    return uuid.uuid4().hex[:16]

#: Key prefixes in result files (TRAJECTORY also in checkpoint chunks).
METRIC, TRAJECTORY = "metric/", "trajectory/"


@dataclasses.dataclass
class BatchResult:
    """Per-task metrics of a batch evaluation (and the trajectories of a few kept tasks).

    Fields:
        metrics: {name: (B, ...) numpy array}, see the `metrics` argument of `jaxctc.evaluate`
            (always "status" and "first_failure").
        ts: (N,) control sample times.
        kept: indices (K,) of the tasks whose full trajectories are stored.
        trajectories: {Trajectory array field (`Trajectory.ARRAYS`): (K, N, ...)} for the kept tasks (empty if none).
        meta: JSON-able metadata (jaxctc version, model, controller and gains, seed, ts, date,
            chunk size, devices, ...).
    """

    metrics: dict
    ts: np.ndarray
    kept: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0,), np.int64))
    trajectories: dict = dataclasses.field(default_factory=dict)
    meta: dict = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.metrics["status"].shape[0])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.metrics[name]

    @property
    def status(self) -> np.ndarray:
        """(B,) worst step status per task (`jaxctc.Status` codes)."""
        return self.metrics["status"]

    @property
    def ok(self) -> np.ndarray:
        """(B,) bool: tasks whose every step succeeded."""
        return self.metrics["status"] == 0

    def status_counts(self) -> dict[str, int]:
        """{status name: number of tasks} for the statuses that occur."""
        s = self.status
        return {Status(int(c)).name: int(np.sum(s == c)) for c in np.unique(s)}

    def trajectory(self, task: int) -> Trajectory:
        """The stored `Trajectory` of a kept task (by its task index; empty stats)."""
        where = np.flatnonzero(self.kept == task)
        if where.size == 0:
            raise KeyError(f"BatchResult: task {task} was not kept; kept tasks: {self.kept.tolist()} "
                           "(pass keep=[...] to jaxctc.evaluate)")
        j = int(where[0])
        return Trajectory(**{name: self.trajectories[name][j] for name in Trajectory.ARRAYS})

    def summary(self) -> str:
        """A text table: the shape (tasks, steps, time span), the task statuses by name with their
        counts and the first failure (task, step, time), the worst servo and constraint residual
        over all tasks (with the task), then quantiles of the error metrics over the successful
        tasks and the peak inputs (the style of `jaxctc.Trajectory.summary`)."""
        ts = np.asarray(self.ts)
        span = f", t = {float(ts[0]):.6g} .. {float(ts[-1]):.6g} s" if ts.size else ""
        lines = [f"{len(self)} tasks x {ts.size} steps{span}, {self.meta.get('model', '?')} / "
                 f"{self.meta.get('controller', {}).get('name', '?')}"]
        lines.append("status: " + ", ".join(f"{k} {v}" for k, v in self.status_counts().items()))
        lines += self._first_failure_and_worst(ts)
        ok = self.ok
        qs = (0.0, 0.5, 0.9, 0.99, 1.0)
        head = f"{'metric (ok tasks)':<24}" + "".join(f"{'p' + format(100 * q, 'g'):>12}" for q in qs)
        lines += [head, "-" * len(head)]
        for name in ("servo_rms", "servo_max", "servo_final", "constraint_max", "settling_time"):
            if name not in self.metrics:
                continue
            v = np.asarray(self.metrics[name], np.float64)[ok]
            row = "".join(f"{x:>12.3e}" for x in np.quantile(v, qs, method="nearest")) if v.size else "   (no successful task)"
            lines.append(f"{name:<24}{row}")
        if "u_peak" in self.metrics and ok.any():
            up = np.asarray(self.metrics["u_peak"])[ok]
            names = self.meta.get("input_names") or [f"u{i}" for i in range(up.shape[1])]
            for i, nm in enumerate(names):
                row = "".join(f"{x:>12.3e}" for x in np.quantile(up[:, i], qs, method="nearest"))
                lines.append(f"{'|' + nm + '| peak':<24}{row}")
        return "\n".join(lines)

    def _first_failure_and_worst(self, ts: np.ndarray) -> list[str]:
        """`summary` lines: the first failure (earliest step, then lowest task) and the worst
        servo_max / constraint_max over every task (NaN counts as worst)."""
        lines = []
        ff = np.asarray(self.metrics["first_failure"])
        if np.any(ff >= 0):
            failed = np.flatnonzero(ff >= 0)
            i = int(failed[np.argmin(ff[failed])])  # the earliest step; among equal steps the lowest task
            at = f" (t = {float(ts[ff[i]]):.6g} s)" if 0 <= ff[i] < ts.size else ""
            lines.append(f"first failure: task {i} at step {int(ff[i])}{at} (task status "
                         f"{Status(int(self.status[i])).name}); "
                         f"{int(np.sum(~self.ok))} of {len(self)} tasks failed")
        else:
            lines.append("first failure: none")
        for name, label in (("servo_max", "servo residual |sigma|"), ("constraint_max", "constraint residual |phi|")):
            if name not in self.metrics or not len(self):
                continue
            v = np.asarray(self.metrics[name], np.float64)
            i = int(np.argmax(np.where(np.isnan(v), np.inf, v)))
            lines.append(f"worst {label}: {v[i]:.3e} (task {i}, all tasks)")
        return lines

    # --- files ------------------------------------------------------------------------------------
    def _arrays(self) -> dict[str, np.ndarray]:
        arrays = {f"{METRIC}{k}": np.asarray(v) for k, v in self.metrics.items()}
        arrays["ts"] = np.asarray(self.ts)
        arrays["kept"] = np.asarray(self.kept, np.int64)
        arrays.update({f"{TRAJECTORY}{k}": np.asarray(v) for k, v in self.trajectories.items()})
        return arrays

    def save(self, path: Union[str, os.PathLike], *, overwrite: bool = False) -> str:
        """Write the result to `path` (an .npz: arrays plus the JSON metadata), atomically.

        The file is written to a temporary file in the same folder and moved into place with
        `os.replace`, so a reader (or a kill) never sees a half-written file; its mode is the
        usual 0666 less the umask (0644 by default).  The arrays are streamed into the file (no
        second copy of them in memory).  ``meta["format"]`` is written as `FORMAT_VERSION`.
        Load with `jaxctc.load`.

        A file already at `path` is replaced only if it holds a result of the same run (the same
        ``meta["run_id"]``, e.g. the same result saved twice) or if `overwrite` is true; else
        `ResultFileError` (so two runs writing into one folder do not silently replace each
        other's results).  Returns the path written.
        """
        path = os.fspath(path)
        if not path.endswith(".npz"):
            path += ".npz"
        if not overwrite:
            check_overwrite(path, self.meta.get("run_id"))
        arrays = self._arrays()
        meta = dict(self.meta, format=FORMAT_VERSION)  # the layout written here is this version's
        arrays["meta.json"] = np.asarray(json.dumps(meta, sort_keys=True, default=json_default))
        atomic_savez(path, arrays)
        return path


def check_overwrite(path: Union[str, os.PathLike], run_id: Optional[str], flag: str = "overwrite=True") -> None:
    """Raise `ResultFileError` if `path` exists and is not a result file of run `run_id`.

    `flag` is how the caller's user says "replace it" (``overwrite=True``, ``--overwrite``).
    """
    path = os.fspath(path)
    if not os.path.lexists(path):
        return
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta.json"]))
    except Exception as e:
        raise ResultFileError(path, f"exists and is not a readable jaxctc result file ({_why(e)}); pass {flag} to "
                                    "replace it, or write elsewhere") from None
    old = meta.get("run_id")
    if run_id is None or old != run_id:
        raise ResultFileError(
            path, f"holds the result of another run (run id {old}, written {meta.get('date', '?')}, "
                  f"command {meta.get('command')!r}); " + (f"this run is {run_id}" if run_id else "this is a new run")
                  + f": pass {flag} to replace it, or write elsewhere")


def _why(e: BaseException) -> str:
    """A short description of a read error."""
    if isinstance(e, EOFError) or (isinstance(e, ValueError) and "empty" in str(e).lower()):
        return "empty or truncated file"
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def _read_npz(path: str) -> dict[str, np.ndarray]:
    """Every array of an .npz, read now (so that CRC errors show here).

    Raises OSError if the file cannot be opened (missing, permissions), `ResultFileError` if its
    content is not a readable npz (empty, truncated, bad CRC, pickled data, ...).
    """
    if os.path.isfile(path) and os.path.getsize(path) == 0:
        raise ResultFileError(path, "is empty (0 bytes)")
    with open(path, "rb") as fh:  # OSError for a missing or unreadable file
        try:
            z = np.load(fh, allow_pickle=False)
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError("a single .npy array, not an .npz archive")
            with z:
                return {k: z[k] for k in z.files}
        except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, KeyError, OSError, AttributeError) as e:
            raise ResultFileError(path, f"is not a readable .npz file ({_why(e)}; truncated or corrupted?)") from None


def _leading(path: str, arrays: Mapping[str, np.ndarray], keys, rows: int, what: str) -> None:
    for k in keys:
        a = arrays[k]
        if a.ndim == 0 or a.shape[0] != rows:
            raise ResultFileError(path, f"entry {k!r} has shape {a.shape}, expected a leading dimension of "
                                        f"{rows} ({what}); the file is inconsistent (truncated or edited?)")


def load(path: Union[str, os.PathLike]) -> BatchResult:
    """Read a `BatchResult` written by `BatchResult.save`, checking it.

    Every entry is read and checked: the metadata is valid JSON, ``meta["format"]`` is
    `FORMAT_VERSION` (the layout this version reads and writes), every metric named in
    ``meta["metrics"]`` (and "status") is there, every metric has one row per task
    (``meta["tasks"]``), ``kept`` holds K task indices in range, every trajectory has K rows and
    one sample per entry of ``ts``.

    Raises:
        OSError: a missing or unreadable file.
        ResultFileError (a ValueError): anything wrong with its content (empty, truncated, bad
            CRC, not a jaxctc result file, a missing or other format version, a missing entry, an
            array of the wrong length); the message names the file and the problem.
    """
    path = os.fspath(path)
    if not os.path.exists(path) and os.path.exists(path + ".npz"):
        path += ".npz"
    z = _read_npz(path)
    if "meta.json" not in z:
        raise ResultFileError(path, "is not a jaxctc result file (no 'meta.json' entry)")
    try:
        meta = json.loads(str(z["meta.json"]))
    except ValueError as e:
        raise ResultFileError(path, f"its 'meta.json' entry is not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise ResultFileError(path, "its 'meta.json' entry is not a JSON object")
    found = meta.get("format")
    if isinstance(found, bool) or found != FORMAT_VERSION:
        raise ResultFileError(
            path, ("has no format version in its metadata (meta['format'] missing)" if "format" not in meta else
                   f"is a result file of format {found!r}") + f"; this jaxctc reads format {FORMAT_VERSION} only "
                   "(the file was written by another jaxctc version, or its metadata was edited): load it with the "
                   "jaxctc version that wrote it, or evaluate again")
    names = list(meta.get("metrics") or [])
    for name in names + ["status"]:
        if METRIC + name not in z:
            raise ResultFileError(path, f"has no entry {METRIC + name!r} (metric {name!r} of meta['metrics']); "
                                        "the file is incomplete")
    for k in ("ts", "kept"):
        if k not in z:
            raise ResultFileError(path, f"has no entry {k!r}; the file is incomplete")
    B = meta.get("tasks", z[METRIC + "status"].shape[0] if z[METRIC + "status"].ndim else -1)
    if not isinstance(B, int) or isinstance(B, bool):
        raise ResultFileError(path, f"its metadata entry 'tasks' must be the task count, got {B!r}")
    metric_keys = [k for k in z if k.startswith(METRIC)]
    _leading(path, z, metric_keys, int(B), f"meta['tasks'] = {B} tasks")
    kept, ts = z["kept"], z["ts"]
    in_range = kept.size == 0 or (kept.min() >= 0 and kept.max() < B)
    if kept.ndim != 1 or not np.issubdtype(kept.dtype, np.integer) or not in_range:
        raise ResultFileError(path, f"entry 'kept' must hold task indices in [0, {B}), got {kept.dtype} {kept.shape}")
    if ts.ndim != 1:
        raise ResultFileError(path, f"entry 'ts' must be 1-D, got shape {ts.shape}")
    traj_keys = [k for k in z if k.startswith(TRAJECTORY)]
    _leading(path, z, traj_keys, kept.shape[0], f"{kept.shape[0]} kept tasks")
    if kept.size:
        missing = [name for name in Trajectory.ARRAYS if TRAJECTORY + name not in z]
        if missing:
            raise ResultFileError(path, f"has no entries {[TRAJECTORY + m for m in missing]} for its kept tasks")
        for k in traj_keys:
            if z[k].ndim < 2 or z[k].shape[1] != ts.shape[0]:
                raise ResultFileError(path, f"entry {k!r} has shape {z[k].shape}, expected {ts.shape[0]} samples "
                                            "(the length of 'ts') in its second dimension")

    def strip(prefix):
        return {k[len(prefix):]: z[k] for k in z if k.startswith(prefix)}

    return BatchResult(metrics=strip(METRIC), ts=ts, kept=kept, trajectories=strip(TRAJECTORY), meta=meta)


def json_default(x):
    """`json.dumps` fallback: numpy scalars and arrays as numbers and lists, tuples as lists, else repr."""
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, (np.ndarray, jax.Array)):
        return np.asarray(x).tolist()
    if isinstance(x, tuple):
        return list(x)
    return repr(x)


def _umask() -> int:
    """The process's umask (read from /proc where possible: os.umask can only be read by setting it)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _atomic_write(path: str, write: Callable, mode: str, suffix: str = "", digest: bool = False) -> Optional[str]:
    """write(file) into a temporary file next to `path`, fsync, then os.replace it onto `path`.

    The file gets mode 0666 less the umask (as `open` would give it), not mkstemp's 0600.  With
    `digest`, returns the sha256 (hex) of the temporary file as written (read back before the
    replace, so it is the digest of the file that lands at `path`).
    """
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=folder)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, mode) as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        sha = _sha256(tmp) if digest else None
        os.replace(tmp, path)
        return sha
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """The bytes of np.savez(**arrays) (in memory; `atomic_savez` streams to the file instead)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _out_of_memory(e: BaseException) -> bool:
    """Whether a MemoryError is `e` or in its chain (zipfile's cleanup after a MemoryError in a
    write raises "I/O operation on closed file", hiding the cause)."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, MemoryError):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


def atomic_savez(path: str, arrays: Mapping[str, np.ndarray]) -> str:
    """np.savez(path, **arrays), atomically; returns the sha256 (hex) of the file written.

    The arrays are streamed into the temporary file (numpy writes each in buffered pieces), so
    writing needs no copy of the whole archive in memory.  Out of memory while writing: a
    MemoryError naming the file and the size of the arrays (not zipfile's "I/O operation on
    closed file" that follows it)."""
    try:
        return _atomic_write(path, lambda fh: np.savez(fh, **arrays), "wb", ".npz", digest=True)
    except Exception as e:
        if not _out_of_memory(e):
            raise
        size = sum(np.asarray(a).nbytes for a in arrays.values())
        raise MemoryError(f"{path}: out of memory while writing the file ({size / 1e9:.3g} GB of arrays); free "
                          "memory, or keep fewer trajectories") from None


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
