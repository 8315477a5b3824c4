"""Checkpoints of `jaxctc.evaluate`.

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

import datetime
import json
import os
import socket
import warnings
from typing import Mapping, Optional, Sequence, Union

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: checkpoints are not locked
    fcntl = None

import numpy as np

from .results import TRAJECTORY, ResultFileError, _atomic_write, _read_npz, _sha256, atomic_savez, new_run_id

__all__ = ["CHECKPOINT_FORMAT", "Checkpoint", "open_checkpoint", "save_chunk", "remove_checkpoint", "checkpoint_run_id"]

#: Version of the checkpoint manifest (2: run id, lock, per-chunk sha256 and rows).
CHECKPOINT_FORMAT = 2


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
