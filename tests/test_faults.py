"""Injected faults (docs/faults.md, "Statuses and arguments"): a run that blew up is DIVERGED, a bad
start in a batch is flagged per task without touching the others, `tune` refuses to learn from
nothing, and every bad argument gets an error naming the argument, the expected and the actual
value or shape."""

import math
import re
import warnings

import jax.numpy as jnp
import numpy as np
import optax
import pytest

import jaxctc
import jaxctc.models
from jaxctc import _checks as checks
from jaxctc._cli import main as cli
from jaxctc.natural import Mechanism
from models_for_tests import G, double_pendulum, free_masses, pendulum

TS = jnp.arange(9.0) * 0.02  # 0.16 s: 9 samples
X0 = 0.6  # the pendulum's start and reference x (q = [x, z], |q| = 1)


def _start(x):
    return jnp.array([x, -math.sqrt(1.0 - x * x)])


SERVO = jaxctc.ServoConstraint(lambda q, t, p: q[:1] - p["x"], params={"x": jnp.asarray(X0)})


@pytest.fixture(scope="module")
def crane_divergent():
    """The issue's case: the crane under LagrangeCTC sampled every 0.2 s (unstable sampled loop)."""
    crane = jaxctc.models.get("crane")
    ctrl = jaxctc.LagrangeCTC(crane.model, crane.servo)
    roll = jaxctc.closed_loop(crane.model, ctrl, crane.q0, crane.qd0, jnp.arange(21.0) * 0.2, throw=False)
    return crane, roll


def test_crane_at_0_2_s_is_diverged(crane_divergent):
    """Status 0 before (max |servo error| 2.8e51).  Expected from the `Divergence` rule evaluated here
    on the recorded rollout: the first DIVERGED step is the first step where max |phi| exceeds
    1e-2 L (L = max(1, max|q0|)) or the state / servo error their 1e3 bounds; every earlier step is
    SUCCESS."""
    crane, r = crane_divergent
    st = np.asarray(r.status)
    assert int(st.max()) == jaxctc.Status.DIVERGED
    L = max(1.0, float(np.max(np.abs(crane.q0))))
    phi = np.max(np.abs(np.asarray(r.constraint_error)), axis=1)
    dq = np.max(np.abs(np.asarray(r.q - crane.q0)), axis=1)
    qd = np.max(np.abs(np.asarray(r.qd)), axis=1) * 0.2
    se = np.max(np.abs(np.asarray(r.servo_error)), axis=1)
    S = max(L, 0.3)  # sigma(q0, t) of the default task: the 0.3 m payload move
    beyond = (phi > 1e-2 * L) | (dq > 1e3 * L) | (qd > 1e3 * L) | (se > 1e3 * S)
    first = int(np.argmax(beyond))
    assert beyond.any() and np.all(st[:first] == 0) and st[first] == jaxctc.Status.DIVERGED
    assert np.all(st[first:] >= jaxctc.Status.NONFINITE)  # DIVERGED, or NONFINITE once it overflows
    with pytest.raises(jaxctc.SolverError, match=r"failed at step %d: DIVERGED" % first):
        jaxctc._status.raise_on_failure(r.status, "closed_loop")  # what throw=True calls


def test_save_final_keeps_the_worst_status(crane_divergent):
    """closed_loop(save="final") on the diverging run: one row, status the worst of all steps
    (the maximum of the full run's statuses, `Status` being ordered by severity); throw=True
    raises it, saying that the status is the run's worst.  (The values of this run are not
    compared: it grows to 1e51, and the two programs' last-bit differences grow with it; the
    successful run in test_ctc.py compares them bit for bit.)"""
    crane, r = crane_divergent
    ctrl = jaxctc.LagrangeCTC(crane.model, crane.servo)
    ts = jnp.arange(21.0) * 0.2
    f = jaxctc.closed_loop(crane.model, ctrl, crane.q0, crane.qd0, ts, throw=False, options=jaxctc.LoopOptions(save="final"))
    np.testing.assert_array_equal(f.status, [int(np.max(np.asarray(r.status)))])
    assert f.q.shape == (1, 6) and f.u.shape == (1, 4) and float(f.t[0]) == 4.0
    with pytest.raises(jaxctc.SolverError, match=r"worst status of the run\) failed at row 0: DIVERGED"):
        jaxctc.closed_loop(crane.model, ctrl, crane.q0, crane.qd0, ts, options=jaxctc.LoopOptions(save="final"))


