"""jaxctc's stored programs (`jaxctc._export_cache`): what the key follows, and a second process
that calls the stored program instead of tracing it, with bitwise the same results."""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxctc import _export_cache as ec
from jaxctc import models

HERE = os.path.dirname(os.path.abspath(__file__))

K = 2.0
_TABLE = np.array([1.0, 2.0])


class _Opaque:
    pass


_OPAQUE = _Opaque()


@dataclasses.dataclass(frozen=True)
class _Gain:
    k: float

    def __call__(self, q):
        return self.k * q


def _gain_class(call):
    """A class named like `_Gain` whose __call__ has other code."""
    return dataclasses.make_dataclass("_Gain", [("k", float)], namespace={"__call__": call,
                                      "__module__": __name__, "__qualname__": "_Gain"}, frozen=True)


def _with_rule(slope):
    """sin with a custom JVP whose tangent is `slope` times the true one."""
    f = jax.custom_jvp(jnp.sin)
    f.defjvp(lambda primals, tangents: (jnp.sin(primals[0]), slope * jnp.cos(primals[0]) * tangents[0]))
    return f


def _digest(x) -> str:
    fp = ec._Fingerprint()
    fp.add(x)
    return fp.digest()


def _closure(value):
    return lambda q: value * q


def test_fingerprint_follows_code_closures_and_globals(monkeypatch):
    """Each thing a trace reads changes the key; equal things give equal keys (two builds of a
    shipped model, two closures over equal values); an object of an unknown class is refused."""
    f = lambda q: K * q  # noqa: E731 - reads the module global K
    g = lambda q: K * q + 1.0  # noqa: E731 - other code
    assert _digest(f) == _digest(f)
    assert _digest(f) != _digest(g)
    before = _digest(f)
    monkeypatch.setattr(sys.modules[__name__], "K", 3.0)
    assert _digest(f) != before  # the global's value
    assert _digest(_closure(1.0)) == _digest(_closure(1.0))
    assert _digest(_closure(1.0)) != _digest(_closure(1.5))  # the closure's value
    assert _digest(_closure(np.array([1.0, 2.0]))) != _digest(_closure(np.array([1.0, 2.5])))  # array bytes
    h = lambda q: _TABLE @ q  # noqa: E731
    before = _digest(h)
    monkeypatch.setattr(sys.modules[__name__], "_TABLE", np.array([1.0, 3.0]))
    assert _digest(h) != before
    with pytest.raises(ec.Uncacheable):
        _digest(lambda q: _OPAQUE)
    # a callable dataclass: by its fields and by the code of its methods
    assert _digest(_Gain(1.0)) == _digest(_Gain(1.0)) != _digest(_Gain(2.0))
    assert _digest(_Gain(1.0)) != _digest(_gain_class(lambda self, q: self.k * q + 1.0)(1.0))
    # a custom derivative by its rule too, not only by its function
    assert _digest(_with_rule(1.0)) == _digest(_with_rule(1.0)) != _digest(_with_rule(2.0))
    # a library's closures by their values too: optax's optimisers with other learning rates
    assert _digest(optax.adam(1e-3)) == _digest(optax.adam(1e-3)) != _digest(optax.adam(1e-2))
    # shipped models: two separate builds (new closures) give the same key; another model another
    build = models._REGISTRY["crane"]
    one, two = build(), build()
    assert one.model.forces is not two.model.forces
    assert _tree_digest((one.model, one.servo)) == _tree_digest((two.model, two.servo))
    assert _tree_digest(one.model) != _tree_digest(models.get("cartpole").model)


def _tree_digest(tree) -> str:
    fp = ec._Fingerprint()
    ec._tree_static(fp, jax.tree_util.tree_structure(tree))
    return fp.digest()


def test_program_cache_needs_the_persistent_cache(monkeypatch):
    """Off without JAX's persistent compilation cache, with JAXCTC_PROGRAM_CACHE=0, under
    jax.disable_jit, with ENABLED False (the test processes); on with a cache folder."""
    monkeypatch.setenv(ec.ENV_VAR, "1")
    monkeypatch.setattr(ec, "ENABLED", True)
    prev = jax.config.jax_compilation_cache_dir
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        assert ec.folder() is None
        jax.config.update("jax_compilation_cache_dir", "/nonexistent/jaxctc-test")
        assert ec.folder() == os.path.join("/nonexistent/jaxctc-test", ec.SUBFOLDER)
        monkeypatch.setenv(ec.ENV_VAR, "0")
        assert ec.folder() is None
        monkeypatch.setenv(ec.ENV_VAR, "1")
        with jax.disable_jit():
            assert ec.folder() is None
        monkeypatch.setattr(ec, "ENABLED", False)
        assert ec.folder() is None
    finally:
        jax.config.update("jax_compilation_cache_dir", prev)


