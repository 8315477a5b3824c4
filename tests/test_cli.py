"""The jaxctc command line, end to end in subprocesses (small task counts, short horizons)."""

import os
import subprocess
import sys

import numpy as np
import pytest

from jaxctc._batch.evaluate import load


def jaxctc_cli(*args, timeout=300):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, "-m", "jaxctc", *args], capture_output=True, text=True, timeout=timeout,
                          env=env)


def test_models_lists_every_model():
    out = jaxctc_cli("models")
    assert out.returncode == 0, out.stderr
    for name in ("cartpole", "crane", "fivebar", "planar_arm", "trolley_crane"):
        assert name in out.stdout
    crane = next(line for line in out.stdout.splitlines() if line.startswith("crane"))
    assert crane.split()[1:5] == ["6", "1", "4", "5"]


def test_demo_end_to_end(tmp_path):
    out = jaxctc_cli("demo", "--out", str(tmp_path), "--tasks", "6", "--horizon", "0.3", "--keep", "2",
                     "--no-progress")
    assert out.returncode == 0, out.stderr
    assert "status: SUCCESS 6" in out.stdout and "servo_rms" in out.stdout
    # the scenario paragraph is read from the run: model, outputs, mismatch, disturbance, controller
    scenario = " ".join(out.stdout[out.stdout.index("Scenario:"):out.stdout.index("compiling")].split())
    for needle in ("6 tasks of crane", "x_C [m]", "m_payload", "(±10%)", "std 0.2 N", "LagrangeCTC (k_alpha = 20"):
        assert needle in scenario, (needle, scenario)
    head = next(line for line in out.stdout.splitlines() if line.startswith("metric (ok tasks)"))
    assert head.split()[3:] == ["unit", "p0", "p50", "p90", "p99", "p100"]
    assert "|F12| peak            N" in out.stdout and "settling_time" not in out.stdout
    # the crane's cables pull only (--bounds model, the default): the bounds are stated and reported
    assert "inputs bounded (F12 >= 0 N, F23 >= 0 N, F24 >= 0 N" in scenario
    assert "F12 held (share)" in out.stdout and "min F24" in out.stdout and "FT held" not in out.stdout
    for f in ("result.npz", "servo_rms_hist.png", "servo_error_kept.png", "servo_outputs.png", "snapshots.png",
              "animation.gif"):
        assert (tmp_path / f).stat().st_size > 0
    res = load(tmp_path / "result.npz")
    assert len(res) == 6 and res.meta["model"] == "crane" and res.meta["controller"]["name"] == "LagrangeCTC"
    assert res.kept.tolist() == [0, 1] and np.all(res.ok)


def test_evaluate_end_to_end(tmp_path):
    out = jaxctc_cli("evaluate", "--model", "planar_arm", "--controller", "lagrange", "--tasks", "4", "--seed", "1",
                     "--out", str(tmp_path), "--horizon", "0.2", "--dt", "0.01", "--keep", "0", "--no-plots",
                     "--no-progress")
    assert out.returncode == 0, out.stderr
    res = load(tmp_path / "result.npz")
    assert len(res) == 4 and res.meta["seed"] == 1 and res.meta["model"] == "planar_arm"


# The --help and usage-error cases of the real entry point (`python -m jaxctc`, its __main__
# module run by runpy as the interpreter does), all in one interpreter: one start-up of JAX
# instead of one per case.  Each case's exit code, stdout and stderr are captured separately; an
# exception escaping the entry point is recorded as its traceback text in stderr.
HELP_CASES = ([], ["demo"], ["evaluate"], ["models"])
ERROR_CASES = [
    (["evaluate", "--model", "nope", "--tasks", "2"], "unknown model"),
    (["demo", "--tasks", "-5"], "positive integer"),
    (["evaluate", "--model", "crane", "--controller", "pid"], "invalid choice"),
    (["demo", "--tasks", "2", "--out", "/proc/forbidden/out"], "not writable"),
    (["frobnicate"], "invalid choice"),
]
_DRIVER = """
import contextlib, io, json, runpy, sys, traceback
res = []
for argv in json.loads(sys.argv[1]):
    out, err, rc = io.StringIO(), io.StringIO(), 0
    sys.argv = ["jaxctc", *argv]
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            runpy.run_module("jaxctc", run_name="__main__", alter_sys=True)
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except BaseException:
            traceback.print_exc()
            rc = 1
    res.append(dict(rc=rc, out=out.getvalue(), err=err.getvalue()))
print(json.dumps(res))
"""


