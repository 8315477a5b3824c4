"""The example scripts (examples/*.py) run as ``python examples/NAME.py`` at the small size
(JAXCTC_SMALL=1), each in its own process in a fresh folder, exit 0, write their files into the
folder they are given (JAXCTC_EXAMPLES_OUT) and print what they promise.  One module, so one
pytest-xdist group (tests/conftest.py): the six processes run one after another in one worker."""

import os
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
SCRIPTS = sorted(p.name for p in EXAMPLES.glob("[0-9][0-9]_*.py"))


def run(name: str, tmp_path) -> str:
    """Run examples/<name> in tmp_path (small size, Agg, output into tmp_path/out); its stdout."""
    env = dict(os.environ, JAXCTC_SMALL="1", MPLBACKEND="Agg", JAXCTC_EXAMPLES_OUT=str(tmp_path / "out"),
               JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, str(EXAMPLES / name)], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    return p.stdout


def test_scripts_present_and_short():
    assert SCRIPTS == ["01_inverse_dynamics.py", "02_closed_loop.py", "03_batch_evaluation.py", "04_tuning.py",
                       "05_stability_chart.py", "06_several_hosts.py"]
    for name in SCRIPTS:  # short: the code (docstring, comments and blank lines aside) fits a screen
        text = (EXAMPLES / name).read_text()
        code = text.split('"""', 2)[2].splitlines()
        assert len([x for x in code if x.strip() and not x.lstrip().startswith("#")]) <= 40, name


@pytest.mark.slow
def test_01_inverse_dynamics(tmp_path):
    out = run("01_inverse_dynamics.py", tmp_path)
    assert "relative degrees (2,)" in out and "MARGINAL" in out  # task_structure of the arm task
    assert "status: SUCCESS 126" in out and "first failure: none" in out  # Trajectory.summary
    assert "method: Multipliers (orthogonal realisation" in out
    worst = float(re.search(r"worst \|servo residual\|: (\S+)", out).group(1))
    assert worst < 1e-5


@pytest.mark.slow
def test_02_closed_loop(tmp_path):
    out = run("02_closed_loop.py", tmp_path)
    assert "status: SUCCESS 126" in out
    worst = float(re.search(r"worst \|servo residual\|: (\S+)", out).group(1))
    assert 1e-4 < worst < 0.05  # the mismatch leaves an offset, the gains keep it small (rad)
    png = tmp_path / "out" / "02_closed_loop.png"
    assert png.stat().st_size > 1000 and png.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_03_batch_evaluation(tmp_path):
    import jaxctc

    out = run("03_batch_evaluation.py", tmp_path)
    assert "8 tasks x 126 steps" in out and "status: SUCCESS 8" in out and "saved and reloaded" in out
    res = jaxctc.load(tmp_path / "out" / "03_batch.npz")
    assert len(res) == 8 and res.ok.all() and res.kept.tolist() == [0, 1]
    worst = float(re.search(r"worst servo residual \|sigma\|: (\S+)", out).group(1))
    assert worst == pytest.approx(float(np.max(res["servo_max"])), rel=1e-3)  # printed to 4 digits


@pytest.mark.slow
def test_04_tuning(tmp_path):
    out = run("04_tuning.py", tmp_path)
    before, after = map(float, re.search(r"validation loss (\S+) -> (\S+)", out).groups())
    assert after < 0.7 * before  # the tuned gains lower the loss on tasks never trained on
    assert (tmp_path / "out" / "04_tuning.png").stat().st_size > 1000


@pytest.mark.slow
def test_05_stability_chart(tmp_path):
    out = run("05_stability_chart.py", tmp_path)
    share = float(re.search(r"(\d+)% stable", out).group(1))
    assert 0 < share < 100  # both regions on the grid
    assert "SampledStability(dt=0.02 s" in out
    assert (tmp_path / "out" / "05_stability_chart.png").stat().st_size > 1000


@pytest.mark.slow
def test_06_several_hosts_single_process(tmp_path):
    import jaxctc

    out = run("06_several_hosts.py", tmp_path)
    assert "process 0 of 1" in out and "status: SUCCESS 8" in out
    res = jaxctc.load(tmp_path / "out" / "06_several_hosts.npz")
    assert len(res) == 8 and res.ok.all() and res.meta["processes"] == 1
