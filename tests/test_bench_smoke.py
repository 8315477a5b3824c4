"""The benchmark (bench/, `python -m bench`) at tiny sizes, so that it cannot rot.

Runs W1-W3, the compile and horizon measurements with B in {1, 4} and 20 steps, including the
cross-check of final states between jaxctc, batched NumPy and (if installed) CasADi generated C.
"""

import importlib.util
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.slow
def test_bench_smoke(tmp_path):
    if importlib.util.find_spec("numpy") is None:
        pytest.skip("numpy missing")
    args = [sys.executable, "-m", "bench", "--smoke", "--out", str(tmp_path)]
    if importlib.util.find_spec("casadi") is None:
        args.append("--no-casadi")  # CasADi is a bench-only extra: skip its part
    env = dict(os.environ, MPLBACKEND="Agg")
    p = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    files = list((tmp_path / "results").glob("*.json"))
    assert len(files) == 1
    res = json.loads(files[0].read_text())
    assert res["failures"] == []
    for impl in ("jaxctc", "numpy"):
        assert set(res["W1"][impl]) == {"1", "4"}
    assert (tmp_path / "RESULTS-smoke.md").exists()
    assert res["W3"]["ratio"] > 0

