"""Issue 33, item 6 (as measured by a new user): `tune` warns when its loss rose, `load` checks the
result file's format version, the command line's memory guard counts the kept trajectories and
the task arrays before anything is sampled, and every bad value on the command line exits 2 with
one line naming the option (exit 1 stays for runtime failures)."""

import json
import os
import time
import warnings

import jax.numpy as jnp
import numpy as np
import optax
import pytest

import jaxctc
import jaxctc.models
from jaxctc._batch import results as R
from jaxctc._batch.tasks import TaskSet
from jaxctc._cli import _batch as B
from jaxctc._cli import main


# ------------------------------------------------------------------------------------------------
# 1. tune warns when the train loss rose over its run


@pytest.fixture(scope="module")
def crane():
    return jaxctc.models.get("crane")


def _tune(ex, optimizer):
    """test_tune.py's smallest problem: 2 crane tasks with random consistent start velocities,
    5 samples of 10 ms, K_beta only, 3 steps."""
    rng = np.random.default_rng(0)
    qd0 = np.stack([np.asarray(jaxctc.consistent_initial_conditions(
        ex.model, ex.q0, jnp.asarray(0.05 * rng.standard_normal(6))).qd) for _ in range(2)])
    tasks = TaskSet(jnp.asarray(np.repeat(np.asarray(ex.q0)[None], 2, axis=0)), jnp.asarray(qd0))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = jaxctc.tune(jaxctc.Plant(ex.model), jaxctc.LagrangeCTC(ex.model, ex.servo), tasks,
                          jnp.arange(0.0, 0.04 + 1e-9, 0.01), params_to_tune=("controller.k_beta",),
                          loss=jaxctc.weighted((1e4, jaxctc.tracking_loss)), optimizer=optimizer, steps=3)
    return res, [w for w in caught if issubclass(w.category, RuntimeWarning) and "loss rose" in str(w.message)]


def test_tune_warns_when_the_loss_climbs(crane):
    """optax.adam(-0.1) climbs the loss: one RuntimeWarning with the loss at the start and at the
    end and the optimizer's apparent step (negative: about -0.1 along -gradient), pointing at the
    caller; optax.adam(0.1) descends and does not warn."""
    res, caught = _tune(crane, optax.adam(-0.1))
    assert res.final_loss > res.loss_history[0]
    assert len(caught) == 1, [str(w.message) for w in caught]
    msg = str(caught[0].message)
    assert f"from {res.loss_history[0]:.6g} at the start" in msg and f"to {res.final_loss:.6g} at the end" in msg
    assert "apparent step at the first update" in msg and "is -0.1 " in msg and "looks negative" in msg
    assert caught[0].filename == __file__
    res, caught = _tune(crane, optax.adam(0.1))
    assert res.final_loss < res.loss_history[0] and caught == []