@pytest.fixture(scope="module")
def pushed_mass():
    """Two free point masses (no constraints) pushed by a constant 1e4 N: x1 = 0.5 * 1e4 t^2, beyond
    1e3 L (L = 1) after sqrt(0.2) = 0.447 s."""
    model = free_masses()
    ts = jnp.arange(11.0) * 0.1
    q0, qd0 = jnp.zeros(4), jnp.zeros(4)
    return model, ts, q0, qd0, jnp.array([1e4, 0.0])


def test_simulate_diverged_overridable(pushed_mass):
    """DIVERGED exactly at the samples where the `Divergence` rule (L = 1: max |q - q0| > 1e3 or
    dt max |q'| > 1e3), evaluated here on the returned states, holds (the centre of mass moves as
    (1e4 / 3) t^2 / 2: past 1e3 from t = 0.77 s); SolverError with throw=True; no status with
    divergence=None, and the same states.  The first diverged sample is t = 0.8 s (step 8)."""
    model, ts, q0, qd0, u = pushed_mass
    tr = jaxctc.simulate(model, q0, qd0, ts, u, throw=False)
    st = np.asarray(tr.status)
    big = (np.max(np.abs(np.asarray(tr.q)), axis=1) > 1e3) | (0.1 * np.max(np.abs(np.asarray(tr.qd)), axis=1) > 1e3)
    assert big.any() and not big[:7].any() and np.array_equal(st == jaxctc.Status.DIVERGED, big)
    with pytest.raises(jaxctc.SolverError, match=r"simulate failed at step 8: DIVERGED"):
        jaxctc._status.raise_on_failure(tr.status, "simulate")  # what throw=True calls
    off = jaxctc.simulate(model, q0, qd0, ts, u, divergence=None)
    assert int(np.max(off.status)) == 0
    np.testing.assert_array_equal(np.asarray(off.q), np.asarray(tr.q))  # the test changes only statuses


# ------------------------------------------------------------------------------------------------
# one validation for every path: per-task status in evaluate, errors in tune


@pytest.fixture(scope="module")
def batches():
    """Pendulum under LagrangeCTC: [good, bad, good] and [good, good', good] of the same shapes; the
    bad start violates phi = |q|^2 - 1 by 0.11 (|q| = sqrt(1.11))."""
    model = pendulum()
    ctrl = jaxctc.LagrangeCTC(model, SERVO)
    good = [_start(0.6), _start(0.5), _start(0.7)]
    bad = _start(0.5) * math.sqrt(1.11)
    sp = {"x": jnp.array([0.6, 0.55, 0.65])}
    qd0 = jnp.zeros((3, 2))
    with_bad = jaxctc.TaskSet(jnp.stack([good[0], bad, good[2]]), qd0, servo_params=sp)
    clean = jaxctc.TaskSet(jnp.stack(good), qd0, servo_params=sp)
    run = lambda tasks: jaxctc.evaluate(model, ctrl, tasks, TS, progress=False)  # noqa: E731
    with pytest.warns(RuntimeWarning, match="evaluate: float32 data"):
        f32 = run(jaxctc.TaskSet(np.asarray(clean.q0, np.float32), np.asarray(qd0, np.float32), servo_params=sp))
    return run(with_bad), run(clean), f32, model, ctrl, bad


def test_evaluate_flags_only_the_inconsistent_task(batches):
    """The bad task is INCONSISTENT at step 0 (as closed_loop raises for it alone); the other tasks'
    metrics are bitwise those of the batch without it; the summary does not count it as ok."""
    res, clean, _, model, ctrl, bad = batches
    assert res.status.tolist() == [0, jaxctc.Status.INCONSISTENT, 0]
    assert int(res["first_failure"][1]) == 0 and res.status_counts() == {"SUCCESS": 2, "INCONSISTENT": 1}
    assert "INCONSISTENT 1" in res.summary()
    for name, v in res.metrics.items():
        np.testing.assert_array_equal(v[[0, 2]], clean[name][[0, 2]], err_msg=name)
    assert np.all(clean.ok)
    with pytest.raises(ValueError, match=r"max \|phi\(q0, qd0, t0\)\| = 1.100e-01"):
        jaxctc.closed_loop(model, ctrl, bad, jnp.zeros(2), TS)