@pytest.fixture(scope="module")
def entry_point_runs():
    import json

    cases = [[*c, "--help"] for c in HELP_CASES] + [a for a, _ in ERROR_CASES]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-c", _DRIVER, json.dumps(cases)], capture_output=True, text=True,
                       timeout=300, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(p.stdout.strip().splitlines()[-1])
    return {tuple(c): r for c, r in zip(cases, res)}


def test_help(entry_point_runs):
    for cmd in HELP_CASES:
        out = entry_point_runs[(*cmd, "--help")]
        assert out["rc"] == 0 and "usage" in out["out"].lower()


@pytest.mark.parametrize("args, needle", ERROR_CASES)
def test_bad_arguments_one_line_error(args, needle, entry_point_runs):
    out = entry_point_runs[tuple(args)]
    assert out["rc"] != 0
    assert "Traceback" not in out["err"]
    lines = [line for line in out["err"].splitlines() if line.strip()]
    assert len(lines) == 1, out["err"]
    assert needle in lines[0] and lines[0].startswith("jaxctc")


# ------------------------------------------------------------------------------------------------
# In-process tests of issue 17's behaviours (jaxctc._cli.main: no interpreter start per case)

import importlib  # noqa: E402
import time  # noqa: E402

import jaxctc  # noqa: E402
import jaxctc.models  # noqa: E402
from jaxctc._cli._batch import _make_controller  # noqa: E402
from jaxctc._cli import cache_dir, main  # noqa: E402
from jaxctc._batch.tasks import TaskSet  # noqa: E402


@pytest.fixture(autouse=True)
def _no_cache(monkeypatch):
    """The in-process commands leave JAX's persistent compilation cache alone (tests/test_cli.py
    checks the cache switch separately)."""
    monkeypatch.setenv("JAXCTC_NO_CACHE", "1")


def one_error_line(capsys):
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1, err
    return err[0]


def test_models_table_from_stored_metadata_under_3_s(capsys):
    """`jaxctc models` (the command itself, after import) prints every task's structure and the
    controller auto picks, without building a model or compiling: < 3 s."""
    main(["models"])  # the first call imports the model modules
    capsys.readouterr()
    t = time.perf_counter()
    assert main(["models"]) == 0
    wall = time.perf_counter() - t
    out = capsys.readouterr().out
    assert wall < 3.0, wall
    rows = {tuple(line.split()[:2]) if not line.startswith(" ") else ("", line.split()[0]): line.split()
            for line in out.splitlines()[2:-1]}
    crane = next(line.split() for line in out.splitlines() if line.startswith("crane"))
    assert crane[1:5] == ["6", "1", "4", "5"] and crane[-3:] == ["orthogonal", "2,2,2,2", "lagrange"]
    trolley = next(line.split() for line in out.splitlines() if line.startswith("trolley_crane"))
    assert trolley[1:5] == ["4", "1", "2", "3"] and trolley[-3:] == ["mixed", "4,2", "derivative_array"]
    nonco = next(line.split() for line in out.splitlines() if line.split()[:1] == ["noncollocated"])
    assert nonco[1:] == ["tangential", "4", "derivative_array"]
    assert len(rows) == sum(len(importlib.import_module(f"jaxctc.models.{m}").STRUCTURE)
                            for m in jaxctc.models.available())


@pytest.mark.slow
@pytest.mark.parametrize("name", ["cartpole", "crane", "fivebar", "planar_arm", "trolley_crane"])
def test_stored_structure_is_task_structure(name):
    """The metadata `jaxctc models` and --controller auto read (DIMS, DEFAULT_TASK, STRUCTURE of each
    model module) equals what jaxctc.task_structure derives at (q0, qd0, 0) and the built example."""
    mod = importlib.import_module(f"jaxctc.models.{name}")
    ex = jaxctc.models.get(name)
    assert (ex.dims.n, ex.dims.m, ex.dims.l) == mod.DIMS and ex.default_task == mod.DEFAULT_TASK
    assert list(ex.structure) == list(ex.tasks)
    for task, servo in ex.tasks.items():
        st = jaxctc.task_structure(ex.model, servo, ex.q0, ex.qd0, 0.0)
        assert (st.relative_degree, st.realisation) == (ex.structure[task]["relative_degree"],
                                                        ex.structure[task]["realisation"]), task


