"""Result files and checkpoints of `jaxctc.evaluate`: `BatchResult`, `load`, atomic writes.

A result file is one .npz: ``metric/<name>`` (B, ...) per metric, ``ts``, ``kept`` (K,) and
``trajectory/<Rollout field>`` (K, N, ...) for the kept tasks, and ``meta.json`` (the metadata as
a JSON string, with the ``run_id`` of the evaluation that produced it).  `load` checks all of it
(every metric has B rows, every trajectory K) and raises `ResultFileError` naming the file and
what is wrong.  `BatchResult.save` refuses to replace a result file of another run unless
``overwrite=True``.

A checkpoint folder (`open_checkpoint`) holds ``manifest.json`` (the fingerprint of the
evaluation, its run id, and under "finished" for every finished chunk the sha256 of its file, its
row count and its kept tasks), one ``chunk_<i>.npz`` per finished chunk (its metrics under their bare names,
its kept tasks under the same ``kept`` and ``trajectory/`` keys as a result file, and
``chunk.json``: run id, fingerprint, index, rows) and ``lock``, which the writing process holds
with an exclusive `fcntl.flock` for as long as it runs (the kernel releases it when the process
dies, even by SIGKILL; the file records pid, host, start time and run id of the holder).  On
resume a chunk is reused only if its file hashes to the recorded sha256 and its content
(run id, fingerprint, index, rows, kept tasks) is the expected one; any other chunk is
recomputed, with a warning naming the file.  Every file is written to a temporary file in its
folder and moved into place (`os.replace`), so a reader or a kill never sees a half-written
file; files get the usual mode (0666 less the umask, 0644 by default), not mkstemp's 0600.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import io
import json
import os
import socket
import tempfile
import uuid
import warnings
import zipfile
import zlib
from typing import Callable, Mapping, Optional, Sequence, Union

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: checkpoints are not locked
    fcntl = None

import jax
import numpy as np

from ._simulate import Rollout
from ._status import Status

__all__ = ["BatchResult", "load", "ResultFileError", "FORMAT_VERSION", "CHECKPOINT_FORMAT", "TRAJECTORY",
           "json_default", "atomic_savez", "Checkpoint", "open_checkpoint", "save_chunk", "remove_checkpoint",
           "checkpoint_run_id", "check_overwrite", "new_run_id"]

FORMAT_VERSION = 1
#: Version of the checkpoint manifest (2: run id, lock, per-chunk sha256 and rows).
CHECKPOINT_FORMAT = 2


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
        trajectories: {Rollout field: (K, N, ...)} for the kept tasks (empty if none).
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

    def trajectory(self, task: int) -> Rollout:
        """The stored `Rollout` of a kept task (by its task index)."""
        where = np.flatnonzero(self.kept == task)
        if where.size == 0:
            raise KeyError(f"BatchResult: task {task} was not kept; kept tasks: {self.kept.tolist()} "
                           "(pass keep=[...] to jaxctc.evaluate)")
        j = int(where[0])
        return Rollout(**{f.name: self.trajectories[f.name][j] for f in dataclasses.fields(Rollout)})

    def summary(self) -> str:
        """A text table: status counts, quantiles of the error metrics, peak inputs."""
        lines = [f"{len(self)} tasks, {self.meta.get('model', '?')} / {self.meta.get('controller', {}).get('name', '?')}"]
        lines.append("status: " + ", ".join(f"{k} {v}" for k, v in self.status_counts().items()))
        ok = self.ok
        qs = (0.0, 0.5, 0.9, 0.99, 1.0)
        head = f"{'metric (ok tasks)':<24}" + "".join(f"{'q' + format(q, 'g'):>12}" for q in qs)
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
        usual 0666 less the umask (0644 by default).  Load with `jaxctc.load`.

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
        arrays["meta.json"] = np.asarray(json.dumps(self.meta, sort_keys=True, default=json_default))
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

    Every entry is read and checked: the metadata is valid JSON, every metric named in
    ``meta["metrics"]`` (and "status") is there, every metric has one row per task
    (``meta["tasks"]``), ``kept`` holds K task indices in range, every trajectory has K rows and
    one sample per entry of ``ts``.

    Raises:
        OSError: a missing or unreadable file.
        ResultFileError (a ValueError): anything wrong with its content (empty, truncated, bad
            CRC, not a jaxctc result file, a missing entry, an array of the wrong length); the
            message names the file and the problem.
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
        missing = [f.name for f in dataclasses.fields(Rollout) if TRAJECTORY + f.name not in z]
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


def _atomic_write(path: str, write: Callable, mode: str, suffix: str = "") -> None:
    """write(file) into a temporary file next to `path`, fsync, then os.replace it onto `path`.

    The file gets mode 0666 less the umask (as `open` would give it), not mkstemp's 0600.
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
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def atomic_savez(path: str, arrays: Mapping[str, np.ndarray]) -> str:
    """np.savez(path, **arrays), atomically; returns the sha256 (hex) of the file written."""
    data = _npz_bytes(arrays)
    _atomic_write(path, lambda fh: fh.write(data), "wb", ".npz")
    return hashlib.sha256(data).hexdigest()


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _chunk_file(folder: str, i: int) -> str:
    return os.path.join(folder, f"chunk_{i:05d}.npz")


