"""The jaxctc command line, end to end in subprocesses (small task counts, short horizons)."""

import os
import subprocess
import sys

import numpy as np
import pytest

from jaxctc._evaluate import load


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


def test_help():
    for cmd in ([], ["demo"], ["evaluate"], ["models"]):
        out = jaxctc_cli(*cmd, "--help")
        assert out.returncode == 0 and "usage" in out.stdout.lower()


def test_demo_end_to_end(tmp_path):
    out = jaxctc_cli("demo", "--out", str(tmp_path), "--tasks", "6", "--horizon", "0.3", "--keep", "2",
                     "--no-progress")
    assert out.returncode == 0, out.stderr
    assert "status: SUCCESS 6" in out.stdout and "servo_rms" in out.stdout
    for f in ("result.npz", "servo_rms_hist.png", "servo_error_kept.png"):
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


@pytest.mark.parametrize(
    "args, needle",
    [
        (["evaluate", "--model", "nope", "--tasks", "2"], "unknown model"),
        (["demo", "--tasks", "-5"], "positive integer"),
        (["evaluate", "--model", "crane", "--controller", "pid"], "invalid choice"),
        (["demo", "--tasks", "2", "--out", "/proc/forbidden/out"], "not writable"),
        (["frobnicate"], "invalid choice"),
    ],
)
def test_bad_arguments_one_line_error(args, needle):
    out = jaxctc_cli(*args)
    assert out.returncode != 0
    assert "Traceback" not in out.stderr
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, out.stderr
    assert needle in lines[0] and lines[0].startswith("jaxctc")
