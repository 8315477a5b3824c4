"""Issue 4: inverse dynamics (multipliers / discretization / newton), LagrangeCTC, DiscretizationCTC,
closed loop.  Horizons are kept short and each jitted function is compiled once per module."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxctc
from jaxctc import models
from jaxctc.models.trolley_crane import exact_inputs


@pytest.fixture(scope="module")
def crane():
    return models.get("crane")


@pytest.fixture(scope="module")
def invdyn():
    """jit-compiled inverse dynamics: one trace per (method, grid length, task structure)."""
    methods = {
        "multipliers": jaxctc.Multipliers(substeps=2),
        # the methods are compared with each other here; the accuracy monitor (tests in
        # test_discretization.py) flags the crane's nearly unused fan thrust, whose error is above
        # 1 % of its own tiny peak at these steps
        "discretization": jaxctc.Discretization(rtol=None),
        "newton": jaxctc.FullyActuated(),
    }
    return {
        name: jax.jit(lambda model, servo, ts, q0, qd0, m=m: jaxctc.inverse_dynamics(
            model, servo, ts, q0, qd0, method=m, throw=False))
        for name, m in methods.items()
    }


@pytest.fixture(scope="module")
def crane_pair(crane, invdyn):
    """multipliers vs discretization on the default crane task over [0, 2 s] at two steps.

    Both steps run on a 401-sample grid (h = 10 ms then reaches 4 s) and keep the samples on
    [0, 2 s]: one compile per method instead of two; the methods march forward, so the kept
    samples are those of the short grid (measured: the same gap, 1.80e-3)."""
    out = {}
    for N in (201, 401):
        ts = jnp.arange(401, dtype=float) * (2.0 / (N - 1))
        a = invdyn["multipliers"](crane.model, crane.servo, ts, crane.q0, crane.qd0)
        b = invdyn["discretization"](crane.model, crane.servo, ts, crane.q0, crane.qd0)
        out[N] = tuple(_head(x, N) for x in (a, b))
    return out


def _head(tr, N):
    """The first N samples of a trajectory (every leaf of it is per sample)."""
    return jax.tree_util.tree_map(lambda x: x[:N], tr)


def test_crane_multipliers_vs_discretization(crane_pair):
    """The two independent formulations agree to <= 0.5 % of peak |u| at h = 5 ms, and the gap
    shrinks (first order: backward Euler) when h is halved (measured 1.8e-3 -> 9.1e-4)."""
    gaps = {}
    for N, (a, b) in crane_pair.items():
        assert int(jnp.max(a.status)) == 0 and int(jnp.max(b.status)) == 0
        gaps[N] = float(jnp.max(jnp.abs(a.u - b.u)) / jnp.max(jnp.abs(a.u)))
    print("crane multipliers-vs-discretization gap (rel. to peak u):", gaps)
    assert gaps[201] < 5e-3
    assert gaps[401] < 0.6 * gaps[201]


def test_crane_three_task_forms_same_inputs(crane, crane_pair, invdyn):
    """(3.16), (3.17)-(3.18) and (3.19)-(3.22) give the same u (direct discretization; the
    general form's u is compared with the multipliers method above)."""
    ts = jnp.arange(401, dtype=float) * 0.01  # the grid of crane_pair[201] (same compiled function)
    ref = crane_pair[201][1]
    for form in ("output", "coordinates"):
        b = _head(invdyn["discretization"](crane.model, crane.tasks[form], ts, crane.q0, crane.qd0), 201)
        assert int(jnp.max(b.status)) == 0
        np.testing.assert_allclose(b.u, ref.u, atol=1e-6 * float(jnp.max(jnp.abs(ref.u))))


def test_multipliers_realises_servo_constraint(crane_pair, crane):
    """Along the multipliers solution the task holds: |sigma| <= 1e-8 (Baumgarte-stabilised)."""
    a, _ = crane_pair[401]
    sig = jax.vmap(crane.servo)(a.q, a.t)
    assert float(jnp.max(jnp.abs(sig))) < 1e-8


# --- closed loop on the crane ------------------------------------------------------------------

K_ALPHA, K_BETA = 10.0, 25.0  # sigma'' + 10 sigma' + 25 sigma = 0: double pole at -5


@pytest.fixture(scope="module")
def crane_loop(crane):
    ctrl = jaxctc.LagrangeCTC(crane.model, crane.servo, k_alpha=K_ALPHA, k_beta=K_BETA)
    ts = jnp.linspace(0.0, 2.0, 1001)  # 2 ms samples, ZOH

    @jax.jit
    def run(plant_model, q0, qd0):
        return jaxctc.closed_loop(plant_model, ctrl, q0, qd0, ts, substeps=2)

    return run


def test_crane_lagrange_error_decays_like_gain_dynamics(crane, crane_loop):
    """From a perturbed consistent start the servo error follows the closed-form solution of
    sigma'' + K_alpha sigma' + K_beta sigma = 0, e(t) = (e0 + (e0' + 5 e0) t) exp(-5 t), to within
    5 % of |e0| (measured 3.3 %: the deviation is the zero-order hold of u over the 2 ms sample,
    first order in the sample time); after 1.5 s only the hold's tracking lag of the still-moving
    reference remains: |sigma| < 1e-3 (measured 3.3e-4); the constraint error stays below 1e-9."""
    p = jaxctc.consistent_initial_conditions(crane.model, crane.q0 + jnp.array([0.02, 0, 0.01, 0.0, 0.01, 0.0]), crane.qd0)
    r = crane_loop(crane.model, p.q, p.qd)
    assert int(jnp.max(r.status)) == 0
    lv = jaxctc.servo_levels(crane.servo, p.q, p.qd, 0.0)
    e0, ed0 = lv.value, lv.vel
    t = r.t[:, None]
    expected = (e0 + (ed0 + 5.0 * e0) * t) * jnp.exp(-5.0 * t)
    dev = float(jnp.max(jnp.abs(r.servo_error - expected)))
    print("deviation from the gain dynamics:", dev, "of |e0| =", float(jnp.max(jnp.abs(e0))))
    assert dev < 0.05 * float(jnp.max(jnp.abs(e0)))
    assert float(jnp.max(jnp.abs(r.servo_error[r.t >= 1.5]))) < 1e-3
    assert float(jnp.max(jnp.abs(r.constraint_error))) < 1e-9


def test_crane_lagrange_parameter_mismatch(crane, crane_loop):
    """Plant with every mass +10 %: the loop stays stable; the tracking error is reported."""
    params = {k: (v * 1.1 if k.startswith("m_") or k.startswith("J_") else v) for k, v in crane.model.params.items()}
    plant = crane.model.replace(params=params)
    r = crane_loop(plant, crane.q0, crane.qd0)
    err = float(jnp.max(jnp.abs(r.servo_error)))
    print(f"LagrangeCTC crane, +10% masses: max |servo error| = {err:.3e}")
    assert int(jnp.max(r.status)) == 0
    assert err < 0.05
    assert float(jnp.max(jnp.abs(r.servo_error[-50:]))) < 0.05


def test_vmap_64_initial_states(crane, crane_loop):
    """A batch of 64 perturbed initial states equals 64 separate calls (same compiled function)."""
    key = jax.random.PRNGKey(0)
    dq = 0.01 * jax.random.normal(key, (64, 6))
    proj = jax.vmap(lambda d: jaxctc.consistent_initial_conditions(crane.model, crane.q0 + d, crane.qd0, throw=False))(dq)
    batched = jax.vmap(crane_loop, in_axes=(None, 0, 0))(crane.model, proj.q, proj.qd)
    for i in range(0, 64, 9):
        single = crane_loop(crane.model, proj.q[i], proj.qd[i])
        np.testing.assert_allclose(batched.q[i], single.q, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(batched.u[i], single.u, rtol=1e-12, atol=1e-10)


def test_closed_loop_unroll_same_results(crane, crane_loop):
    """closed_loop(unroll=2) (two control steps per scan iteration) reproduces unroll=1 (the
    `crane_loop` fixture) on the same perturbed start; unroll < 1 is refused by name."""
    ctrl = jaxctc.LagrangeCTC(crane.model, crane.servo, k_alpha=K_ALPHA, k_beta=K_BETA)
    ts = jnp.linspace(0.0, 2.0, 1001)
    p = jaxctc.consistent_initial_conditions(crane.model, crane.q0 + jnp.array([0.02, 0, 0.01, 0.0, 0.01, 0.0]), crane.qd0)
    ref = crane_loop(crane.model, p.q, p.qd)
    r = jax.jit(lambda q0, qd0: jaxctc.closed_loop(crane.model, ctrl, q0, qd0, ts, substeps=2, options=jaxctc.LoopOptions(unroll=2)))(p.q, p.qd)
    for a, b in ((r.q, ref.q), (r.qd, ref.qd), (r.u, ref.u), (r.servo_error, ref.servo_error)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(r.status, ref.status)
    with pytest.raises(ValueError, match="LoopOptions: 'unroll' must be a positive integer, got 0"):
        jaxctc.closed_loop(crane.model, ctrl, p.q, p.qd, ts, options=jaxctc.LoopOptions(unroll=0))


def test_closed_loop_save_final(crane, crane_loop):
    """closed_loop(save="final") keeps one row: the last sample of save="all" (the `crane_loop`
    fixture, same configuration) to round-off (the same arithmetic, fused into another
    program: 1e-16 relative here), and t = ts[-1:]; its status is the worst of all
    steps (here SUCCESS; the diverging run in test_faults.py checks a failing one).  A `save`
    other than 'all' / 'final' is refused by name."""
    ctrl = jaxctc.LagrangeCTC(crane.model, crane.servo, k_alpha=K_ALPHA, k_beta=K_BETA)
    ts = jnp.linspace(0.0, 2.0, 1001)
    p = jaxctc.consistent_initial_conditions(crane.model, crane.q0 + jnp.array([0.02, 0, 0.01, 0.0, 0.01, 0.0]), crane.qd0)
    ref = crane_loop(crane.model, p.q, p.qd)
    r = jax.jit(lambda q0, qd0: jaxctc.closed_loop(crane.model, ctrl, q0, qd0, ts, substeps=2, options=jaxctc.LoopOptions(save="final")))(p.q, p.qd)
    np.testing.assert_array_equal(r.t, ts[-1:])
    for f in ("q", "qd", "u", "lam", "servo_error", "constraint_error"):
        np.testing.assert_allclose(getattr(r, f), getattr(ref, f)[-1:], rtol=1e-13, atol=1e-13, err_msg=f)
    np.testing.assert_array_equal(r.status, jnp.max(ref.status, keepdims=True))
    with pytest.raises(ValueError, match="LoopOptions: 'save' must be 'all' or 'final', got 'last'"):
        jaxctc.closed_loop(crane.model, ctrl, p.q, p.qd, ts, options=jaxctc.LoopOptions(save="last"))


# --- tangential problem: the trolley crane (relative degree 4, exact inputs by flatness) --------


@pytest.fixture(scope="module")
def trolley():
    return models.get("trolley_crane")


@pytest.fixture(scope="module")
def trolley_errors(trolley, invdyn):
    """Relative error of the discretization inputs against the closed-form (flat) inputs, at 1000
    and 2000 steps over the 6 s manoeuvre (both on a 2001-sample grid, the first N samples kept:
    one compile; measured the same errors as on the short grid)."""
    T = float(trolley.servo.params["T"])
    exact = jax.jit(jax.vmap(lambda t: exact_inputs(t, trolley.model.params, trolley.servo.params)))
    out = {}
    for N in (1001, 2001):
        ts = jnp.linspace(0.0, T, N)
        tr = _head(invdyn["discretization"](trolley.model, trolley.servo, jnp.arange(2001, dtype=float) * (T / (N - 1)),
                                            trolley.q0, trolley.qd0), N)
        assert int(jnp.max(tr.status)) == 0
        ue = np.asarray(exact(ts))
        out[N] = np.max(np.abs(np.asarray(tr.u) - ue), axis=0) / np.max(np.abs(ue), axis=0)
    return out


def test_trolley_is_tangential(trolley, invdyn):
    """The multipliers method reports TANGENTIAL (never a silent NaN) and throw=True names it."""
    cp = jaxctc.coupling(trolley.model, trolley.servo, trolley.q0)
    assert bool(cp.tangential) and int(cp.rank) == 1
    ts = jnp.linspace(0.0, 0.1, 11)
    tr = invdyn["multipliers"](trolley.model, trolley.servo, ts, trolley.q0, trolley.qd0)
    st = np.asarray(tr.status)
    assert st[0] == jaxctc.Status.TANGENTIAL  # the cause, at the first step
    assert np.all(st[1:] == jaxctc.Status.NONFINITE)  # then the state it could not compute
    with pytest.raises(jaxctc.SolverError, match=r"TANGENTIAL.*method=jaxctc\.Discretization\(\)"):
        jaxctc.inverse_dynamics(trolley.model, trolley.servo, ts, trolley.q0, trolley.qd0, method=jaxctc.Multipliers())
    with pytest.raises(ValueError, match="sigma_q N H is singular.*DiscretizationCTC"):
        jaxctc.closed_loop(trolley.model, jaxctc.LagrangeCTC(trolley.model, trolley.servo), trolley.q0, trolley.qd0, ts)


def test_trolley_discretization_matches_exact_inputs(trolley_errors):
    """<= 1 % of peak at 1000 steps (measured: F 0.91 %, T 6e-8), and the error falls when the step
    is halved: observed order ~1 for F (backward Euler), ~2 for the tension."""
    e1, e2 = trolley_errors[1001], trolley_errors[2001]
    print("trolley discretization error (rel. to peak) at 1000 / 2000 steps:", e1, e2)
    assert np.all(e1 <= 0.01)
    order = np.log2(e1 / e2)
    print("observed order:", order)
    assert order[0] > 0.8  # F, relative degree 4
    assert order[1] > 1.5  # T, relative degree 2


# --- cart-pole: collocated (LagrangeCTC) and non-collocated (DiscretizationCTC) ------------------


@pytest.fixture(scope="module")
def cartpole():
    return models.get("cartpole")


@pytest.fixture(scope="module")
def cartpole_runs(cartpole):
    ts = jnp.linspace(0.0, cartpole.t_final, 1501)
    col = jaxctc.LagrangeCTC(cartpole.model, cartpole.tasks["collocated"], k_alpha=10.0, k_beta=25.0)
    # tracking is what these runs test; the accuracy monitor (rtol) flags a short burst of
    # round-off chatter in the input around t = 1 s at this 2 ms step (see test_derivative_array)
    nc = jaxctc.DiscretizationCTC(cartpole.model, cartpole.tasks["noncollocated"], dt=2e-3, kp=100.0, kd=20.0, rtol=None)

    def run(ctrl, plant):
        return jax.jit(lambda: jaxctc.closed_loop(plant, ctrl, cartpole.q0, cartpole.qd0, ts, substeps=2, throw=False))()

    mism = cartpole.model.replace(params={k: (v * 1.1 if k.startswith("m_") else v) for k, v in cartpole.model.params.items()})
    return {"col": run(col, cartpole.model), "nc": run(nc, cartpole.model), "col_mism": run(col, mism), "nc_mism": run(nc, mism)}


def test_cartpole_noncollocated_is_tangential(cartpole):
    assert bool(jaxctc.coupling(cartpole.model, cartpole.tasks["noncollocated"], cartpole.q0).tangential)


@pytest.mark.parametrize("case", ["col", "nc"])
def test_cartpole_tracks(cartpole_runs, cartpole, case):
    """Exact model: max |servo error| < 1e-2 m over the move, < 1e-3 m at the end (tip or cart at
    the 0.5 m target)."""
    r = cartpole_runs[case]
    assert int(jnp.max(r.status)) == 0
    assert float(jnp.max(jnp.abs(r.servo_error))) < 1e-2
    assert float(jnp.max(jnp.abs(r.servo_error[-100:]))) < 1e-3
    x = r.q[-1, 0] if case == "col" else r.q[-1, 2]
    assert abs(float(x) - 0.5) < 1e-3


@pytest.mark.parametrize("case", ["col_mism", "nc_mism"])
def test_cartpole_mismatch_stable(cartpole_runs, case):
    """+10 % masses in the plant: stable, bounded error (reported)."""
    r = cartpole_runs[case]
    err = float(jnp.max(jnp.abs(r.servo_error)))
    print(f"cart-pole {case}: max |servo error| = {err:.3e}, final {float(jnp.abs(r.servo_error[-1, 0])):.3e}")
    assert int(jnp.max(r.status)) == 0
    assert err < 0.05
    assert float(jnp.max(jnp.abs(r.q[:, 0]))) < 2.0


# --- fully actuated Newton ---------------------------------------------------------------------


def test_fully_actuated_newton_matches_multipliers(invdyn):
    """planar_arm (n = m + l): FullyActuated (docs/theory.md, section 4C) and the hyper-matrix method agree."""
    arm = models.get("planar_arm")
    ts = jnp.linspace(0.0, 1.0, 101)
    a = invdyn["newton"](arm.model, arm.servo, ts, arm.q0, arm.qd0)
    b = invdyn["multipliers"](arm.model, arm.servo, ts, arm.q0, arm.qd0)
    assert int(jnp.max(a.status)) == 0 and int(jnp.max(b.status)) == 0
    np.testing.assert_allclose(a.u, b.u, atol=1e-6 * float(jnp.max(jnp.abs(a.u))))
    np.testing.assert_allclose(a.q, b.q, atol=1e-8)


def test_newton_rejects_underactuated(crane):
    with pytest.raises(ValueError, match=r"method=jaxctc\.FullyActuated\(\) needs a fully actuated model"):
        jaxctc.inverse_dynamics(crane.model, crane.servo, jnp.linspace(0, 0.1, 3), crane.q0, crane.qd0,
                                method=jaxctc.FullyActuated())


def test_servo_count_must_match_inputs(crane):
    bad = jaxctc.ServoConstraint(lambda q, t, p: q[:2])
    with pytest.raises(ValueError, match="2 servo-constraints but the model has l = 4 inputs"):
        jaxctc.inverse_dynamics(crane.model, bad, jnp.linspace(0, 0.1, 3), crane.q0, crane.qd0)


def test_eager_closed_loop_compiles_once_per_configuration(crane):
    """A second eager closed_loop with other gains and another start reuses the compiled loop
    (gains and states are data of the one jit per configuration); a static option (substeps) is
    a new configuration."""
    from jaxctc._simulate import _closed_loop

    ts = jnp.linspace(0.0, 0.1, 11)
    runs = []
    before = _closed_loop._cache_size()
    for k_beta, dq in ((25.0, 0.0), (64.0, 0.01)):
        p = jaxctc.consistent_initial_conditions(crane.model, crane.q0 + dq, crane.qd0)
        runs.append(jaxctc.closed_loop(crane.model, jaxctc.LagrangeCTC(crane.model, crane.servo, k_beta=k_beta),
                                       p.q, p.qd, ts))
    assert _closed_loop._cache_size() - before == 1
    assert not np.allclose(runs[0].u, runs[1].u)  # the second call did use its own gain and start
    class Push:  # a disturbance need not be hashable (it is compared by identity)
        __hash__ = None

        def __call__(self, t):
            return jnp.full((6,), 0.1) * jnp.sin(t)

    jaxctc.closed_loop(crane.model, jaxctc.LagrangeCTC(crane.model, crane.servo), crane.q0, crane.qd0, ts, substeps=2, options=jaxctc.LoopOptions(disturbance=Push()))
    assert _closed_loop._cache_size() - before == 2
