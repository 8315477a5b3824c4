"""Gradient tuning (jaxctc.tune): FD-checked gradients through the closed loop (both controllers,
incl. DiscretizationCTC's Newton solves by implicit differentiation), positivity, masking,
checkpointed memory, and tuning problem 2's validation factor."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import jaxctc
from jaxctc import models
import importlib

T = importlib.import_module("jaxctc._tune")  # the module (jaxctc.tune is the function)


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
    return dict(q0=q0, qd0=np.stack(qd0), plant_params=pp)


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
        loss=T.weighted((1e4, T.tracking_loss), (1e10, T.constraint_drift_loss), (1e-4, T.input_rate_loss)),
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
            loss=T.weighted((1e4, T.tracking_loss), (1e10, T.constraint_drift_loss)), gradient=mode)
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
    tasks["qd0"] = tasks["qd0"].copy()
    tasks["qd0"][1, 0] = np.nan
    ts = jnp.arange(0.0, 0.05 + 1e-9, 0.01)
    res = T.tune(jaxctc.Plant(crane.model), jaxctc.LagrangeCTC(crane.model, crane.servo), tasks, ts,
                 params_to_tune=("controller.k_alpha", "controller.k_beta"),
                 loss=T.weighted((1e4, T.tracking_loss)), optimizer=optax.adam(0.1), steps=2)
    assert res.masked.tolist() == [1, 1]
    assert np.all(np.isfinite(res.loss_history)) and np.isfinite(res.final_loss)
    for k, v in res.gains.items():
        assert np.all(np.isfinite(v)) and np.all(v > 0)
        assert not np.allclose(v, res.initial_gains[k])  # the good tasks still moved the gains


@pytest.mark.slow
def test_checkpoint_bounds_gradient_memory(crane):
    """Gradient over a 5000-step rollout: compiled temp memory with and without jax.checkpoint."""
    ctrl = jaxctc.LagrangeCTC(crane.model, crane.servo)
    ts = jnp.arange(5000, dtype=jnp.float64) * 1e-3
    out = {}
    for ck in (False, True):
        def f(kb, q0, qd0, ck=ck):
            c = dataclasses.replace(ctrl, k_beta=kb)
            r = jaxctc.closed_loop(crane.model, c, q0, qd0, ts, checkpoint=ck)
            return T.tracking_loss(r)

        mem = jax.jit(jax.grad(f)).lower(100.0, crane.q0, crane.qd0).compile().memory_analysis()
        out[ck] = mem.temp_size_in_bytes
    print(f"temp bytes: no checkpoint {out[False] / 2**20:.1f} MiB, checkpoint {out[True] / 2**20:.1f} MiB")
    assert out[True] < 2 * 2**20  # stated bound: 2 MiB for 5000 steps (carry + outputs)
    assert out[True] * 4 < out[False]


@pytest.fixture(scope="module")
def servo_result():
    prob = T.crane_servo_problem(n_train=3, n_val=3, t_final=0.6, param_spread=0.1)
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