def test_auto_controller_follows_the_structure(capsys):
    """auto: LagrangeCTC for the orthogonal collocated cart-pole task, DerivativeArrayCTC with the
    stored relative degree for the tangential tip task; one line says which and why."""
    ex = jaxctc.models.get("cartpole")
    c = _make_controller("auto", ex, ex.tasks["collocated"], "collocated", {}, 0.005)
    assert isinstance(c, jaxctc.LagrangeCTC)
    assert "auto -> lagrange" in capsys.readouterr().out
    c = _make_controller("auto", ex, ex.tasks["noncollocated"], "noncollocated", {"bandwidth": 8.0}, 0.005)
    assert isinstance(c, jaxctc.DerivativeArrayCTC) and c.relative_degree == (4,) and c.bandwidth == 8.0
    line = capsys.readouterr().out.strip()
    assert "auto -> derivative_array" in line and "tangential" in line and len(line.splitlines()) == 1


def test_lagrange_on_a_tangential_task_is_a_usage_error(capsys, tmp_path):
    """--controller lagrange on the tangential tip task: exit 2 with the TANGENTIAL message (before
    any sampling or compilation)."""
    rc = main(["evaluate", "--model", "cartpole", "--task", "noncollocated", "--controller", "lagrange",
               "--out", str(tmp_path)])
    line = one_error_line(capsys)
    assert rc == 2 and "TANGENTIAL" in line and jaxctc.Status.TANGENTIAL.explanation in line
    assert not (tmp_path / "result.npz").exists()


@pytest.mark.parametrize("argv, needle", [
    (["evaluate", "--model", "nope"], "unknown model"),
    (["evaluate", "--model", "crane", "--task", "nope"], "has no task"),
    (["evaluate", "--model", "crane", "--out", "/proc/forbidden/out"], "not writable"),
    (["evaluate", "--model", "crane", "--param-spread", "1.5"], "--param-spread"),
    (["evaluate", "--model", "crane", "--gain", "kp=3"], "not a gain of LagrangeCTC"),
    (["evaluate", "--model", "crane", "--gain", "kp"], "NAME=VALUE"),
    (["evaluate", "--model", "crane", "--horizon", "0.001"], "fewer than 2 samples"),
    (["tune", "--model", "nope"], "unknown model"),
    (["tune", "--model", "cartpole", "--controller", "baumgarte"], "crane only"),
    (["demo", "--tasks", "0"], "positive integer"),
])
def test_every_usage_error_exits_2(argv, needle, capsys, tmp_path):
    if "--out" not in argv:
        argv = [*argv, "--out", str(tmp_path)]
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own errors
        rc = e.code
    line = one_error_line(capsys)
    assert rc == 2 and needle in line and line.startswith("jaxctc"), line


