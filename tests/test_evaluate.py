"""Batch evaluation (jaxctc.evaluate): equality with single closed loops, poisoning, chunking,
sharding over simulated devices, result files and resume."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import jaxctc
import jaxctc.models
from jaxctc._batch.evaluate import BatchResult, _chunk_jit, configure, evaluate, load
from jaxctc._batch.tasks import TaskSet

MODEL = "planar_arm"
DT = 0.01
TS = np.arange(21) * DT  # 0.2 s
SUB = 1
DIST = 0.3
CHUNK = 8
KEEP = [1, 6]


@pytest.fixture(scope="module")
def setup():
    ex = jaxctc.models.get(MODEL)
    ctrl = jaxctc.LagrangeCTC(ex.model, ex.servo)
    plant = jaxctc.Plant(ex.model)
    tasks = TaskSet.sample(ex, 100, seed=3, target_radius=0.05, param_spread=0.1)
    return ex, plant, ctrl, tasks


def run(setup, tasks, **kw):
    ex, plant, ctrl, _ = setup
    kw.setdefault("chunk_size", CHUNK)
    kw.setdefault("keep", KEEP)
    return evaluate(plant, ctrl, tasks, TS, substeps=SUB, progress=False, **kw, options=jaxctc.LoopOptions(disturbance_std=DIST))


@pytest.fixture(scope="module")
def clean(setup):
    before = _chunk_jit._cache_size()  # compiled chunk programs (traces) so far
    res = run(setup, setup[3])
    return res, _chunk_jit._cache_size() - before


def test_sample_consistent(setup):
    ex, plant, ctrl, tasks = setup
    assert len(tasks) == 100 and tasks[3:10].q0.shape == (7, ex.dims.n) and len(tasks[5]) == 1
    for i in (0, 57):
        d = tasks.task(i)
        model = ex.model.replace(params=d["plant_params"])
        servo = ex.servo.replace(params=d["servo_params"])
        assert np.abs(model.phi(d["q0"], 0.0)).max() < 1e-9
        assert np.abs(servo(d["q0"], 0.0)).max() < 1e-9
    masses = np.asarray(tasks.plant_params["m_tip"]) / float(ex.model.params["m_tip"])
    assert 0.9 <= masses.min() and masses.max() <= 1.1 and masses.std() > 0.01
    again = TaskSet.sample(ex, 100, seed=3, target_radius=0.05, param_spread=0.1)
    assert np.array_equal(np.asarray(again.servo_params["target"]), np.asarray(tasks.servo_params["target"]))


def test_one_trace_and_chunk_sized_buffers(clean):
    res, traces = clean
    assert traces == 1  # 13 chunks (last one padded), one trace
    assert res.meta["chunk_size"] == CHUNK and res.meta["chunks"] == 13
    assert res["servo_rms"].shape == (100,) and res["u_peak"].shape == (100, 2)
    assert np.all(res.ok)


def test_equals_separate_closed_loops(setup, clean):
    ex, plant, ctrl, tasks = setup
    res, _ = clean

    @jax.jit
    def single(pp, sp, q0, qd0, key):
        pl, ct = configure(plant, ctrl, sp, pp)
        return jaxctc.closed_loop(pl, ct, q0, qd0, TS, substeps=SUB, key=key, options=jaxctc.LoopOptions(disturbance_std=DIST))

    for i in range(0, 100, 9):
        d = tasks.task(i)
        r = single(d["plant_params"], d["servo_params"], d["q0"], d["qd0"], d["key"])
        e = np.linalg.norm(np.asarray(r.servo_error), axis=-1)
        np.testing.assert_allclose(res["servo_rms"][i], np.sqrt(np.mean(e**2)), rtol=0, atol=1e-12)
        np.testing.assert_allclose(res["servo_max"][i], e.max(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(res["u_peak"][i], np.abs(np.asarray(r.u)).max(0), rtol=0, atol=1e-9)
        np.testing.assert_allclose(res["constraint_max"][i], np.abs(np.asarray(r.constraint_error)).max(), atol=1e-12)
        assert res["status"][i] == int(np.max(r.status))
        if i in KEEP:
            np.testing.assert_allclose(res.trajectory(i).q, r.q, atol=1e-12)


def test_poisoned_tasks_flagged_others_bitwise(setup, clean):
    res, _ = clean
    tasks = setup[3]
    q0 = np.array(tasks.q0)
    q0[5, 0] = np.nan  # non-finite initial state
    pp = {k: np.array(v) for k, v in tasks.plant_params.items()}
    pp["m_tip"][40] = -1.0  # negative mass: M not positive definite
    sp = {k: np.array(v) for k, v in tasks.servo_params.items()}
    sp["T"][77] = 0.0  # zero-duration reference: 0/0 at t = 0
    bad = tasks.replace(q0=q0, plant_params=pp, servo_params=sp)
    pois = run(setup, bad)
    flagged = np.flatnonzero(pois.status != 0)
    assert flagged.tolist() == [5, 40, 77]
    assert np.all(pois["first_failure"][flagged] >= 0)
    good = np.setdiff1d(np.arange(100), flagged)
    for k in res.metrics:
        assert np.array_equal(res[k][good], pois[k][good]), k
    for k in res.trajectories:
        assert np.array_equal(res.trajectories[k], pois.trajectories[k]), k


def test_chunked_equals_unchunked(setup, clean):
    res, _ = clean
    sub = setup[3][:24]
    one = run(setup, sub, chunk_size=24)
    for k in one.metrics:
        np.testing.assert_allclose(one[k], res[k][:24], rtol=1e-12, atol=1e-14)
    assert one.meta["chunks"] == 1


def test_save_load_roundtrip(clean, tmp_path):
    res, _ = clean
    path = res.save(tmp_path / "r.npz")
    back = load(path)
    assert isinstance(back, BatchResult) and back.meta == res.meta
    for k in res.metrics:
        assert np.array_equal(back[k], res[k])
    for k in res.trajectories:
        assert np.array_equal(back.trajectories[k], res.trajectories[k])
    assert np.array_equal(back.ts, res.ts) and back.kept.tolist() == KEEP
    assert res.meta["controller"]["name"] == "LagrangeCTC" and res.meta["model"] == MODEL
    assert "k_alpha" in res.meta["controller"] and res.meta["seed"] == 3
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".tmp")]


def test_killed_and_resumed_equals_uninterrupted(setup, clean, tmp_path):
    res, _ = clean
    ck = tmp_path / "ck"

    class Killed(Exception):
        pass

    def kill_after_3(i, n):
        if i == 3:
            raise Killed

    with pytest.raises(Killed):
        run(setup, setup[3], checkpoint=ck, on_chunk=kill_after_3)
    assert sorted(f for f in os.listdir(ck) if f.startswith("chunk_")) == [f"chunk_{i:05d}.npz" for i in range(4)]
    with np.load(ck / "chunk_00000.npz") as z:  # kept tasks under the keys of a result file
        assert z["kept"].tolist() == KEEP and z["trajectory/q"].shape[0] == len(KEEP)
    ran = []
    resumed = run(setup, setup[3], checkpoint=ck, resume=True, on_chunk=lambda i, n: ran.append(i))
    assert ran == list(range(4, 13))
    a, b = load(res.save(tmp_path / "a.npz")), load(resumed.save(tmp_path / "b.npz"))
    for k in a.metrics:
        assert np.array_equal(a[k], b[k]), k
    for k in a.trajectories:
        assert np.array_equal(a.trajectories[k], b.trajectories[k]), k
    strip = lambda m: {k: v for k, v in m.items() if k not in ("date", "run_id")}  # noqa: E731
    assert strip(a.meta) == strip(b.meta)
    assert b.meta["run_id"] != a.meta["run_id"]  # the resumed run is the checkpoint's run, not the clean one
    with pytest.raises(ValueError, match="different evaluation"):
        run(setup, setup[3][:50], checkpoint=ck, resume=True)
    with np.load(ck / "chunk_00000.npz") as z:  # a chunk without its kept trajectories (another version)
        np.savez(ck / "chunk_00000.npz", **{k: z[k] for k in z.files if k != "kept"})
    with pytest.warns(UserWarning, match="chunk_00000.npz does not match the sha256.*recomputed"):
        again = run(setup, setup[3], checkpoint=ck, resume=True)  # detected, recomputed (tests/test_checkpoints.py)
    assert np.array_equal(again.trajectories["q"], a.trajectories["q"])


def test_bad_arguments(setup):
    ex, plant, ctrl, tasks = setup
    with pytest.raises(ValueError, match="metric"):
        evaluate(plant, ctrl, tasks, TS, metrics=["nope"], progress=False)
    with pytest.raises(ValueError, match="keys"):
        evaluate(plant, ctrl, tasks.replace(keys=None), TS, progress=False, options=jaxctc.LoopOptions(disturbance_std=1.0))
    with pytest.raises(ValueError, match="keep"):
        evaluate(plant, ctrl, tasks, TS, keep=[100], progress=False)
    with pytest.raises(ValueError, match="positive integer"):
        TaskSet.sample(ex, 0)


SHARDED = textwrap.dedent(
    """
    import os, sys, json
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np, jaxctc, jaxctc.models
    from jaxctc._batch.evaluate import evaluate, load, _chunk_jit
    from jaxctc._batch.tasks import TaskSet
    assert jax.device_count() == 4, jax.devices()
    ex = jaxctc.models.get("{model}")
    tasks = TaskSet.sample(ex, 100, seed=3, target_radius=0.05, param_spread=0.1)[:20]
    res = evaluate(jaxctc.Plant(ex.model), jaxctc.LagrangeCTC(ex.model, ex.servo), tasks, np.arange(21) * {dt},
                   substeps={sub}, options=jaxctc.LoopOptions(disturbance_std={dist}), chunk_size={chunk}, keep={keep},
                   progress=False)
    # inspect the sharding of one chunk's input and output
    from jaxctc._batch.evaluate import _put
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()), ("tasks",))
    sh = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("tasks"))
    x = _put(np.asarray(tasks.q0[:8]), sh)
    E = sys.modules["jaxctc._batch.evaluate"]
    rep = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    t8 = tasks[:8].to_numpy()
    args = [jax.tree_util.tree_map(lambda a: _put(a, sh), l) for l in (t8.q0, t8.qd0, t8.servo_params, t8.plant_params, t8.keys)]
    out, _ = _chunk_jit(jax.device_put(jaxctc.Plant(ex.model), rep), jax.device_put(jaxctc.LagrangeCTC(ex.model, ex.servo), rep),
                        jax.device_put(np.arange(21) * {dt}, rep), *args, np.zeros((0,), np.int32),
                        metrics=tuple((m, E.METRICS[m][0]) for m in res.meta["metrics"]), sharding=sh,
                        substeps={sub}, disturbance=None, disturbance_std={dist}, noise_std=0.0, settle_tol=res.meta["settle_tol"])
    info = dict(devices=res.meta["devices"],
                in_devices=len(x.sharding.device_set), in_shards=[s.data.shape[0] for s in x.addressable_shards],
                out_devices=len(out["servo_rms"].sharding.device_set),
                out_shards=[s.data.shape[0] for s in out["servo_rms"].addressable_shards])
    res.save(sys.argv[1])
    print(json.dumps(info))
    """
)


def test_sharded_over_4_simulated_devices(clean, tmp_path):
    res, _ = clean
    script = SHARDED.format(model=MODEL, dt=DT, sub=SUB, dist=DIST, chunk=CHUNK, keep=KEEP)
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4".strip()  # + the session's
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", script, str(tmp_path / "s.npz")], env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    info = json.loads(out.stdout.strip().splitlines()[-1])
    assert info["devices"] == 4
    assert info["in_devices"] == 4 and info["in_shards"] == [2, 2, 2, 2]
    assert info["out_devices"] == 4 and info["out_shards"] == [2, 2, 2, 2]
    sharded = load(tmp_path / "s.npz")
    for k in res.metrics:
        np.testing.assert_allclose(sharded[k], res[k][:20], rtol=1e-12, atol=1e-14, err_msg=k)
    for k in res.trajectories:
        np.testing.assert_allclose(sharded.trajectories[k], res.trajectories[k], rtol=1e-12, atol=1e-12, err_msg=k)