def test_evaluate_converts_float32_starts(batches):
    """float32 starts: converted with a warning (fixture), every task runs (was a dtype TypeError)."""
    _, clean, f32, *_ = batches
    assert np.all(f32.ok)
    # the starts rounded to float32 (eps 6e-8 on |q0| = 1) move the servo errors by about that much
    np.testing.assert_allclose(f32["servo_rms"], clean["servo_rms"], rtol=1e-5, atol=1e-7)


@pytest.fixture(scope="module")
def tune_setup():
    model = pendulum()
    ctrl = jaxctc.LagrangeCTC(model, SERVO)
    tasks = jaxctc.TaskSet(jnp.stack([_start(0.55), _start(0.65)]), jnp.zeros((2, 2)))
    return model, ctrl, tasks


def test_tune_all_masked_raises(tune_setup):
    """Every start NaN or off phi = 0: every task masked; was final_loss 0.0 with loss_history [0.]."""
    model, ctrl, tasks = tune_setup
    nan = tasks.replace(q0=tasks.q0.at[0].set(jnp.nan).at[1].multiply(1.1))
    with pytest.raises(ValueError, match="every one of the 2 train tasks is masked before the first step"):
        jaxctc.tune(model, ctrl, nan, TS, params_to_tune=["controller.k_beta"], steps=1)


def test_tune_nan_learning_rate_raises(tune_setup):
    """optax.adam(nan): the first update makes the gain NaN; was NaN gains returned silently."""
    model, ctrl, tasks = tune_setup
    with pytest.raises(ValueError, match=r"gains \['controller.k_beta'\] became non-finite .* step 0"):
        jaxctc.tune(model, ctrl, tasks, TS, params_to_tune=["controller.k_beta"], optimizer=optax.adam(jnp.nan),
                    steps=2)


# ------------------------------------------------------------------------------------------------
# unilateral elements


@pytest.fixture(scope="module")
def hoist():
    """A point mass (1.5 kg) hanging on a cable from a fixed point, its height asked to fall at 2 g,
    from a float32 start (float64 Mechanism params: the strict-promotion TypeError before):
    m z'' = T - m g gives T = m (z'' + g) = -m g (closed form) < 0, a cable that pushes."""
    mech = Mechanism(g=G)
    mech.point("A", fixed=(0.0, 0.0))
    mech.point("P")
    mech.point_mass("P", 1.5)
    mech.cable("A", "P", name="hoist")
    model = mech.build()
    servo = jaxctc.ServoConstraint(lambda q, t, p: q[1:2] - (-1.0 - G * t * t))
    ts = jnp.arange(5.0) * 0.01
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tr = jaxctc.inverse_dynamics(model, servo, ts, jnp.array([0.0, -1.0], jnp.float32), jnp.zeros(2, jnp.float32),
                                     method=jaxctc.Multipliers())
    return tr, [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]


def test_negative_cable_tension_warns(hoist):
    tr, caught = hoist
    assert any(re.search(r"cable 'hoist' \(input 0\) would have to push.* 5 of 5 samples", m) for m in caught), caught
    assert abs(float(tr.u[0, 0]) + 1.5 * G) <= 1e-12 * 1.5 * G  # at the exact start state
    assert np.all(np.asarray(tr.u[:, 0]) < 0)


def test_float32_start_converted(hoist):
    """float32 q0, qd0 with float64 model params: the warning of `warn_float32`, a float64 run with
    status 0 (closed_loop and evaluate share the conversion, `_checks.state`; evaluate:
    test_evaluate_converts_float32_starts); the start [0, -1] is exact in float32, so u[0] is the
    closed-form -m g to round-off (asserted above)."""
    tr, caught = hoist
    assert any(re.search(r"inverse_dynamics: float32 data.*converted to float64", m) for m in caught), caught
    assert tr.u.dtype == jnp.float64 and tr.q.dtype == jnp.float64 and int(np.max(tr.status)) == 0


# ------------------------------------------------------------------------------------------------
# bad arguments: (call, expected fragment of the message)


def _lagrange(**kw):
    return jaxctc.LagrangeCTC(pendulum(), SERVO, **kw)


def _disc(**kw):
    return jaxctc.DiscretizationCTC(pendulum(), SERVO, **kw)


def _cl(ctrl, **kw):
    return lambda: jaxctc.closed_loop(pendulum(), ctrl, _start(X0), jnp.zeros(2), TS, **kw)


def _mass_model(M):
    return jaxctc.Model(mass=lambda q, p: jnp.asarray(M, q.dtype), forces=lambda q, qd, t, p: jnp.zeros(2, q.dtype),
                        inputs=jnp.eye(2))


