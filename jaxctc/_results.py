"""Result files and checkpoints of `jaxctc.evaluate`: `BatchResult`, `load`, atomic writes.

A result file is one .npz: ``metric/<name>`` (B, ...) per metric, ``ts``, ``kept`` (K,) and
``trajectory/<Rollout field>`` (K, N, ...) for the kept tasks, and ``meta.json`` (the metadata as
a JSON string).  A checkpoint folder holds ``manifest.json`` (the fingerprint of the evaluation)
and one ``chunk_<i>.npz`` per finished chunk: its metrics under their bare names and its kept
tasks under the same ``kept`` and ``trajectory/`` keys as a result file.  Every file is written
to a temporary file in its folder and moved into place (`os.replace`), so a reader or a kill
never sees a half-written file.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from typing import Callable, Mapping, Union

import jax
import numpy as np

from ._simulate import Rollout
from ._status import Status

__all__ = ["BatchResult", "load", "FORMAT_VERSION", "TRAJECTORY", "json_default", "atomic_savez",
           "open_checkpoint", "save_chunk"]

FORMAT_VERSION = 1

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

    def save(self, path: Union[str, os.PathLike]) -> str:
        """Write the result to `path` (an .npz: arrays plus the JSON metadata), atomically.

        The file is written to a temporary file in the same folder and moved into place with
        `os.replace`, so a reader (or a kill) never sees a half-written file.  Load with
        `jaxctc.load`.  Returns the path written.
        """
        path = os.fspath(path)
        if not path.endswith(".npz"):
            path += ".npz"
        arrays = self._arrays()
        arrays["meta.json"] = np.asarray(json.dumps(self.meta, sort_keys=True, default=json_default))
        atomic_savez(path, arrays)
        return path


def load(path: Union[str, os.PathLike]) -> BatchResult:
    """Read a `BatchResult` written by `BatchResult.save`.

    Raises:
        OSError: missing or unreadable file; ValueError: not a jaxctc result file.
    """
    path = os.fspath(path)
    if not os.path.exists(path) and os.path.exists(path + ".npz"):
        path += ".npz"
    with np.load(path, allow_pickle=False) as z:
        if "meta.json" not in z.files:
            raise ValueError(f"jaxctc.load: {path} is not a jaxctc result file (no 'meta.json' entry)")
        meta = json.loads(str(z["meta.json"]))

        def strip(prefix):
            return {k[len(prefix):]: z[k] for k in z.files if k.startswith(prefix)}

        return BatchResult(metrics=strip(METRIC), ts=z["ts"], kept=z["kept"], trajectories=strip(TRAJECTORY), meta=meta)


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


def _atomic_write(path: str, write: Callable, mode: str, suffix: str = "") -> None:
    """write(file) into a temporary file next to `path`, fsync, then os.replace it onto `path`."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=folder)
    try:
        with os.fdopen(fd, mode) as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_savez(path: str, arrays: Mapping[str, np.ndarray]) -> None:
    """np.savez(path, **arrays), atomically."""
    _atomic_write(path, lambda fh: np.savez(fh, **arrays), "wb", ".npz")


def _chunk_file(folder: str, i: int) -> str:
    return os.path.join(folder, f"chunk_{i:05d}.npz")


def open_checkpoint(folder: str, fingerprint: str, n_chunks: int, *, resume: bool, write: bool,
                    **manifest) -> dict[int, dict[str, np.ndarray]]:
    """Prepare the checkpoint folder of an evaluation; return the finished chunks to reuse.

    With `resume` and a manifest in `folder`: the manifest's fingerprint must equal `fingerprint`
    (else ValueError), and the chunk files found there are returned as {chunk index: arrays}.
    Otherwise, when `write` (process 0), old chunk files are removed and a new manifest
    (fingerprint, `manifest` entries, format) is written; {} is returned.
    """
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, "manifest.json")
    done: dict[int, dict[str, np.ndarray]] = {}
    if resume and os.path.exists(path):
        with open(path) as fh:
            old = json.load(fh)
        if old.get("fingerprint") != fingerprint:
            raise ValueError(
                f"evaluate: the checkpoint in {folder} belongs to a different evaluation (other tasks, "
                "grid, plant, controller or options); use another folder or resume=False to start over"
            )
        for i in range(n_chunks):
            if os.path.exists(_chunk_file(folder, i)):
                with np.load(_chunk_file(folder, i), allow_pickle=False) as z:
                    done[i] = {k: z[k] for k in z.files}
    elif write:
        for f in os.listdir(folder):
            if f.startswith("chunk_") and f.endswith(".npz"):
                os.unlink(os.path.join(folder, f))
        text = json.dumps(dict(fingerprint=fingerprint, **manifest, format=FORMAT_VERSION))
        _atomic_write(path, lambda fh: fh.write(text), "w")
    return done


def save_chunk(folder: str, i: int, arrays: Mapping[str, np.ndarray]) -> None:
    """Write the arrays of finished chunk i into the checkpoint folder, atomically."""
    atomic_savez(_chunk_file(folder, i), arrays)
