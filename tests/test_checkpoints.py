"""Issue 16: checkpoints that cannot mix or be corrupted unnoticed, result files that are checked.

Every fault below is injected on purpose (docs/faults.md, "Checkpoints and result files", lists
them with their outcome).  The expected result of every recovery is the uninterrupted evaluation
of the same task set (`clean`, no checkpoint), compared bitwise: a resumed or recomputed chunk
runs the same compiled function on the same inputs, so nothing but bitwise equality is right.
The evaluation is the one `jaxctc evaluate --model planar_arm` runs with the arguments of `CLI`
(tested: the command line's result equals `clean` bitwise), so the subprocesses and the
in-process runs check each other.
"""

import json
import os
import re
import signal
import socket
import stat
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

import jaxctc
import jaxctc.models
from jaxctc import ResultFileError
from jaxctc._cli import main
from jaxctc._batch.evaluate import _chunk_jit, evaluate, load
from jaxctc._batch.tasks import TaskSet

N_TASKS, CHUNK, DT, HORIZON, SEED = 10, 2, 0.01, 0.2, 0  # 5 chunks of 2 tasks, 21 samples
CLI = ["evaluate", "--model", "planar_arm", "--controller", "lagrange", "--tasks", str(N_TASKS), "--seed", str(SEED),
       "--horizon", str(HORIZON), "--dt", str(DT), "--chunk-size", str(CHUNK), "--keep", "1", "--no-plots",
       "--no-progress"]
ENV = dict(os.environ, JAX_PLATFORMS="cpu")


def chunk(folder, i):
    return os.path.join(folder, f"chunk_{i:05d}.npz")


@pytest.fixture(scope="module")
def ex():
    return jaxctc.models.get("planar_arm")


@pytest.fixture(scope="module")
def tasks(ex):
    return TaskSet.sample(ex, N_TASKS, SEED, servo=ex.servo, target_radius=0.1, param_spread=0.1)


@pytest.fixture
def cli(ex, tasks, monkeypatch):
    """`jaxctc._cli.main` in this process, on the same example and task objects as `cfg`
    (models.get builds new model functions on every call, which would compile the evaluation
    again; the sampler compiles per call too).  The subprocess tests run the real thing."""
    real_get, real_sample = jaxctc.models.get, TaskSet.sample.__func__

    def get(name, **kw):
        return ex if (name, kw) == ("planar_arm", {}) else real_get(name, **kw)

    def sample(cls, example, n, seed=0, **kw):
        same = example is ex and (n, seed, kw) == (N_TASKS, SEED, dict(servo=ex.servo, target_radius=0.1,
                                                                         param_spread=0.1))
        return tasks if same else real_sample(cls, example, n, seed, **kw)

    monkeypatch.setattr(jaxctc.models, "get", get)
    monkeypatch.setattr(TaskSet, "sample", classmethod(sample))
    return main


@pytest.fixture(scope="module")
def cfg(ex, tasks):
    """The evaluation `jaxctc evaluate` builds from CLI (see jaxctc/_cli.py, _run_batch)."""
    ts = np.arange(int(round(HORIZON / DT)) + 1) * DT  # = the CLI's jnp.arange(n + 1) * dt
    plant, ctrl = jaxctc.Plant(ex.model), jaxctc.LagrangeCTC(ex.model, ex.servo)

    def run(**kw):
        return evaluate(plant, ctrl, tasks, ts, substeps=1, chunk_size=CHUNK,
                        settle_tol=0.01, keep=[0], progress=False, **kw, options=jaxctc.LoopOptions(disturbance_std=0.2, noise_std=0.0))

    return run


@pytest.fixture(scope="module")
def clean(cfg):
    return cfg()


def assert_bitwise(a, b):
    assert sorted(a.metrics) == sorted(b.metrics)
    for k in a.metrics:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k
    assert sorted(a.trajectories) == sorted(b.trajectories)
    for k in a.trajectories:
        assert np.array_equal(a.trajectories[k], b.trajectories[k], equal_nan=True), k
    assert np.array_equal(a.kept, b.kept) and np.array_equal(a.ts, b.ts)