def _redundant():
    return jaxctc.Model(2.0 * jnp.eye(2), lambda q, qd, t, p: jnp.array([0.0, 2.0 * G]), jnp.array([[1.0], [0.0]]),
                        lambda q, t, p: jnp.array([q @ q - 1.0, 2.0 * (q @ q - 1.0)]))


DP = double_pendulum()
DP_SERVO = jaxctc.ServoConstraint(lambda q, t, p: q[jnp.array([0, 2])] - jnp.array([0.3, 0.5]))


def _fd(model, q, qd, u):
    return lambda: jaxctc.forward_dynamics(model, q, qd, 0.0, u)


BAD_ARGUMENTS = {
    "q0_wrong_length": (lambda: jaxctc.simulate(DP, jnp.zeros(3), jnp.zeros(4), TS, jnp.zeros(2)),
                        ValueError, r"argument 'q0' must have shape \(4,\) .* got shape \(3,\)"),
    "q0_batch_shape": (lambda: jaxctc.simulate(DP, jnp.zeros((1, 4)), jnp.zeros(4), TS, jnp.zeros(2)),
                       ValueError, r"'q0' must have shape \(4,\) .* got shape \(1, 4\); one start per call"),
    "substeps_fraction": (_cl(_lagrange(), substeps=1.5), ValueError,
                          r"closed_loop: 'substeps' must be a positive integer, got 1.5"),
    "substeps_tune": (lambda: jaxctc.tune(pendulum(), _lagrange(), jaxctc.TaskSet(_start(X0)[None], jnp.zeros((1, 2))),
                                          TS, params_to_tune=["controller.k_beta"], substeps=0),
                      ValueError, r"tune: 'substeps' must be a positive integer, got 0"),
    "k_alpha_negative": (_cl(_lagrange(k_alpha=-1.0)), ValueError, r"LagrangeCTC: argument 'k_alpha' must be > 0, got -1.0"),
    "k_beta_zero": (_cl(_lagrange(k_beta=0.0)), ValueError, r"LagrangeCTC: argument 'k_beta' must be > 0, got 0.0"),
    "gain_matrix_indefinite": (
        lambda: jaxctc.inverse_dynamics(DP, DP_SERVO, TS, jnp.zeros(4), jnp.zeros(4),
                                        method=jaxctc.Multipliers(k_beta=jnp.array([[1.0, 2.0], [2.0, 1.0]]))),
        ValueError, r"Multipliers: argument 'k_beta' must be symmetric positive definite, got \[\[1.0, 2.0\], \[2.0, 1.0\]\] "
                   r"\(smallest eigenvalue -1\)"),
    "gain_matrix_asymmetric": (
        lambda: jaxctc.inverse_dynamics(DP, DP_SERVO, TS, jnp.zeros(4), jnp.zeros(4),
                                        method=jaxctc.Multipliers(k_alpha=jnp.array([[1.0, 1.0], [0.0, 1.0]]))),
        ValueError, r"argument 'k_alpha' as a matrix must be square and symmetric positive definite, got \[\[1.0, 1.0\]"),
    "kp_negative": (_cl(_disc(kp=-100.0)), ValueError, r"DiscretizationCTC: argument 'kp' must be > 0, got -100.0"),
    "dt_negative": (_cl(_disc(dt=-0.02)), ValueError, r"DiscretizationCTC: 'dt' must be a positive sample time in s"),
    "max_iter_zero": (_cl(_disc(max_iter=0)), ValueError, r"DiscretizationCTC: 'max_iter' must be a positive integer, got 0"),
    "tol_negative": (_cl(_disc(tol=-1e-10)), ValueError, r"DiscretizationCTC: 'tol' must be a positive finite number, got -1e-10"),
    "tol_nan": (lambda: jaxctc.consistent_initial_conditions(pendulum(), _start(X0), jnp.zeros(2), tol=float("nan")),
                ValueError, r"consistent_initial_conditions: 'tol' must be a positive finite number, got nan"),
    "plant_alpha_negative": (lambda: jaxctc.closed_loop(jaxctc.Plant(pendulum(), alpha=-1.0), _lagrange(), _start(X0),
                                                        jnp.zeros(2), TS),
                             ValueError, r"closed_loop: plant: argument 'alpha' must be >= 0, got -1.0"),
    "divergence_bound": (lambda: jaxctc.Divergence(state=-1.0), ValueError,
                         r"Divergence: 'state' must be a positive finite number or None, got -1.0"),
    "divergence_type": (lambda: jaxctc.LoopOptions(divergence=1e3), TypeError,
                        r"LoopOptions: argument 'divergence' must be a jaxctc.Divergence or None .* got float"),
    "options_type": (_cl(_lagrange(), options=dict(delay=1)), TypeError,
                     r"closed_loop: argument 'options' must be a jaxctc.LoopOptions, got dict"),
    "options_unused": (lambda: jaxctc.sampled_stability(pendulum(), _lagrange(), _start(X0), jnp.zeros(2), 0.0, 0.01,
                                                        options=jaxctc.LoopOptions(noise_std=0.1)), ValueError,
                       r"sampled_stability: LoopOptions.noise_std is not used here \(it takes only delay\)"),
    "mass_asymmetric": (_fd(_mass_model([[1.0, 0.5], [0.0, 1.0]]), jnp.zeros(2), jnp.zeros(2), jnp.zeros(2)),
                        ValueError, r"forward_dynamics: the mass matrix mass\(q0, params\) must be symmetric"),
    "mass_indefinite": (_fd(_mass_model([[1.0, 0.0], [0.0, -1.0]]), jnp.zeros(2), jnp.zeros(2), jnp.zeros(2)),
                        ValueError, r"forward_dynamics: the mass matrix mass\(q0, params\) must be .*positive definite"),
    "constraints_redundant": (_fd(_redundant(), _start(X0), jnp.zeros(2), jnp.zeros(1)), ValueError,
                              r"forward_dynamics: redundant constraints: .*phi_q \(2 x 2\) must have full row rank m = 2 at q, got rank 1"),
    "forward_q_shape": (_fd(DP, jnp.zeros(3), jnp.zeros(4), jnp.zeros(2)), ValueError,
                        r"forward_dynamics: argument 'q' must have shape \(4,\) .* got shape \(3,\)"),
    "forward_f_ext_shape": (lambda: jaxctc.forward_dynamics(pendulum(), _start(X0), jnp.zeros(2), 0.0, jnp.zeros(1),
                                                            f_ext=jnp.zeros(3)),
                            ValueError, r"'f_ext' must have shape \(2,\) .* got \(3,\)"),
}


