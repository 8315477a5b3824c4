"""A real two-process run of ``jaxctc evaluate --distributed`` on 127.0.0.1.

Two `jaxctc evaluate` processes (one CPU device each) join through `jax.distributed.initialize`
(coordinator on a free local port, JAX's gloo CPU collectives, set by the command line), shard each
chunk's task axis over the 2 devices of the 2 processes and gather the metrics; process 0 writes
the result.  The expected result is the single-process run of the same command with 2 simulated
CPU devices (XLA_FLAGS=--xla_force_host_platform_device_count=2): the same task set cut into the
same chunks and the same 2-task shards, so every metric and kept trajectory must be bitwise equal.
(Against a 1-device run the per-device batch is 4 tasks instead of 2 and XLA's CPU code rounds a
few trajectory entries differently in the last bit, so the shard layout is part of "the same run".)
"""

import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from jaxctc._batch.evaluate import load

ARGS = ["evaluate", "--model", "planar_arm", "--tasks", "4", "--seed", "2", "--horizon", "0.1", "--dt", "0.01",
        "--keep", "1", "--no-plots", "--no-progress"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(args, out, **env):
    e = dict(os.environ)  # the test session's XLA_FLAGS (build options, tests/conftest.py): the same in all three
    e.update(JAX_PLATFORMS="cpu", JAXCTC_NO_CACHE="1", **env)  # one CPU device per process unless asked
    return subprocess.Popen([sys.executable, "-m", "jaxctc", *args, "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=e)


@pytest.mark.slow
def test_two_processes_equal_one(tmp_path):
    port = free_port()
    dist = [start([*ARGS, "--distributed", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                   "--process-id", str(i)], tmp_path / "dist") for i in (0, 1)]
    single = start(ARGS, tmp_path / "single",
                   XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip())
    outs = []
    try:
        for p in (*dist, single):
            outs.append(p.communicate(timeout=400))
    finally:
        for p in (*dist, single):
            if p.poll() is None:
                p.kill()
    for p, (o, e) in zip((*dist, single), outs):
        assert p.returncode == 0, o[-2000:] + e[-3000:]
    assert "result:" in outs[0][0] and "result:" not in outs[1][0]  # process 0 writes, process 1 does not

    a, b = load(tmp_path / "dist" / "result.npz"), load(tmp_path / "single" / "result.npz")
    assert a.meta["processes"] == 2 and a.meta["devices"] == 2
    assert b.meta["processes"] == 1 and b.meta["devices"] == 2
    assert a.meta["fingerprint"] == b.meta["fingerprint"]  # the same evaluation (tasks, ts, controller, chunks)
    assert sorted(a.metrics) == sorted(b.metrics) and len(a) == 4 and np.all(a.ok)
    for k in a.metrics:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k
    assert a.kept.tolist() == b.kept.tolist() == [0]
    for k in a.trajectories:
        assert np.array_equal(a.trajectories[k], b.trajectories[k], equal_nan=True), k