KILLED = textwrap.dedent(
    """
    import sys, tempfile, time, os
    import jax
    jax.config.update("jax_enable_x64", True)
    import jaxctc._batch.checkpoint as R
    import jaxctc._batch.results as F
    from jaxctc._cli import main
    real = R.Checkpoint.save
    def save(self, i, arrays):
        if i < 2:
            return real(self, i, arrays)
        data = F._npz_bytes(arrays)  # chunk 2: half written into its temporary file, then SIGKILL
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=self.folder)
        os.write(fd, data[: len(data) // 2])
        print("WRITING", flush=True)
        time.sleep(600)
    R.Checkpoint.save = save
    sys.exit(main(sys.argv[1:]))
    """
)


@pytest.fixture(scope="module")
def writer(tmp_path_factory):
    """A real `jaxctc evaluate` process (the command of CLI) that stops in the middle of writing
    chunk 2 (chunks 0 and 1 are written): it holds its checkpoint folder's lock while it waits."""
    out = str(tmp_path_factory.mktemp("writer"))
    ck = os.path.join(out, "checkpoint")
    k = subprocess.Popen([sys.executable, "-c", KILLED, *CLI, "--out", out], env=ENV, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    yield dict(proc=k, out=out, ck=ck)
    if k.poll() is None:
        k.kill()
    k.communicate()


def writing(writer):
    """Wait until the writer is in the middle of chunk 2 (it prints WRITING)."""
    k = writer["proc"]
    if not writer.get("writing"):
        line = None
        while line not in ("WRITING", ""):  # the CLI's own report lines come first
            line = k.stdout.readline().strip()  # blocks until a line, or "" if the process ended
        assert line == "WRITING", f"rc {k.poll()}: {k.stderr.read()[-3000:] if k.poll() is not None else ''}"
        writer["writing"] = True
    assert k.poll() is None, "the writer process has ended"
    return k


def lock_holder(folder):
    try:
        with open(os.path.join(folder, "lock")) as fh:
            return json.loads(fh.read() or "{}").get("pid")
    except (OSError, ValueError):
        return None


def digests(folder):
    import hashlib

    return {f: hashlib.sha256(open(os.path.join(folder, f), "rb").read()).hexdigest() for f in sorted(os.listdir(folder))}


def test_second_process_refused_result_unmixed(writer, clean):
    """Two real `jaxctc evaluate` processes on one checkpoint folder: while the writer holds it
    (chunks 0 and 1 written), a second process with another seed (the mixing case of the issue)
    is refused with exit code 2 and one line naming the folder and the holder (pid, host, start
    time), and leaves every file there as it was.  (Before: the second process cleared the
    folder, wrote its own chunks and exited 0.)  The writer's run then resumes bitwise
    (test_kill9_mid_write_then_resume_bitwise, which runs after this test)."""
    k, ck = writing(writer), writer["ck"]
    before = digests(ck)
    b_args = [*CLI[:CLI.index("--seed") + 1], "1", *CLI[CLI.index("--seed") + 2:], "--overwrite"]
    b = subprocess.run([sys.executable, "-m", "jaxctc", *b_args, "--out", writer["out"]], env=ENV,
                       capture_output=True, text=True, timeout=240)
    assert b.returncode == 2, b.stderr[-2000:]
    line = b.stderr.strip().splitlines()[-1]
    assert line.startswith(f"jaxctc evaluate: error: {ck}: this checkpoint folder is in use by another evaluation: "
                           f"pid {k.pid} on host {socket.gethostname()}, started 20"), b.stderr
    assert "Traceback" not in b.stderr
    assert digests(ck) == before and not os.path.exists(os.path.join(writer["out"], "result.npz"))


def test_kill9_mid_write_then_resume_bitwise(writer, cfg, clean):
    """SIGKILL of a running evaluate (chunks 0 and 1 written, chunk 2 half written into its
    temporary file): the folder's lock still names the dead process; resuming takes the stale
    lock over with a warning naming it, reuses chunks 0 and 1, removes the temporary file,
    computes chunks 2-4, and equals the uninterrupted run bitwise."""
    k, ck = writing(writer), writer["ck"]
    assert os.path.exists(chunk(ck, 1)) and not os.path.exists(chunk(ck, 2))
    assert [f for f in os.listdir(ck) if f.startswith(".tmp-")]
    os.kill(k.pid, signal.SIGKILL)
    k.wait(timeout=60)
    assert k.returncode == -signal.SIGKILL
    assert lock_holder(ck) == k.pid
    ran = []
    stale = f"{re.escape(ck)}: taking over the stale lock of pid {k.pid} on host .*no longer running"
    with pytest.warns(UserWarning, match=stale):
        res = cfg(checkpoint=ck, resume=True, on_chunk=lambda i, n: ran.append(i))
    assert ran == [2, 3, 4]
    assert not [f for f in os.listdir(ck) if f.startswith(".tmp-")]
    assert_bitwise(res, clean)
    assert lock_holder(ck) is None  # released: the lock file is empty again


def corrupt(ck):
    """The five faults, on chunks 0-3 (chunk 4 stays good).  Chunks 2 and 3 also get their manifest
    record updated to the new file's sha256, so the content checks (rows, index) must catch them."""
    with open(chunk(ck, 0), "r+b") as fh:  # 8 bytes edited in the middle of the file
        data = fh.read()
        fh.seek(len(data) // 2)
        fh.write(bytes(b ^ 0xFF for b in data[len(data) // 2: len(data) // 2 + 8]))
    size = os.path.getsize(chunk(ck, 1))
    with open(chunk(ck, 1), "r+b") as fh:  # truncated
        fh.truncate(size // 2)
    with np.load(chunk(ck, 2)) as z:  # fewer rows: chunk 2's metrics with 1 of 2 rows
        short = {k: (z[k] if k in ("kept", "chunk.json") or k.startswith("trajectory/") else z[k][:1]) for k in z.files}
    with open(chunk(ck, 2), "rb") as fh:
        two = fh.read()
    with open(chunk(ck, 3), "wb") as fh:  # swapped: chunk 2's file copied over chunk 3
        fh.write(two)
    np.savez(chunk(ck, 2), **short)  # ... and chunk 2 shortened (its own chunk.json, rows 2)
    with open(os.path.join(ck, "manifest.json")) as fh:
        m = json.load(fh)
    import hashlib

    for i in (2, 3):
        with open(chunk(ck, i), "rb") as fh:
            m["finished"][str(i)]["sha256"] = hashlib.sha256(fh.read()).hexdigest()
    with open(os.path.join(ck, "manifest.json"), "w") as fh:
        json.dump(m, fh)


def test_tampered_truncated_short_swapped_chunks_recomputed(cfg, clean, tmp_path):
    """Resume after editing chunk 0's bytes, truncating chunk 1, shortening chunk 2 (1 of 2 rows)
    and copying chunk 2 over chunk 3: each is named in a warning and recomputed, chunk 4 is
    reused, and the result equals the uninterrupted run bitwise.  (Before: the bad chunks were
    reused or crashed the resume with BadZipFile / misaligned metrics.)"""
    ck = str(tmp_path / "ck")
    cfg(checkpoint=ck)
    with open(chunk(ck, 3), "rb") as fh:
        original3 = fh.read()
    corrupt(ck)
    assert open(chunk(ck, 3), "rb").read() != original3
    ran = []
    with pytest.warns(UserWarning) as rec:
        res = cfg(checkpoint=ck, resume=True, on_chunk=lambda i, n: ran.append(i))
    msgs = [str(w.message) for w in rec]
    assert ran == [0, 1, 2, 3]
    for i, why in ((0, "does not match the sha256"), (1, "does not match the sha256"), (2, "has 1 rows, expected 2"),
                   (3, "holds chunk 2, not chunk 3")):
        assert any(m.startswith(chunk(ck, i)) and why in m and "recomputed" in m for m in msgs), (i, msgs)
    assert not any(chunk(ck, 4) in m for m in msgs)
    assert_bitwise(res, clean)
    again = []  # the recomputed chunks are recorded: a second resume reuses everything
    assert_bitwise(cfg(checkpoint=ck, resume=True, on_chunk=lambda i, n: again.append(i)), clean)
    assert again == []


def test_chunk_of_another_run_not_accepted(cfg, clean, tmp_path):
    """Two checkpoints of the same evaluation (same fingerprint, two run ids): a chunk of the first
    copied into the second, even with the manifest's sha256 made to match, is not reused
    ("written by another run"), and the result is bitwise the clean one."""
    one, two = str(tmp_path / "one"), str(tmp_path / "two")
    cfg(checkpoint=one)
    cfg(checkpoint=two)
    ids = [json.load(open(os.path.join(d, "manifest.json")))["run_id"] for d in (one, two)]
    assert ids[0] != ids[1]
    data = open(chunk(one, 4), "rb").read()
    open(chunk(two, 4), "wb").write(data)
    m = json.load(open(os.path.join(two, "manifest.json")))
    import hashlib

    m["finished"]["4"]["sha256"] = hashlib.sha256(data).hexdigest()
    json.dump(m, open(os.path.join(two, "manifest.json"), "w"))
    ran = []
    with pytest.warns(UserWarning, match=f"{re.escape(chunk(two, 4))} was written by another run \\({ids[0]}\\)"):
        res = cfg(checkpoint=two, resume=True, on_chunk=lambda i, n: ran.append(i))
    assert ran == [4] and res.meta["run_id"] == ids[1]
    assert_bitwise(res, clean)


def test_missing_or_truncated_manifest_is_an_error(cfg, clean, cli, tmp_path, capsys):
    """Resume with chunk files but no manifest.json: ResultFileError saying how to proceed, and
    every chunk is still there (before: the chunks were deleted and everything recomputed).  A
    truncated manifest: ResultFileError naming it; the command line prints it as one line, exit 2."""
    ck = str(tmp_path / "checkpoint")
    cfg(checkpoint=ck)
    files = sorted(os.listdir(ck))
    text = open(os.path.join(ck, "manifest.json")).read()
    os.unlink(os.path.join(ck, "manifest.json"))
    with pytest.raises(ResultFileError, match=r"holds 5 chunk file\(s\) but no manifest.json.*nothing was deleted.*"
                                              r"delete the folder or run without resuming"):
        cfg(checkpoint=ck, resume=True)
    assert sorted(os.listdir(ck)) == sorted(f for f in files if f != "manifest.json")
    with open(os.path.join(ck, "manifest.json"), "w") as fh:
        fh.write(text[: len(text) // 2])
    with pytest.raises(ResultFileError, match=r"manifest.json: is not valid JSON"):
        cfg(checkpoint=ck, resume=True)
    out = str(tmp_path)  # the same through the command line: OUT/checkpoint is ck
    assert cli([*CLI, "--out", out, "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"jaxctc evaluate: error: {ck}/manifest.json: is not valid JSON")
    assert "Traceback" not in "\n".join(err)


@pytest.fixture(scope="module")
def saved(clean, tmp_path_factory):
    path = str(tmp_path_factory.mktemp("saved") / "r.npz")
    clean.save(path)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    return path, arrays


@pytest.mark.parametrize("fault", ["truncated", "empty", "bad_crc", "wrong_rows", "missing_key", "bad_meta"])
def test_load_bad_file_raises_result_file_error(saved, tmp_path, fault):
    """Each damaged copy of a good result file gives ResultFileError naming the file and the
    problem (before: BadZipFile, EOFError, KeyError, or a result with 7 of 10 rows)."""
    good, arrays = saved
    path = str(tmp_path / f"{fault}.npz")
    data = open(good, "rb").read()
    if fault == "truncated":
        open(path, "wb").write(data[: len(data) // 2])
        why = "is not a readable .npz file"
    elif fault == "empty":
        open(path, "wb").close()
        why = r"is empty \(0 bytes\)"
    elif fault == "bad_crc":
        at = data.index(b"\x93NUMPY", data.index(b"metric/servo_max"))  # the data of one member
        open(path, "wb").write(data[: at + 130] + bytes([data[at + 130] ^ 0xFF]) + data[at + 131:])
        why = r"is not a readable .npz file \(BadZipFile: Bad CRC-32"
    elif fault == "wrong_rows":
        np.savez(path, **dict(arrays, **{"metric/servo_max": arrays["metric/servo_max"][:7]}))
        why = r"entry 'metric/servo_max' has shape \(7,\), expected a leading dimension of 10"
    elif fault == "missing_key":
        np.savez(path, **{k: v for k, v in arrays.items() if k != "metric/servo_max"})
        why = r"has no entry 'metric/servo_max'"
    else:
        np.savez(path, **dict(arrays, **{"meta.json": np.asarray(str(arrays["meta.json"])[:40])}))
        why = "its 'meta.json' entry is not valid JSON"
    with pytest.raises(ResultFileError, match=f"^{re.escape(path)}: {why}") as e:
        load(path)
    assert isinstance(e.value, ValueError) and e.value.path == path


def test_result_file_mode_follows_umask(cfg, clean, tmp_path):
    """Result, chunk and manifest files get 0666 less the umask (0644 for the usual 022, 0640 for
    027), not mkstemp's 0600."""
    old = os.umask(0o022)
    try:
        p = clean.save(tmp_path / "a.npz")
        assert stat.S_IMODE(os.stat(p).st_mode) == 0o644
        cfg(checkpoint=tmp_path / "ck")
        for f in (chunk(tmp_path / "ck", 0), tmp_path / "ck" / "manifest.json"):
            assert stat.S_IMODE(os.stat(f).st_mode) == 0o644, f
        os.umask(0o027)
        p = clean.save(tmp_path / "b.npz")
        assert stat.S_IMODE(os.stat(p).st_mode) == 0o640
    finally:
        os.umask(old)


def test_overwrite_refused_unless_asked(cfg, clean, cli, tmp_path, capsys):
    """`save` replaces a result file only of the same run or with overwrite=True; `jaxctc evaluate`
    into an OUT holding another run's result.npz exits 2 before any work unless --overwrite."""
    p = clean.save(tmp_path / "r.npz")
    assert clean.save(p) == p  # the same run: fine
    other = cfg()
    assert other.meta["run_id"] != clean.meta["run_id"]
    with pytest.raises(ResultFileError, match=rf"^{p}: holds the result of another run \(run id "
                                              rf"{clean.meta['run_id']}.*pass overwrite=True"):
        other.save(p)
    assert load(p).meta["run_id"] == clean.meta["run_id"]
    other.save(p, overwrite=True)
    assert load(p).meta["run_id"] == other.meta["run_id"]
    out = str(tmp_path / "out")
    os.makedirs(out)
    clean.save(os.path.join(out, "result.npz"))
    before = _chunk_jit._cache_size()
    assert cli([*CLI, "--out", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"jaxctc evaluate: error: {out}/result.npz: holds the result of another run")
    assert "--overwrite" in err[-1] and not os.path.exists(os.path.join(out, "checkpoint"))
    assert cli([*CLI, "--out", out, "--overwrite"]) == 0
    res = load(os.path.join(out, "result.npz"))
    assert not os.path.exists(os.path.join(out, "checkpoint"))  # removed once result.npz is written
    assert res.meta["run_id"] != clean.meta["run_id"]
    assert_bitwise(res, clean)
    assert _chunk_jit._cache_size() == before  # the command line ran the evaluation compiled for `clean`


def test_tune_out_checked_before_tuning(tmp_path, capsys, monkeypatch):
    """`jaxctc tune` checks its output folder before tuning: an unwritable --out, or one holding an
    earlier tuning run's files (without --overwrite), stops it before the problem is even built."""
    import jaxctc.models as M

    def no_tuning(*a, **k):
        raise AssertionError("tuning started")

    monkeypatch.setattr(M, "servo_problem", no_tuning)
    t0 = time.perf_counter()
    assert main(["tune", "--model", "planar_arm", "--out", "/proc/forbidden"]) != 0
    assert "output folder '/proc/forbidden' is not writable" in capsys.readouterr().err
    (tmp_path / "gains.json").write_text("{}")
    assert main(["tune", "--model", "planar_arm", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"jaxctc tune: error: {tmp_path}/gains.json: holds the result of an earlier tuning run")
    assert time.perf_counter() - t0 < 5.0
    with pytest.raises(AssertionError, match="tuning started"):  # --overwrite passes the check
        main(["tune", "--model", "planar_arm", "--out", str(tmp_path), "--overwrite"])