def test_help_shows_every_default(capsys):
    """--help of evaluate lists each model's defaults; tune's options all name their default."""
    with pytest.raises(SystemExit):
        main(["evaluate", "--help"])
    out = capsys.readouterr().out
    for name in jaxctc.models.available():
        d = importlib.import_module(f"jaxctc.models.{name}").CLI_DEFAULTS
        line = next(line for line in out.splitlines() if line.strip().startswith(name + ":"))
        assert f"--disturbance {d['disturbance']:g}" in line and f"--dt {d['dt']:g}" in line
    with pytest.raises(SystemExit):
        main(["tune", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    for opt in ("--model", "--controller", "--tasks", "--steps", "--lr", "--t-final", "--seed", "--out"):
        assert opt in out
        assert "default" in out.split(opt)[-1].split("--")[0], opt


def test_out_default_per_subcommand():
    """--out has a default in every subcommand that writes files: jaxctc-out/<subcommand>."""
    from jaxctc._cli import build_parser

    p = build_parser()
    for cmd, extra in (("demo", []), ("evaluate", ["--model", "crane"]), ("tune", []), ("stability", [])):
        assert p.parse_args([cmd, *extra]).out == os.path.join("jaxctc-out", cmd)


def test_cache_folder_switch(monkeypatch, tmp_path):
    """The CLI's compilation cache: ~/.cache/jaxctc/jax (XDG_CACHE_HOME honoured), JAXCTC_CACHE_DIR
    overrides, JAXCTC_NO_CACHE=1 turns it off; importing jaxctc does not set it."""
    monkeypatch.delenv("JAXCTC_NO_CACHE")
    monkeypatch.delenv("JAXCTC_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cache_dir() == os.path.join(str(tmp_path), "jaxctc", "jax")
    monkeypatch.setenv("JAXCTC_CACHE_DIR", str(tmp_path / "c"))
    assert cache_dir() == str(tmp_path / "c")
    monkeypatch.setenv("JAXCTC_NO_CACHE", "1")
    assert cache_dir() is None
    out = subprocess.run([sys.executable, "-c", "import jax, jaxctc; print(jax.config.jax_compilation_cache_dir)"],
                         capture_output=True, text=True, timeout=120,
                         env={**{k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"},  # conftest's
                              "JAX_PLATFORMS": "cpu"})
    assert out.stdout.strip() == "None", out.stdout + out.stderr


# a shared planar-arm example and task sampler: in-process runs reuse one compilation
PA_ARGS = ["--model", "planar_arm", "--tasks", "2", "--horizon", "0.1", "--dt", "0.01", "--keep", "0", "--no-plots",
           "--no-progress"]


@pytest.fixture(scope="module")
def planar_arm():
    ex = jaxctc.models.get("planar_arm")
    return ex, {}


@pytest.fixture
def same_example(planar_arm, monkeypatch):
    ex, samples = planar_arm
    real_get, real_sample = jaxctc.models.get, TaskSet.sample.__func__

    def get(name, **kw):
        return ex if (name, kw) == ("planar_arm", {}) else real_get(name, **kw)

    def sample(cls, example, n, seed=0, **kw):
        if example is not ex:
            return real_sample(cls, example, n, seed, **kw)
        key = (n, seed, tuple(sorted((k, id(v) if k == "servo" else v) for k, v in kw.items())))
        if key not in samples:
            samples[key] = real_sample(cls, example, n, seed, **kw)
        return samples[key]

    monkeypatch.setattr(jaxctc.models, "get", get)
    monkeypatch.setattr(TaskSet, "sample", classmethod(sample))
    return ex


def test_evaluate_uses_the_model_defaults_and_reports(same_example, capsys, tmp_path):
    """Defaults of the model (disturbance, noise) reach the result; the compiling line and the
    auto line are printed; every task SUCCESS: exit 0."""
    assert main(["evaluate", *PA_ARGS, "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "auto -> lagrange" in out and "compiling" in out and "compiled and ran the first call in" in out
    res = load(tmp_path / "result.npz")
    d = same_example.cli_defaults
    assert res.meta["disturbance_std"] == d["disturbance"] and res.meta["noise_std"] == d["noise"]
    assert res.meta["settle_tol"] == jaxctc.DEFAULT_SETTLE_TOL and np.all(res.ok)


def test_every_task_failed_exits_1(same_example, capsys, tmp_path):
    """K_beta = 1e9 at dt = 0.01 (discrete servo pole far outside the unit circle): every task
    fails, the files are written and the exit code is 1 (same compilation as the run above: the
    gains are data of the controller)."""
    rc = main(["evaluate", *PA_ARGS, "--gain", "k_beta=1e9", "--out", str(tmp_path)])
    captured = capsys.readouterr()
    res = load(tmp_path / "result.npz")
    assert not np.any(res.ok) and rc == 1, captured.out + captured.err
    assert "every task failed" in captured.err


@pytest.mark.slow
@pytest.mark.parametrize("name", ["cartpole", "crane", "fivebar", "planar_arm", "trolley_crane"])
def test_default_run_of_every_model_succeeds(name, tmp_path, capsys):
    """`jaxctc evaluate --model NAME` with the model's defaults (2 tasks): exit 0, all SUCCESS."""
    rc = main(["evaluate", "--model", name, "--tasks", "2", "--keep", "0", "--no-plots", "--no-progress",
               "--out", str(tmp_path)])
    captured = capsys.readouterr()
    assert rc == 0, captured.out + captured.err
    res = load(tmp_path / "result.npz")
    assert np.all(res.ok), captured.out
    ex = importlib.import_module(f"jaxctc.models.{name}")
    assert res.meta["ts"]["dt"] == pytest.approx(ex.CLI_DEFAULTS["dt"], rel=1e-12)