@pytest.mark.parametrize("case", list(BAD_ARGUMENTS))
def test_bad_argument_message(case):
    call, error, fragment = BAD_ARGUMENTS[case]
    with pytest.raises(error, match=fragment):
        call()


def test_float32_grid_is_uniform():
    """A float32 linspace (steps uneven by float32 rounding, ~1e-7 relative) passes the uniform-grid
    check every entry point uses; a float64 grid with one step off by 1e-6 relative still fails."""
    ts32 = jnp.linspace(0.0, 2.0, 801, dtype=jnp.float32)
    d = np.diff(np.asarray(ts32, np.float64))
    assert d.max() - d.min() > 1e-9  # uneven once in float64: the old check rejected it
    out = checks.time_grid(ts32, "inverse_dynamics", dtype=jnp.float64, uniform=True)
    assert out.dtype == jnp.float64
    ts64 = np.arange(801) * 0.0025
    ts64[400:] += 0.0025e-6
    with pytest.raises(ValueError, match=r"'ts' must be uniform \(constant step\)"):
        checks.time_grid(ts64, "inverse_dynamics", dtype=jnp.float64, uniform=True)


def test_cli_horizon_refused_before_allocation(tmp_path, capsys):
    """--horizon 1e9 s at 5 ms: 2e11 samples, beyond the int32 step indices (2**31 - 1), refused as
    a bad value (exit 2, one line naming the option and the bound) before anything is allocated
    (was RESOURCE_EXHAUSTED, then exit 1)."""
    code = cli(["evaluate", "--model", "crane", "--horizon", "1e9", "--tasks", "2", "--out", str(tmp_path / "o"),
                "--no-plots", "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "--horizon 1e+09 s at --dt 0.005 s: expected at most 2147483647 samples" in err and "got 2e+11 samples" in err


def test_cli_tune_nan_learning_rate(tmp_path, capsys):
    """tune --lr nan: one usage line naming the argument (argparse type check), no traceback."""
    with pytest.raises(SystemExit) as e:
        cli(["tune", "--lr", "nan", "--out", str(tmp_path / "t")])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and err.splitlines() == [err]
    assert "argument --lr: expected a positive number, got nan" in err