def _chunk_files(folder: str) -> list[str]:
    return sorted(f for f in os.listdir(folder) if f.startswith("chunk_") and f.endswith(".npz"))


# --- the lock of a checkpoint folder ------------------------------------------------------------


def _holder_text(h: Mapping) -> str:
    return (f"pid {h.get('pid', '?')} on host {h.get('host', '?')}, started {h.get('started', '?')} "
            f"(run {h.get('run_id', '?')})")


def _pid_alive(pid) -> bool:
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, ValueError, TypeError, OverflowError):
        return True
    return True


def _lock(folder: str, run_id: str) -> Optional[int]:
    """Take the exclusive lock of a checkpoint folder: an fd holding `fcntl.flock` on folder/lock.

    The kernel holds the lock until `_unlock` or the process's death (any signal), so a lock
    left by a dead process is free; its file still names the dead holder, which is reported
    (a warning) when the lock is taken over.  A live holder: `ResultFileError` naming it.
    """
    if fcntl is None:  # pragma: no cover
        return None
    path = os.path.join(folder, "lock")
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            raise ResultFileError(
                folder, f"this checkpoint folder is in use by another evaluation: {_holder_text(holder)}; wait for "
                        "it to finish, or use another folder (command line: another --out)") from None
        except OSError as e:  # a file system without locks: go on unlocked, but say so
            warnings.warn(f"{folder}: cannot lock this checkpoint folder ({e.strerror or e}); another process "
                          "writing there at the same time would not be detected", stacklevel=4)
            os.close(fd)
            return None
        old = _read_holder(fd)
        if old:  # the previous holder did not release it: it died (the kernel freed its flock)
            here = old.get("host") == socket.gethostname()
            state = ("that process is no longer running" if here and not _pid_alive(old.get("pid"))
                     else "its lock was released by the system, so that process has ended")
            warnings.warn(f"{folder}: taking over the stale lock of {_holder_text(old)}: {state}", stacklevel=4)
        text = json.dumps(dict(pid=os.getpid(), host=socket.gethostname(), run_id=run_id,
                               started=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")))
        os.ftruncate(fd, 0)
        os.pwrite(fd, text.encode(), 0)
        os.fsync(fd)
        return fd
    except BaseException:
        os.close(fd)
        raise


def _read_holder(fd: int) -> dict:
    try:
        text = os.pread(fd, 4096, 0).decode()
        return json.loads(text) if text.strip() else {}
    except (OSError, ValueError):
        return {"pid": "?", "host": "?", "started": "?", "run_id": "? (unreadable lock file)"}


def _unlock(fd: Optional[int]) -> None:
    if fd is None:
        return
    try:
        os.ftruncate(fd, 0)  # an empty lock file: released cleanly
        fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


# --- checkpoints ----------------------------------------------------------------------------------


class Checkpoint:
    """An open checkpoint folder of one evaluation (see the module docstring).

    Attributes:
        folder: the folder; run_id: the evaluation's run id (the checkpoint's when resumed);
        done: {chunk index: arrays} of the verified finished chunks to reuse;
        write: whether this process writes (process 0; it holds the lock).
    Use `save(i, arrays)` after each finished chunk and `close()` at the end (releases the lock;
    also a context manager).
    """

    def __init__(self, folder, fingerprint, run_id, done, manifest, write, lock_fd):
        self.folder, self.fingerprint, self.run_id = folder, fingerprint, run_id
        self.done, self.manifest, self.write, self._fd = done, manifest, write, lock_fd

    def save(self, i: int, arrays: Mapping[str, np.ndarray]) -> None:
        """Write finished chunk i (atomically), then record its sha256 and rows in the manifest."""
        if not self.write:
            return
        rows = int(np.asarray(arrays["status"]).shape[0])
        info = dict(run_id=self.run_id, fingerprint=self.fingerprint, index=int(i), rows=rows)
        arrays = dict(arrays, **{"chunk.json": np.asarray(json.dumps(info, sort_keys=True))})
        path = _chunk_file(self.folder, i)
        digest = atomic_savez(path, arrays)
        self.manifest["finished"][str(i)] = dict(file=os.path.basename(path), sha256=digest, rows=rows,
                                               kept=np.asarray(arrays["kept"]).tolist())
        _write_manifest(self.folder, self.manifest)

    def close(self) -> None:
        """Release the lock (the files stay)."""
        fd, self._fd = self._fd, None
        _unlock(fd)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _manifest_path(folder: str) -> str:
    return os.path.join(folder, "manifest.json")


def _write_manifest(folder: str, manifest: Mapping) -> None:
    text = json.dumps(manifest, sort_keys=True)
    _atomic_write(_manifest_path(folder), lambda fh: fh.write(text), "w", ".json")


def _read_manifest(folder: str) -> dict:
    path = _manifest_path(folder)
    with open(path) as fh:
        text = fh.read()
    try:
        m = json.loads(text)
    except ValueError as e:
        raise ResultFileError(path, f"is not valid JSON ({e}; {len(text)} bytes: truncated?); delete the checkpoint "
                                    "folder (or resume=False / no --resume) to start over") from None
    if not isinstance(m, dict):
        raise ResultFileError(path, "is not a JSON object; delete the checkpoint folder to start over")
    return m


def checkpoint_run_id(folder: Union[str, os.PathLike]) -> Optional[str]:
    """The run id recorded in a checkpoint folder's manifest (None: no readable manifest)."""
    try:
        return _read_manifest(os.fspath(folder)).get("run_id")
    except (OSError, ResultFileError):
        return None


def _verify_chunk(folder: str, i: int, record, manifest: Mapping, rows: int, kept: Sequence[int]):
    """The arrays of chunk i if its file is the one recorded and holds what it should, else (None, why)."""
    path = _chunk_file(folder, i)
    if record is None:
        return None, "is not recorded in the manifest (the run stopped before recording it)"
    if not os.path.exists(path):
        return None, "is missing"
    if _sha256(path) != record.get("sha256"):
        return None, "does not match the sha256 recorded in the manifest (edited, truncated or replaced)"
    try:
        z = _read_npz(path)
        info = json.loads(str(z.pop("chunk.json")))
    except (ResultFileError, KeyError, ValueError) as e:
        return None, f"cannot be read ({e})"
    if info.get("run_id") != manifest.get("run_id") or info.get("fingerprint") != manifest.get("fingerprint"):
        return None, f"was written by another run ({info.get('run_id')})"
    if info.get("index") != i:
        return None, f"holds chunk {info.get('index')}, not chunk {i}"
    if "kept" not in z or np.asarray(z["kept"]).tolist() != list(kept):
        got = np.asarray(z["kept"]).tolist() if "kept" in z else None
        return None, f"holds kept tasks {got}, expected {list(kept)}"
    for key, a in z.items():
        want = len(kept) if key.startswith(TRAJECTORY) or key == "kept" else rows
        if a.ndim == 0 or a.shape[0] != want:
            return None, f"entry {key!r} has {a.shape[0] if a.ndim else 0} rows, expected {want}"
    return z, None


def open_checkpoint(folder: Union[str, os.PathLike], fingerprint: str, n_chunks: int, *, resume: bool, write: bool,
                    rows: Sequence[int], kept: Sequence[Sequence[int]], run_id: Optional[str] = None,
                    **manifest) -> Checkpoint:
    """Open the checkpoint folder of an evaluation: lock it, verify what is there, return a `Checkpoint`.

    Arguments:
        folder: the checkpoint folder (created if needed).
        fingerprint: the evaluation's fingerprint (tasks, grid, plant, controller, options).
        n_chunks: number of chunks; rows[i], kept[i]: rows and kept task indices of chunk i.
        resume: reuse the verified finished chunks of the checkpoint there (same fingerprint).
        write: this process writes the files (process 0): it takes the folder's lock first.
        run_id: the run id of a new evaluation (default: a fresh one); a resumed checkpoint keeps
            its own.
        manifest: more JSON-able entries for the manifest (tasks, chunk_size, ...).

    With `resume` and a manifest: its fingerprint must equal `fingerprint` (else
    `ResultFileError`); every recorded chunk whose file hashes to the recorded sha256 and holds
    the expected run id, index, rows and kept tasks is reused; any other chunk file is reported
    (a warning naming it) and recomputed.  With `resume`, chunk files but no manifest:
    `ResultFileError` (they cannot be verified; nothing is deleted).  Without `resume`, old
    chunk files are removed (a warning says how many) and a new manifest is written.

    Raises:
        ResultFileError: the folder is locked by a live process (named), the manifest belongs to
            another evaluation or is not valid JSON, or chunks lack their manifest.
    """
    folder = os.fspath(folder)
    os.makedirs(folder, exist_ok=True)
    run_id = run_id or new_run_id()
    fd = _lock(folder, run_id) if write else None
    try:
        path = _manifest_path(folder)
        done: dict[int, dict[str, np.ndarray]] = {}
        files = _chunk_files(folder)
        if resume and os.path.exists(path):
            old = _read_manifest(folder)
            if old.get("format") != CHECKPOINT_FORMAT or "run_id" not in old:
                raise ResultFileError(path, f"is a checkpoint of format {old.get('format')} (this jaxctc writes "
                                            f"{CHECKPOINT_FORMAT}, with run ids and chunk hashes); its chunks "
                                            "cannot be verified: resume=False (no --resume) to start over")
            if old.get("fingerprint") != fingerprint:
                raise ResultFileError(
                    folder, "the checkpoint here belongs to a different evaluation (other tasks, grid, plant, "
                            "controller or options); use another folder, or start over without resuming "
                            "(resume=False; command line: no --resume)")
            records = old.get("finished") or {}
            for i in range(n_chunks):
                if str(i) not in records and not os.path.exists(_chunk_file(folder, i)):
                    continue
                z, why = _verify_chunk(folder, i, records.get(str(i)), old, rows[i], kept[i])
                if z is None:
                    records.pop(str(i), None)
                    warnings.warn(f"{_chunk_file(folder, i)} {why}: this chunk is recomputed", stacklevel=3)
                else:
                    done[i] = z
            manifest = dict(old, finished={str(i): records[str(i)] for i in done})
            run_id = old["run_id"]
            if write:
                _write_manifest(folder, manifest)
        elif resume and files:
            raise ResultFileError(
                folder, f"holds {len(files)} chunk file(s) but no manifest.json, so they cannot be verified and "
                        "nothing was deleted; to start over, delete the folder or run without resuming "
                        "(resume=False; command line: no --resume), which removes the chunks")
        else:
            manifest = dict(fingerprint=fingerprint, run_id=run_id, **manifest, format=CHECKPOINT_FORMAT, finished={})
            if write:
                if files:
                    warnings.warn(f"{folder}: removing {len(files)} chunk file(s) of an earlier run (not resuming)",
                                  stacklevel=3)
                for f in files:
                    os.unlink(os.path.join(folder, f))
                _write_manifest(folder, manifest)
        if write:  # temporary files of a writer that was killed mid-write
            for f in os.listdir(folder):
                if f.startswith(".tmp-"):
                    os.unlink(os.path.join(folder, f))
        return Checkpoint(folder, fingerprint, run_id, done, manifest, write, fd)
    except BaseException:
        _unlock(fd)
        raise


def save_chunk(checkpoint: Checkpoint, i: int, arrays: Mapping[str, np.ndarray]) -> None:
    """Write the arrays of finished chunk i into the checkpoint (`Checkpoint.save`)."""
    checkpoint.save(i, arrays)


def remove_checkpoint(folder: Union[str, os.PathLike]) -> None:
    """Delete a finished evaluation's checkpoint folder (its chunks, manifest and lock).

    Takes the folder's lock first (`ResultFileError` if another process holds it).
    """
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        return
    fd = _lock(folder, "removing")
    try:
        for f in _chunk_files(folder) + [f for f in os.listdir(folder) if f.startswith(".tmp-")] + ["manifest.json"]:
            if os.path.exists(os.path.join(folder, f)):
                os.unlink(os.path.join(folder, f))
        if os.path.exists(os.path.join(folder, "lock")):
            os.unlink(os.path.join(folder, "lock"))
    finally:
        _unlock(fd)
    try:
        os.rmdir(folder)
    except OSError:  # other files of the user's: leave the folder
        pass