_SCRIPT = textwrap.dedent(r"""
    import json, os, sys
    import numpy as np
    import jax
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_compilation_cache_dir", sys.argv[1])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    import jax.numpy as jnp
    import jaxctc
    from jaxctc import _export_cache as ec
    ec.MIN_BUILD_S = 0.0  # store every program, however fast it traces (the default skips small ones)
    sys.path.insert(0, sys.argv[3])
    import models_for_tests as mt

    ts = jnp.arange(9.0) * 0.02
    x0 = 0.6
    q0 = jnp.array([x0, -np.sqrt(1.0 - x0 * x0)])
    servo = jaxctc.ServoConstraint(lambda q, t, p: q[:1] - p["x"], params={"x": jnp.asarray(x0)})

    def run():
        model = mt.pendulum()
        r = jaxctc.closed_loop(model, jaxctc.LagrangeCTC(model, servo), q0, jnp.zeros(2), ts)
        return {k: np.asarray(v) for k, v in (("q", r.q), ("u", r.u), ("lam", r.lam), ("status", r.status))}

    def plain():
        os.environ[ec.ENV_VAR] = "0"
        try:
            return run()
        finally:
            os.environ[ec.ENV_VAR] = "1"

    def same(a, b):
        return all(np.array_equal(a[k], b[k]) for k in a)

    def stats(name="_closed_loop"):
        return {w: ec.STATS[(w, name)] for w in ("loaded", "stored", "plain")}

    first = sys.argv[2] == "first"
    saved = os.path.join(sys.argv[1], "results.npz")
    ref = {} if first else dict(np.load(saved))
    out = {}
    earth = run()
    out["earth"] = stats()
    # first process: against the plain call; second: against the first process (so against it too)
    out["earth_same"] = same(earth, plain() if first else {k[6:]: v for k, v in ref.items() if k[:6] == "earth_"})
    # a traced call (under a transformation of the caller's) is not looked up
    jax.make_jaxpr(lambda q: jaxctc.closed_loop(mt.pendulum(), jaxctc.LagrangeCTC(mt.pendulum(), servo), q,
                                                jnp.zeros(2), ts, throw=False).u)(q0)
    out["after_trace"] = stats()
    # the model's global G changed: another key, another program, the right answer
    mt.G = 1.62
    moon = run()
    out["moon"] = stats()
    out["moon_same"] = same(moon, plain() if first else {k[5:]: v for k, v in ref.items() if k[:5] == "moon_"})
    out["u0"] = [float(earth["u"][0, 0]), float(moon["u"][0, 0])]
    if first:
        np.savez(saved, **{f"earth_{k}": v for k, v in earth.items()}, **{f"moon_{k}": v for k, v in moon.items()})
    # a program that builds faster than MIN_BUILD_S is marked "plain": traced as usual, also later
    ec.MIN_BUILD_S = 1e9
    mt.G = 3.71
    run()
    out["mars"] = stats()
    print(json.dumps(out))
""")


def _process(tmp_path, which):
    env = dict(os.environ, **{ec.ENV_VAR: "1"})
    env["PYTHONPATH"] = os.path.dirname(HERE) + os.pathsep + env.get("PYTHONPATH", "")
    res = subprocess.run([sys.executable, "-c", _SCRIPT, str(tmp_path), which, HERE], capture_output=True,
                         text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_second_process_calls_the_stored_program(tmp_path):
    """First process: the closed loop's program is stored (and its results are bitwise those of
    the plain call); a traced call is not looked up; a changed global of the model function gives
    another program.  Second process: both programs are loaded, none is stored or traced, and the
    results are bitwise those of the first process and of the plain call.  A program marked as
    too quick to store is traced in both processes (and not stored by the second)."""
    first = _process(tmp_path, "first")
    assert first["earth"] == {"loaded": 0, "stored": 1, "plain": 0}, first
    assert first["earth_same"]  # bitwise the plain call's
    assert first["after_trace"] == first["earth"]
    assert first["moon"] == {"loaded": 0, "stored": 2, "plain": 0}, first
    assert first["moon_same"]
    # u0 holds the pendulum (m = 2, L = 1) at rest at x0 = 0.6, z0 = -0.8: moments about the pivot,
    # u |z0| = m g x0, so u0 = m g x0 / |z0| (14.715 on earth): the programs use their own g
    assert first["u0"][0] == pytest.approx(2.0 * 9.81 * 0.6 / 0.8, rel=1e-9)
    assert first["u0"][1] == pytest.approx(2.0 * 1.62 * 0.6 / 0.8, rel=1e-9)
    assert first["mars"] == {"loaded": 0, "stored": 2, "plain": 1}, first
    second = _process(tmp_path, "second")
    assert second["earth"] == {"loaded": 1, "stored": 0, "plain": 0}, second
    assert second["earth_same"] and second["moon_same"]  # bitwise the first process's
    assert second["moon"] == {"loaded": 2, "stored": 0, "plain": 0}, second
    assert second["mars"] == {"loaded": 2, "stored": 0, "plain": 1}, second  # the mark, not stored anew