def test_loss_rise_warning_says_too_large_for_a_positive_step():
    """A positive apparent step with a rising loss: the step looks too large; round-off is no rise."""
    theta0, theta1, grad = {"a": np.zeros(2)}, {"a": np.array([-0.3, -0.4])}, {"a": np.array([3.0, 4.0])}
    with pytest.warns(RuntimeWarning, match=r"apparent step .* is 0\.5 \(\|update\| 0\.5\), positive, yet the loss "
                                            r"rose: the step size \(learning rate\) looks too large"):
        jaxctc._batch.tune._warn_if_loss_rose(1.0, 2.0, 5, (0, 0), theta0, grad, theta1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        jaxctc._batch.tune._warn_if_loss_rose(1.0, 1.0 + 1e-13, 5, (0, 0), theta0, grad, theta1)


# ------------------------------------------------------------------------------------------------
# 2. load checks meta["format"]


def _small_result(tmp_path):
    res = jaxctc.BatchResult(metrics={"status": np.zeros(3, np.int32), "first_failure": -np.ones(3, np.int32)},
                             ts=np.linspace(0.0, 1.0, 5), meta={"tasks": 3, "metrics": ["status", "first_failure"]})
    path = res.save(tmp_path / "r.npz")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    return path, arrays


def test_load_checks_the_format_version(tmp_path):
    """save writes meta["format"] = FORMAT_VERSION and load reads it back; another or a missing
    format is a ResultFileError naming the file, the found and the supported version."""
    path, arrays = _small_result(tmp_path)
    assert jaxctc.load(path).meta["format"] == R.FORMAT_VERSION
    meta = json.loads(str(arrays["meta.json"]))
    for name, edit, why in (("other", dict(meta, format=R.FORMAT_VERSION + 1),
                             f"is a result file of format {R.FORMAT_VERSION + 1}; "),
                            ("string", dict(meta, format=str(R.FORMAT_VERSION)),
                             f"is a result file of format '{R.FORMAT_VERSION}'; "),
                            ("missing", {k: v for k, v in meta.items() if k != "format"},
                             r"has no format version in its metadata \(meta\['format'\] missing\); ")):
        bad = str(tmp_path / f"{name}.npz")
        np.savez(bad, **dict(arrays, **{"meta.json": np.asarray(json.dumps(edit))}))
        with pytest.raises(jaxctc.ResultFileError,
                           match=f"^{bad}: {why}this jaxctc reads format {R.FORMAT_VERSION} only") as e:
            jaxctc.load(bad)
        assert e.value.path == bad


def test_save_streams_and_names_the_file_when_out_of_memory(tmp_path, monkeypatch):
    """A MemoryError while writing (zipfile then raises "I/O operation on closed file", which hid
    it) is a MemoryError naming the file; no temporary file is left."""
    path, _ = _small_result(tmp_path)
    res = jaxctc.load(path)

    def no_memory(*a, **k):
        raise MemoryError

    monkeypatch.setattr(np.lib.format, "write_array", no_memory)
    with pytest.raises(MemoryError, match=f"^{tmp_path}/s.npz: out of memory while writing the file"):
        res.save(tmp_path / "s.npz")
    assert sorted(os.listdir(tmp_path)) == ["r.npz"]


# ------------------------------------------------------------------------------------------------
# 3. the command line's memory guard: kept trajectories and task arrays, before any sampling


@pytest.fixture(autouse=True)
def _no_cache(monkeypatch):
    monkeypatch.setenv("JAXCTC_NO_CACHE", "1")


@pytest.fixture
def no_sampling(monkeypatch):
    """TaskSet.sample fails the test: the guard must answer before any task is sampled."""
    def sample(*a, **k):
        raise AssertionError("TaskSet.sample was called")

    monkeypatch.setattr(TaskSet, "sample", sample)


def run_cli(argv, capsys):
    t = time.perf_counter()
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own errors
        rc = e.code
    wall = time.perf_counter() - t
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1, err
    return rc, err[0], wall


def test_many_tasks_refused_at_once(no_sampling, monkeypatch, capsys, tmp_path):
    """--tasks 100000000 (also as 1e8) with 8 GB of memory: exit 2 within seconds, one line naming
    --tasks, the most tasks that fit and the value asked for."""
    monkeypatch.setattr(B, "_physical_memory", lambda: 8e9)
    for tasks in ("100000000", "1e8"):
        rc, line, wall = run_cli(["demo", "--tasks", tasks, "--out", str(tmp_path)], capsys)
        assert rc == 2 and wall < 10, (rc, wall, line)
        assert line.startswith("jaxctc demo: error: --tasks 100000000: expected at most ") and "got 100000000" in line
        assert "more than the 8 GB of memory available" in line
        most = int(line.split("expected at most ")[1].split()[0])
        assert 1e5 < most < 1e8


def test_kept_trajectories_count(no_sampling, monkeypatch, capsys, tmp_path):
    """The estimate counts --keep K full trajectories: a run that fits with --keep 0 is refused
    with --keep 8 (exit 2, the line names --keep, the most that fit and the value asked for)."""
    ex = jaxctc.models.get("planar_arm")
    samples, chunk, tasks = 20001, 8, 8
    per_sample = 8 * 2 * (ex.dims.n + ex.dims.m + ex.dims.l + 1)
    rollouts = B.ROLLOUT_FACTOR * samples * chunk * per_sample
    task_arrays = tasks * (B.SAMPLER_FACTOR * B._task_bytes(ex, ex.servo) + 16 * (7 + 2 * ex.dims.l))
    have = 1.5 * rollouts + task_arrays  # the chunk's rollouts and the tasks fit, with room for 1 or 2 kept
    monkeypatch.setattr(B, "_physical_memory", lambda: have)
    B._check_memory(samples, tasks, chunk, 0, ex.dims, B._task_bytes(ex, ex.servo), 200.0, 0.01)  # no exception
    argv = ["evaluate", "--model", "planar_arm", "--tasks", "8", "--horizon", "200", "--dt", "0.01", "--keep", "8",
            "--out", str(tmp_path)]
    rc, line, _ = run_cli(argv, capsys)
    most = int((have - rollouts - task_arrays) // (B.KEPT_COPIES * samples * per_sample))
    assert most in (1, 2)
    assert rc == 2 and f"--keep 8: expected at most {most} kept trajectories of 20001 samples" in line, line
    assert "got 8" in line and f"x{B.KEPT_COPIES} copies" in line


def test_sampling_says_so_first(monkeypatch, capsys, tmp_path):
    """Many tasks that fit: a line says they are being sampled before the sampler runs."""
    seen = []

    def sample(*a, **k):
        seen.append(capsys.readouterr().out)
        raise RuntimeError("stop here")

    monkeypatch.setattr(TaskSet, "sample", sample)
    monkeypatch.setattr(B, "_physical_memory", lambda: 1e12)
    with pytest.raises(RuntimeError, match="stop here"):
        main(["demo", "--tasks", "200000", "--out", str(tmp_path)])
    assert "sampling 200000 tasks" in seen[0]


def test_chunk_size_above_the_task_count_is_clipped(monkeypatch, capsys, tmp_path):
    """--chunk-size 100000000 with 2 tasks: evaluate gets chunks of 2 (it pads a chunk to its
    size: 10^8 padded rollouts before)."""
    import jaxctc._batch.evaluate as E

    got = {}

    def evaluate(*a, **k):
        got.update(k)
        raise ValueError("stop here")

    monkeypatch.setattr(E, "evaluate", evaluate)
    rc, line, _ = run_cli(["demo", "--tasks", "2", "--horizon", "0.1", "--chunk-size", "100000000", "--no-progress",
                           "--out", str(tmp_path)], capsys)
    assert rc == 1 and "stop here" in line and got["chunk_size"] == 2


def test_memory_limits_of_the_process(monkeypatch):
    """An address-space limit (ulimit -v) below the physical memory is the memory the guard uses."""
    import resource

    real = resource.getrlimit
    monkeypatch.setattr(resource, "getrlimit",
                        lambda r: (2 * 10**9, resource.RLIM_INFINITY) if r == resource.RLIMIT_AS else real(r))
    assert B._physical_memory() <= 2e9


# ------------------------------------------------------------------------------------------------
# 4. one exit code, 2, for every bad value on the command line


@pytest.mark.parametrize("argv, needle", [
    (["demo", "--gain", "k_alpha=-1"], "--gain k_alpha=-1: LagrangeCTC: argument 'k_alpha' must be > 0, got -1"),
    (["demo", "--gain", "k_beta=nan"], "--gain k_beta=nan: LagrangeCTC: argument 'k_beta' must be finite, got nan"),
    (["evaluate", "--model", "crane", "--controller", "discretization", "--gain", "kp=0"],
     "--gain kp=0: DiscretizationCTC: argument 'kp' must be > 0, got 0"),
    (["demo", "--horizon", "1e9"], "--horizon 1e+09 s at --dt 0.005 s: expected at most 2147483647 samples "
                                   "(2**31 - 1: step indices are int32), got 2e+11 samples"),
    (["demo", "--horizon", "1e300", "--dt", "1e-300"], "expected at most 2147483647 samples"),
    (["demo", "--horizon", "1e6"], "--horizon 1e+06 s at --dt 0.005 s: expected at most "),
    (["demo", "--dt", "0"], "argument --dt: expected a positive number, got 0"),
    (["demo", "--dt", "-0.01"], "argument --dt: expected a positive number, got -0.01"),
    (["demo", "--dt", "nan"], "argument --dt: expected a positive number, got nan"),
    (["demo", "--tasks", "2.5"], "argument --tasks: expected a positive integer, got '2.5'"),
    (["demo", "--seed", "-1"], "argument --seed: expected an integer in [0, 2**62], got -1"),
    (["demo", "--seed", str(10**30)], "argument --seed: expected an integer in [0, 2**62]"),
    (["tune", "--t-final", "1e9"], "--t-final 1e+09 s at dt 0.01 s: expected at most 2147483647 samples"),
    (["tune", "--tasks", "1e8"], "--tasks 100000000 with --t-final 1.5 s (151 samples at dt 0.01 s): expected at "
                                 "most "),
    (["tune", "--t-final", "0.001"], "--t-final 0.001 with dt 0.01 gives fewer than 2 samples"),
    (["tune", "--controller", "baumgarte", "--seed", "-1"], "argument --seed: expected an integer in [0, 2**62]"),
    (["stability", "--grid", "dt=-1:1:3", "k_alpha=1:5:3"], "--grid dt=-1:1:3: expected sample times > 0, got min -1"),
])
def test_bad_values_exit_2(argv, needle, no_sampling, monkeypatch, capsys, tmp_path):
    """Each bad value: exit 2, one line on stderr naming the option, the expected and the actual
    value, before any task is sampled (before: exit 1 after sampling and compiling, or a traceback)."""
    monkeypatch.setattr(B, "_physical_memory", lambda: 16e9)
    rc, line, wall = run_cli([*argv, "--out", str(tmp_path)], capsys)
    assert rc == 2 and needle in line and line.startswith("jaxctc"), line
    assert wall < 10, wall
