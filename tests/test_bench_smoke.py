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


def test_batch_minor_interpreter_matches_vmap():
    """bench/batch_minor.py's interpreter (the batch as every value's last axis) against jax.vmap,
    on a function with each kind of equation it treats apart: a scan whose carry enters unbatched,
    a while loop with a per-member predicate (members stop at different iterations), dot_general,
    a custom_jvp call, a dynamic slice with an unbatched index, a reshape and a transpose, and an
    integer-array index (JAX's own batching rule, the batch axis moved last)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    sys.path.insert(0, ROOT)
    from bench.batch_minor import vmap_minor

    @jax.custom_jvp
    def soft(x):
        return jnp.log1p(jnp.exp(x))

    soft.defjvp(lambda p, t: (soft(p[0]), t[0] / (1 + jnp.exp(-p[0]))))
    A = jnp.arange(12.0).reshape(3, 4) / 7.0

    def f(x, k):
        y = A @ x  # (3,)
        z, hist = jax.lax.scan(lambda c, a: (c * 0.5 + a * y[0], c), jnp.zeros(()), jnp.arange(4.0))
        it, r = jax.lax.while_loop(lambda s: s[1] > 0.1, lambda s: (s[0] + 1, s[1] * 0.5), (0, jnp.abs(x[0]) + k))
        w = jax.lax.dynamic_slice(jnp.concatenate([x, y]), (2,), (3,))
        m = jnp.outer(y, x[:2]).reshape(2, 3).T
        return jnp.where(x[1] > 0, soft(y), -y), z, hist, it, r, w, m, x[jnp.array([3, 0])]

    rng = np.random.default_rng(0)
    x, k = jnp.asarray(rng.normal(size=(5, 4)) * 3), jnp.asarray(rng.random(5) * 10)
    want, got = jax.jit(jax.vmap(f))(x, k), jax.jit(vmap_minor(f))(x, k)
    assert len(set(np.asarray(want[3]).tolist())) > 1  # the members' loops did stop at different iterations
    for a, b in zip(want, got):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-14, atol=0)
