"""Gradient tuning (jaxctc.tune): FD-checked gradients through the closed loop (both controllers,
incl. DiscretizationCTC's Newton solves by implicit differentiation), positivity, masking, one
gradient evaluation per step, TaskSet-only tasks, float32, checkpointed memory, the command line
and tuning problem 2's validation factor."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import jaxctc
from jaxctc._batch import tune as T  # the module (jaxctc.tune is the function)
from jaxctc import constraint_drift_loss, input_rate_loss, models, tracking_loss, weighted

from models_for_tests import record_transformed_bodies


@pytest.fixture(scope="module")
def crane():
    return models.get("crane")


def _tasks(ex, n, speed=0.05, seed=0):
    rng = np.random.default_rng(seed)
    q0 = np.repeat(np.asarray(ex.q0)[None], n, axis=0)
    qd0 = []
    for i in range(n):
        ps = jaxctc.consistent_initial_conditions(ex.model, ex.q0, jnp.asarray(speed * rng.standard_normal(6)))
        qd0.append(np.asarray(ps.qd))
    pp = {k: jnp.stack([v * (1.0 + 0.05 * i) if k.startswith(("m_", "J_")) else v for i in range(n)])
          for k, v in ex.model.params.items()}
    return jaxctc.TaskSet(jnp.asarray(q0), jnp.asarray(np.stack(qd0)), plant_params=pp)


# (controller, tuned names, gradient mode): the FD test checks reverse mode on LagrangeCTC and
# forward mode (the "auto" choice for <= FORWARD_MAX_PARAMS gains) through DiscretizationCTC's
# Newton solves; test_forward_and_reverse_mode_agree adds reverse mode through those solves.
CASES = {
    "lagrange": (lambda ex: jaxctc.LagrangeCTC(ex.model, ex.servo),
                 ("controller.k_alpha", "controller.k_beta", "plant.alpha", "plant.beta"), "reverse"),
    "discretization": (lambda ex: jaxctc.DiscretizationCTC(ex.model, ex.servo, dt=0.01),
                       ("controller.kp", "controller.kd"), "auto"),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_gradient_matches_finite_differences(crane, name):
    """d loss / d theta_i of the masked batch-mean loss vs central FD at two step sizes
    (coarse step dt = 20 ms so the plant's Baumgarte gains matter; theta = log gain).
    For DiscretizationCTC this goes through one Newton solve per sample: reverse mode through
    lax.while_loop is undefined, so the gradient exists only through custom_root (implicit)."""
    make, names, mode = CASES[name]
    ts = jnp.arange(0.0, 0.12 + 1e-9, 0.02)
    gmap, theta0, vg, bl, data = T.tuning_objective(
        jaxctc.Plant(crane.model), make(crane), _tasks(crane, 2, speed=0.5), ts, params_to_tune=names,
        loss=weighted((1e4, tracking_loss), (1e10, constraint_drift_loss), (1e-4, input_rate_loss)),
        gradient=mode)
    vg = jax.jit(vg)
    mean, grad, _, ok = vg(theta0, data)
    assert bool(np.all(ok))
    f = lambda th: float(vg(th, data)[0])  # noqa: E731  (same compiled function, gradient unused)
    for n in names:
        g = float(grad[n])
        assert abs(g) > 0
        for h in (1e-3, 1e-4):
            fd = (f({**theta0, n: theta0[n] + h}) - f({**theta0, n: theta0[n] - h})) / (2 * h)
            assert abs(fd - g) <= 1e-5 * abs(g), (n, h, g, fd)


def test_forward_and_reverse_mode_agree(crane):
    """DiscretizationCTC (Newton per sample): gradient="forward" (jax.jacfwd, FD-checked above)
    and gradient="reverse" (jax.value_and_grad, through the transposed implicit-function solves
    of custom_root) give the same loss and gradient to round-off; "auto" picks by the number of
    scalar parameters."""
    make, names, _ = CASES["discretization"]
    ts = jnp.arange(0.0, 0.06 + 1e-9, 0.02)
    out = {}
    for mode in ("forward", "reverse"):
        _, theta0, vg, _, data = T.tuning_objective(
            jaxctc.Plant(crane.model), make(crane), _tasks(crane, 2, speed=0.5), ts, params_to_tune=names,
            loss=weighted((1e4, tracking_loss), (1e10, constraint_drift_loss)), gradient=mode)
        out[mode] = jax.jit(vg)(theta0, data)
    (mf, gf, vf, okf), (mr, gr, vr, okr) = out["forward"], out["reverse"]
    assert bool(np.all(okf)) and bool(np.all(okr))
    np.testing.assert_allclose(vf, vr, rtol=1e-13)
    for n in names:
        assert abs(float(gr[n])) > 0
        np.testing.assert_allclose(float(gf[n]), float(gr[n]), rtol=1e-9, atol=1e-12 * abs(float(mr)))
    assert T.gradient_mode("auto", theta0) == "forward"
    assert T.gradient_mode("auto", theta0, checkpoint=True) == "reverse"
    assert T.gradient_mode("auto", {"k": jnp.zeros(T.FORWARD_MAX_PARAMS + 1)}) == "reverse"
    with pytest.raises(ValueError, match="'gradient' must be"):
        T.gradient_mode("backward", theta0)


def test_gradient_linearises_each_loop_body_once(crane, monkeypatch):
    """Under jvp JAX finds which loop carries have a tangent by a fixpoint, differentiating the
    body again while a carry that entered without one (the start state, which does not depend on
    the gains) comes out with one.  The tuning objective gives the start a zero tangent in the
    gains (`_loops.entangle`), so tracing the forward-mode gradient (LagrangeCTC, RK4 plant)
    differentiates no loop body twice (it did the closed-loop step twice before).  Counted on
    JAX's JVP of jaxprs while tracing; the FD test above checks the values."""
    from jax._src.interpreters import ad

    seen = record_transformed_bodies(monkeypatch, ad, "jvp_jaxpr")
    _, theta0, vg, _, data = T.tuning_objective(
        jaxctc.Plant(crane.model), jaxctc.LagrangeCTC(crane.model, crane.servo), _tasks(crane, 2),
        jnp.arange(0.0, 0.06 + 1e-9, 0.02), params_to_tune=("controller.k_alpha", "controller.k_beta"),
        gradient="forward")
    jax.jit(vg).trace(theta0, data)
    assert seen and max(seen.count(i) for i in set(seen)) == 1


def test_positive_parametrisation():
    """log/softplus keep gains positive; matrix gains stay symmetric positive definite."""
    ex = models.get("crane")
    ctrl = jaxctc.LagrangeCTC(ex.model, ex.servo, k_alpha=20.0 * jnp.eye(4), k_beta=100.0)
    for par in ("log", "softplus"):
        gm = T.GainMap.create(jaxctc.Plant(ex.model), ctrl, ("controller.k_alpha", "controller.k_beta"), par)
        th0 = gm.init()
        v0 = gm.value(th0)
        np.testing.assert_allclose(v0["controller.k_alpha"], 20.0 * np.eye(4), atol=1e-12)
        np.testing.assert_allclose(v0["controller.k_beta"], 100.0)
        rng = np.random.default_rng(0)
        th = {k: v + 5.0 * rng.standard_normal(v.shape) - 10.0 for k, v in th0.items()}
        v = gm.value(th)
        K = np.asarray(v["controller.k_alpha"])
        np.testing.assert_allclose(K, K.T)
        assert np.linalg.eigvalsh(K).min() > 0
        assert float(v["controller.k_beta"]) > 0


def test_masking_one_nonfinite_task(crane):
    """One task with a NaN initial velocity: masked (count 1), the update stays finite."""
    tasks = _tasks(crane, 3)
    tasks = tasks.replace(qd0=tasks.qd0.at[1, 0].set(np.nan))
    ts = jnp.arange(0.0, 0.05 + 1e-9, 0.01)
    res = T.tune(jaxctc.Plant(crane.model), jaxctc.LagrangeCTC(crane.model, crane.servo), tasks, ts,
                 params_to_tune=("controller.k_alpha", "controller.k_beta"),
                 loss=weighted((1e4, tracking_loss)), optimizer=optax.adam(0.1), steps=2)
    assert res.masked.tolist() == [1, 1]
    assert np.all(np.isfinite(res.loss_history)) and np.isfinite(res.final_loss)
    for k, v in res.gains.items():
        assert np.all(np.isfinite(v)) and np.all(v > 0)
        assert not np.allclose(v, res.initial_gains[k])  # the good tasks still moved the gains


def test_one_gradient_evaluation_per_step(crane):
    """tune(steps=K) evaluates the loss exactly K times with its gradient plus once per
    validation (steps 0, 1, ..., K) and once for the final train loss, per task: counted by a
    host callback inside the loss (its primal runs once per evaluation in either gradient mode).
    With the train set as validation set, the forward pass at step k equals the step's own loss
    value and the last one is `final_loss`: the loss at the final gains."""
    tasks = _tasks(crane, 2)
    ts = jnp.arange(0.0, 0.04 + 1e-9, 0.01)
    calls = []
    base = weighted((1e4, tracking_loss))

    def counted(roll):
        value = base(roll)
        jax.debug.callback(lambda v: calls.append(1), value)
        return value

    res = jaxctc.tune(jaxctc.Plant(crane.model), jaxctc.LagrangeCTC(crane.model, crane.servo), tasks, ts,
                      params_to_tune=("controller.k_beta",), loss=counted,
                      optimizer=optax.adam(0.1), steps=3, val_tasks=tasks, val_every=1)
    assert len(calls) == len(tasks) * (3 + 4 + 1)  # 3 steps, validation at steps 0..3, final train loss
    assert res.val_steps.tolist() == [0, 1, 2, 3] and res.loss_history.shape == (3,)
    np.testing.assert_allclose(res.val_history[:3], res.loss_history, rtol=1e-12)
    assert res.final_loss == res.val_history[-1] and res.final_loss < res.loss_history[0]
    assert res.theta["controller.k_beta"].dtype == jnp.result_type(float)


def test_tasks_must_be_a_taskset(crane):
    """Dicts are not task sets: a TypeError that names the argument and says to build a TaskSet."""
    plant, ctrl = jaxctc.Plant(crane.model), jaxctc.LagrangeCTC(crane.model, crane.servo)
    ts = jnp.arange(0.0, 0.02 + 1e-9, 0.01)
    good = _tasks(crane, 1)
    as_dict = dict(q0=good.q0, qd0=good.qd0)
    for kwargs, name in ((dict(train_tasks=as_dict), "train_tasks"),
                         (dict(train_tasks=good, val_tasks=as_dict), "val_tasks")):
        with pytest.raises(TypeError, match=f"'{name}' must be a jaxctc.TaskSet.*build one"):
            jaxctc.tune(plant, ctrl, ts=ts, params_to_tune=("controller.k_beta",), steps=1, **kwargs)
    with pytest.raises(TypeError, match="'tasks' must be a jaxctc.TaskSet"):
        T.tuning_objective(plant, ctrl, as_dict, ts, params_to_tune=("controller.k_beta",))


_FLOAT32_SCRIPT = """
import json, warnings
import jax, jax.numpy as jnp, optax, jaxctc
from jaxctc import models
with warnings.catch_warnings(record=True) as caught:  # jax warns on every float64 request under float32
    warnings.simplefilter("always")
    ex = models.get("crane")
    tasks = jaxctc.TaskSet.from_example(ex, 1)
    res = jaxctc.tune(jaxctc.Plant(ex.model), jaxctc.LagrangeCTC(ex.model, ex.servo), tasks, jnp.arange(3) * 0.01,
                      params_to_tune=("controller.k_beta",), steps=1, val_tasks=tasks, optimizer=optax.adam(0.1))
print(json.dumps(dict(x64=bool(jax.config.jax_enable_x64), theta=str(res.theta["controller.k_beta"].dtype),
                      gain=str(res.gains["controller.k_beta"].dtype), final=res.final_loss,
                      float64=[f"{w.filename}:{w.lineno}" for w in caught if "float64" in str(w.message)])))
"""


@pytest.mark.slow
def test_float32_when_x64_is_disabled():
    """With JAXCTC_DISABLE_X64=1 tune works in float32: nothing in it asks for float64."""
    env = dict(os.environ, JAXCTC_DISABLE_X64="1", JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-c", _FLOAT32_SCRIPT], capture_output=True, text=True, env=env,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["x64"] is False and out["theta"] == "float32" and out["gain"] == "float32"
    assert out["float64"] == [], out["float64"]
    assert np.isfinite(out["final"])


@pytest.mark.slow
def test_cli_tune(tmp_path):
    """``jaxctc tune`` (in process): gains, history and the loss plot are written."""
    from jaxctc._cli import main

    out = tmp_path / "tune"
    assert main(["tune", "--tasks", "1", "--steps", "2", "--t-final", "0.05", "--out", str(out)]) == 0
    gains = json.loads((out / "gains.json").read_text())
    assert set(gains["gains"]) == {"controller.k_alpha", "controller.k_beta"}
    hist = json.loads((out / "history.json").read_text())
    assert len(hist["loss_history"]) == 2 and hist["val_steps"] == [0, 1, 2]
    assert (out / "history.csv").read_text().count("\n") == 3
    assert (out / "loss.png").stat().st_size > 1000


@pytest.mark.slow
def test_checkpoint_bounds_gradient_memory(crane):
    """Gradient over a 5000-step rollout: compiled temp memory with and without jax.checkpoint."""
    ctrl = jaxctc.LagrangeCTC(crane.model, crane.servo)
    ts = jnp.arange(5000, dtype=jnp.float64) * 1e-3
    out = {}
    for ck in (False, True):
        def f(kb, q0, qd0, ck=ck):
            c = dataclasses.replace(ctrl, k_beta=kb)
            r = jaxctc.closed_loop(crane.model, c, q0, qd0, ts, options=jaxctc.LoopOptions(remat=ck))
            return tracking_loss(r)

        mem = jax.jit(jax.grad(f)).lower(100.0, crane.q0, crane.qd0).compile().memory_analysis()
        out[ck] = mem.temp_size_in_bytes
    print(f"temp bytes: no checkpoint {out[False] / 2**20:.1f} MiB, checkpoint {out[True] / 2**20:.1f} MiB")
    assert out[True] < 2 * 2**20  # stated bound: 2 MiB for 5000 steps (carry + outputs)
    assert out[True] * 4 < out[False]


@pytest.fixture(scope="module")
def servo_result():
    prob = models.crane_servo_problem(n_train=3, n_val=3, t_final=0.6, param_spread=0.1)
    return prob.run(steps=10, optimizer=optax.adam(0.25))


@pytest.mark.slow
def test_servo_problem_lowers_validation_loss(servo_result):
    """Tuning problem 2 (crane LagrangeCTC K_alpha, K_beta, +-10 % mass mismatch, push +
    random disturbance): validation loss falls at least 3x below the default gains'."""
    res = servo_result
    assert res.masked.sum() == 0
    assert res.val_steps.tolist() == [0, 10]
    assert res.val_factor >= 3.0, (res.val_history, res.gains)  # measured 3.63
    assert res.final_loss < res.loss_history[0]
    print(f"validation loss {res.val_initial:.4g} -> {res.val_final:.4g} (x{res.val_factor:.2f}), gains {res.gains}")
