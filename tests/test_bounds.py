"""Issue 36: input bounds (cables that only pull, saturating actuators) as temporary underactuation:
`InputBounds`, the builder's cable bounds, bounded `LagrangeCTC` / `Multipliers` (least squares and
priority), `Trajectory.saturated`.  Every expected value is derived here in numpy, independently of
the library's solve; each test says how."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxctc
from jaxctc import InputBounds, models

M1, G = 2.0, 9.81  # the pull-only cable lifting a mass
A_DOWN, T_DOWN = 15.0, 0.4  # commanded downward acceleration (> g) and its duration
KA, KB = 20.0, 100.0  # the default servo gains of (3.31)


def _ref(t, xp=jnp):
    """Reference height p(t): accelerating downwards at A_DOWN until T_DOWN, then at constant speed;
    (p, p', p'')."""
    early = t < T_DOWN
    p = xp.where(early, -0.5 * A_DOWN * t**2, -0.5 * A_DOWN * T_DOWN**2 - A_DOWN * T_DOWN * (t - T_DOWN))
    return p, xp.where(early, -A_DOWN * t, -A_DOWN * T_DOWN), xp.where(early, -A_DOWN, 0.0)


def _cable_model():
    """1 DoF: a point mass m under gravity hanging from a cable whose tension u pulls it up:
    m z'' + m g = u (H = [[1]], C = m g)."""
    return jaxctc.Model(mass=jnp.array([[M1]]), forces=lambda q, qd, t, p: jnp.array([M1 * G]) + 0.0 * q,
                        inputs=jnp.array([[1.0]]))


def _cable_servo():
    return jaxctc.ServoConstraint.output(lambda q, p: q[:1], lambda t, p: jnp.atleast_1d(_ref(t)[0]))


@pytest.fixture(scope="module")
def ts():
    return jnp.linspace(0.0, 1.0, 51)


# --- InputBounds ------------------------------------------------------------------------------
def test_input_bounds_validation_messages():
    with pytest.raises(ValueError, match=r"lower <= upper.*lower\[1\] = 2\.0 > upper\[1\] = 1\.0"):
        InputBounds([0.0, 2.0], [1.0, 1.0])
    with pytest.raises(ValueError, match=r"'upper' must not contain NaN"):
        InputBounds(0.0, [1.0, np.nan])
    with pytest.raises(ValueError, match=r"'lower'.*scalar or an \(l,\) vector, got shape \(2, 2\)"):
        InputBounds(np.zeros((2, 2)), 1.0)
    with pytest.raises(ValueError, match=r"same length, got 2 and 3"):
        InputBounds([0.0, 0.0], [1.0, 1.0, 1.0])
    b = InputBounds(0.0, jnp.inf)  # infinite bounds allowed, scalars broadcast
    lo, up = b.arrays(3)
    assert lo.shape == up.shape == (3,) and np.all(np.isinf(np.asarray(up)))
    assert len(jax.tree_util.tree_leaves(b)) == 2  # the values are leaves (differentiable)
    # the length against the model: in the controller's check
    ctl = jaxctc.LagrangeCTC(_cable_model(), _cable_servo(), bounds=InputBounds([0.0, 0.0], jnp.inf))
    with pytest.raises(ValueError, match=r"LagrangeCTC: argument 'bounds' \('lower'\) must have l = 1 entries.*shape \(2,\)"):
        ctl.check(jnp.zeros(1), jnp.zeros(1), 0.0, 0.01)
    with pytest.raises(TypeError, match=r"'bounds' must be None, a jaxctc.InputBounds or \"model\""):
        jaxctc.LagrangeCTC(_cable_model(), _cable_servo(), bounds=(0.0, 1.0))
    with pytest.raises(ValueError, match=r"'priority' must list distinct servo rows in 0\.\.0, got \(1,\)"):
        jaxctc.LagrangeCTC(_cable_model(), _cable_servo(), bounds=b, priority=(1,)).check(jnp.zeros(1), jnp.zeros(1))
    with pytest.raises(ValueError, match=r"Mechanism.thruster: expected lower <= upper for 'F'"):
        mech = jaxctc.Mechanism()
        mech.point("P")
        mech.point_mass("P", 1.0)
        mech.thruster("P", name="F", lower=1.0, upper=0.0)


def test_builder_bounds_cables_and_limits():
    """Cables get lower bound 0 automatically, thrusters / torques their optional limits; the
    crane (three cables and a fan thrust) from the builder is bounded by default."""
    crane = models.get("crane")
    b = crane.model.input_bounds
    np.testing.assert_array_equal(np.asarray(b.lower), [0.0, 0.0, 0.0, -np.inf])
    np.testing.assert_array_equal(np.asarray(b.upper), [np.inf] * 4)
    assert crane.model.replace(input_bounds=None).input_bounds is None  # overridable
    mech = jaxctc.Mechanism()
    mech.point("O", fixed=(0.0, 0.0))
    mech.point("P")
    mech.point_mass("P", 1.0)
    mech.cable("O", "P", name="T")
    mech.thruster("P", (1.0, 0.0), name="F", lower=-2.0, upper=3.0)
    b = mech.build().input_bounds
    np.testing.assert_array_equal(np.asarray(b.lower), [0.0, -2.0])
    np.testing.assert_array_equal(np.asarray(b.upper), [np.inf, 3.0])
    mech2 = jaxctc.Mechanism()
    mech2.point("P")
    mech2.point_mass("P", 1.0)
    mech2.force("P")
    assert mech2.build().input_bounds is None  # nothing limited


# --- the pull-only cable: exact sampled solution ------------------------------------------------
def _cable_exact(ts):
    """The sampled closed loop written by hand (numpy): at each sample the unbounded CTC tension
    u* = m (g + v_k), v_k = p'' - K_alpha (z' - p') - K_beta (z - p) (3.31) at the measured state;
    applied u = max(u*, 0), held on the interval: a parabola, z_{k+1} = z_k + h z'_k + h^2/2 a_k,
    z'_{k+1} = z'_k + h a_k, a_k = u/m - g."""
    ts = np.asarray(ts)
    z, zd = 0.0, 0.0
    out = []
    for k, t in enumerate(ts):
        p, pd, pdd = _ref(t, np)
        u_star = M1 * (G + pdd - KA * (zd - pd) - KB * (z - p))
        u = max(u_star, 0.0)
        out.append((z, zd, u, u_star < 0))
        if k + 1 < len(ts):
            h, a = ts[k + 1] - t, u / M1 - G
            z, zd = z + h * zd + 0.5 * h * h * a, zd + h * a
    z, zd, u, sat = map(np.asarray, zip(*out))
    return z, zd, u, sat


def test_pull_only_cable_closed_loop_exact(ts):
    """closed_loop with LagrangeCTC(bounds=InputBounds(0, inf)) equals the hand-written sampled
    solution to 1e-10 (RK4 integrates the constant acceleration of each held interval exactly);
    saturated exactly where the unbounded tension is negative; saturation is no failure."""
    model = _cable_model()
    ctl = jaxctc.LagrangeCTC(model, _cable_servo(), bounds=InputBounds(0.0, jnp.inf))
    tr = jaxctc.closed_loop(model, ctl, jnp.zeros(1), jnp.zeros(1), ts)
    z, zd, u, sat = _cable_exact(ts)
    assert sat.any() and not sat.all()  # the task asks for slack for a while
    np.testing.assert_allclose(np.asarray(tr.q[:, 0]), z, rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(tr.qd[:, 0]), zd, rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(tr.u[:, 0]), u, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(np.asarray(tr.saturated[:, 0]), sat)
    assert np.all(np.asarray(tr.status) == 0)
    # without bounds: nothing saturated, the tension goes negative
    free = jaxctc.closed_loop(model, jaxctc.LagrangeCTC(model, _cable_servo()), jnp.zeros(1), jnp.zeros(1), ts)
    assert not np.asarray(free.saturated).any() and float(jnp.min(free.u)) < 0


def test_pull_only_cable_inverse_dynamics(ts):
    """Multipliers(bounds=...) integrates the bounded inverse dynamics: u >= 0 everywhere, the
    saturated samples are those with u = 0 where the tension would be m (g + v) < 0 (v by hand at
    the state of the history), status SUCCESS."""
    model, servo = _cable_model(), _cable_servo()
    tr = jaxctc.inverse_dynamics(model, servo, ts, jnp.zeros(1), jnp.zeros(1),
                                 method=jaxctc.Multipliers(bounds=InputBounds(0.0, jnp.inf)))
    z, zd = np.asarray(tr.q[:, 0]), np.asarray(tr.qd[:, 0])
    p, pd, pdd = _ref(np.asarray(ts), np)
    u_star = M1 * (G + pdd - KA * (zd - pd) - KB * (z - p))
    np.testing.assert_allclose(np.asarray(tr.u[:, 0]), np.maximum(u_star, 0.0), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(tr.saturated[:, 0]), u_star < 0)
    assert np.asarray(tr.saturated).any() and np.all(np.asarray(tr.status) == 0)
    plain = jaxctc.inverse_dynamics(model, servo, ts, jnp.zeros(1), jnp.zeros(1), method=jaxctc.Multipliers())
    assert plain.saturated.shape == plain.u.shape and not np.asarray(plain.saturated).any()


# --- the shipped crane ------------------------------------------------------------------------
def _crane_tasks():
    """The crane's default task (no slack needed) and a fast downward payload move (1 m in 0.6 s:
    the payload would have to fall faster than g, slack needed)."""
    crane = models.get("crane")
    p = dict(crane.servo.params)
    fast = crane.servo.replace(params={**p, "target": jnp.array([0.0, -2.3, 0.5, 0.0]), "T": jnp.asarray(0.6)})
    return crane, {"default": crane.servo, "fast": fast}


_CRANE_BOUNDS = {"free": None, "wide": InputBounds(-1e6, 1e6), "model": "model"}
_CRANE_CASES = (("default", "wide"), ("fast", "wide"), ("default", "model"))  # no bound active


@pytest.fixture(scope="module")
def crane_runs():
    """Each task unbounded, with wide bounds and with the model's cable bounds (tension >= 0)."""
    crane, tasks = _crane_tasks()
    ts = jnp.arange(0.0, 1.0, 0.01)
    runs = {}
    for task, servo in tasks.items():
        for kind, bounds in _CRANE_BOUNDS.items():
            ctl = jaxctc.LagrangeCTC(crane.model, servo, bounds=bounds)
            runs[task, kind] = jaxctc.closed_loop(crane.model, ctl, crane.q0, crane.qd0, ts, throw=False)
    return runs


def test_crane_no_active_bound_agrees_in_session(crane_runs):
    """No bound active: the bounded rollouts agree with the unbounded ones (to 1e-12 here: this
    test session builds at LLVM's lowest level, which may order a few operations of a changed
    program differently, tests/test_structure.py::test_test_session_build_level_changes_no_result;
    bit for bit at the users' build level: the subprocess test below); nothing saturated."""
    for task, kind in _CRANE_CASES:
        a, c = crane_runs[task, "free"], crane_runs[task, kind]
        np.testing.assert_allclose(np.asarray(c.q), np.asarray(a.q), rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(c.u), np.asarray(a.u), rtol=1e-12, atol=1e-12)
        assert not np.asarray(c.saturated).any() and np.all(np.asarray(c.status) == 0)


_BITWISE_PROGRAM = """
import json
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jaxctc
from jaxctc import InputBounds, models
crane = models.get("crane")
p = dict(crane.servo.params)
tasks = {"default": crane.servo,
         "fast": crane.servo.replace(params={**p, "target": jnp.array([0.0, -2.3, 0.5, 0.0]), "T": jnp.asarray(0.6)})}
bounds = {"wide": InputBounds(-1e6, 1e6), "model": "model"}
ts = jnp.arange(0.0, 1.0, 0.01)
run = lambda servo, b: jaxctc.closed_loop(crane.model, jaxctc.LagrangeCTC(crane.model, servo, bounds=b), crane.q0,
                                          crane.qd0, ts, throw=False)
out = {}
for task, kind in (("default", "wide"), ("fast", "wide"), ("default", "model")):
    a, b = run(tasks[task], None), run(tasks[task], bounds[kind])
    out[task + "/" + kind] = all(bool(jnp.array_equal(getattr(a, f), getattr(b, f)))
                                 for f in ("q", "qd", "u", "lam", "status", "servo_error")) and not bool(b.saturated.any())
    # and each compiled step at the states of the unbounded rollout
    free = jaxctc.LagrangeCTC(crane.model, tasks[task])
    bnd = jaxctc.LagrangeCTC(crane.model, tasks[task], bounds=bounds[kind])
    f = jax.jit(lambda q, qd, t: free.step((), q, qd, t, 0.01).u)
    g = jax.jit(lambda q, qd, t: bnd.step((), q, qd, t, 0.01).u)
    out[task + "/" + kind + "/steps"] = all(bool(jnp.array_equal(f(a.q[k], a.qd[k], ts[k]), g(a.q[k], a.qd[k], ts[k])))
                                            for k in range(ts.shape[0]))
print(json.dumps(out))
"""


def test_crane_no_active_bound_is_bitwise_unbounded_rollout():
    """No bound active: the whole closed-loop rollout of the shipped crane with the bounded
    controller equals the unbounded one bit for bit (jnp.array_equal of q, qd, u, lam, status,
    servo_error), and so does each compiled controller step at the unbounded rollout's states
    (the bounded step returns jnp.where(inside, u*, u_bounded)), at the build level users get (a fresh process without the test session's
    lowest-LLVM-level flag, as tests/test_structure.py does)."""
    import json
    import os
    import subprocess
    import sys

    from conftest import TEST_SESSION_XLA_FLAGS

    flags = os.environ["XLA_FLAGS"].split()
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "JAXCTC_CACHE_DIR")}
    env["XLA_FLAGS"] = " ".join(f for f in flags if not any(f.startswith(f"--{k}=") for k in TEST_SESSION_XLA_FLAGS))
    p = subprocess.run([sys.executable, "-c", _BITWISE_PROGRAM], env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    result = json.loads(p.stdout.strip().splitlines()[-1])
    assert len(result) == 6 and all(result.values()), result


def test_crane_cables_never_push(crane_runs):
    """With the model's bounds (cables >= 0, built automatically) no applied tension is below 0
    on either task (the unbounded fast move needs negative tensions: checked), the saturated share
    is > 0 for the fast move, and every step succeeds (saturation is not a failure)."""
    free, bounded = crane_runs["fast", "free"], crane_runs["fast", "model"]
    assert float(jnp.min(free.u[:, :3])) < -1.0  # the unbounded controller would push
    for task in ("default", "fast"):
        tr = crane_runs[task, "model"]
        assert float(jnp.min(tr.u[:, :3])) >= -1e-12
        assert np.all(np.asarray(tr.status) == 0)
    share = np.asarray(bounded.saturated).mean(axis=0)
    assert share[:3].max() > 0 and share[3] == 0  # the unbounded fan thrust never saturates
    sat = np.asarray(bounded.saturated)
    np.testing.assert_array_equal(np.asarray(bounded.u)[sat], 0.0)  # held exactly at the bound


# --- priority ---------------------------------------------------------------------------------
MP = 1.5
HP = np.array([[1.0, 0.5], [0.5, 1.0]])
U1_MAX = 4.0


def _planar(umax=U1_MAX):
    """A planar point mass (x, z), gravity along -z, two coupled inputs (H not diagonal); input 1
    limited to |u1| <= umax."""
    model = jaxctc.Model(mass=MP * jnp.eye(2), forces=lambda q, qd, t, p: jnp.array([0.0, MP * G]) + 0.0 * q,
                         inputs=jnp.asarray(HP))
    return model, InputBounds([-umax, -jnp.inf], [umax, jnp.inf])


def _planar_ref(t, xp=jnp):
    """x: a fast oscillation (saturates u1), z: a slow rise; (p, p', p'') each (2,)."""
    w, a = 6.0, 0.8
    p = xp.stack([a * xp.sin(w * t), 0.1 * t * t])
    pd = xp.stack([a * w * xp.cos(w * t), 0.2 * t])
    pdd = xp.stack([-a * w * w * xp.sin(w * t), 0.2 + 0.0 * t])
    return p, pd, pdd


def _planar_servo():
    return jaxctc.ServoConstraint.output(lambda q, p: q, lambda t, p: _planar_ref(t)[0])


@pytest.mark.parametrize("priority", [(1,), (0,), None])
def test_priority_single_state(priority):
    """At a state where u1 must saturate: the expected inputs in closed form (numpy).  Targets
    v = p'' - K_alpha (q' - p') - K_beta (q - p); q'' = M^-1 (H u - C) = (H u - C) / m.  With u1
    held at its bound, priority row i met exactly: u2 = (m v_i + C_i - H[i, 0] u1) / H[i, 1], the
    other row takes the error; least squares: u2 minimises ||H[:, 1] u2 - (m v + C - H[:, 0] u1)||."""
    model, bounds = _planar()
    q, qd, t = np.array([0.05, -0.02]), np.array([0.3, 0.1]), 0.3
    p, pd, pdd = (np.asarray(x) for x in _planar_ref(t, np))
    v = pdd - KA * (qd - pd) - KB * (q - p)
    C = np.array([0.0, MP * G])
    u_star = np.linalg.solve(HP, MP * v + C)
    assert abs(u_star[0]) > U1_MAX  # the bound is active
    u1 = np.sign(u_star[0]) * U1_MAX
    f = MP * v + C - HP[:, 0] * u1
    if priority is None:
        u2 = float(HP[:, 1] @ f / (HP[:, 1] @ HP[:, 1]))
    else:
        u2 = f[priority[0]] / HP[priority[0], 1]
    sol = jaxctc.ctc_accelerations(model, _planar_servo(), jnp.asarray(q), jnp.asarray(qd), t, bounds=bounds,
                                   priority=priority)
    np.testing.assert_allclose(np.asarray(sol.u), [u1, u2], rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(sol.saturated), [True, False])
    qdd = (HP @ np.array([u1, u2]) - C) / MP
    np.testing.assert_allclose(np.asarray(sol.qdd), qdd, rtol=1e-12, atol=1e-12)
    if priority is not None:  # the higher-priority servo-constraint is met to round-off
        i = priority[0]
        assert abs(float(sol.qdd[i]) - v[i]) < 1e-12 * (1 + abs(v[i]))
        assert abs(float(sol.qdd[1 - i]) - v[1 - i]) > 1e-3  # the other takes the error


def test_priority_closed_loop_keeps_high_row():
    """In closed loop with priority on one row, that row's servo error is the unbounded
    controller's (the mass has M = m I: each row's acceleration target (3.31) depends on its own
    row's state only, so a row met exactly at every sample follows the unbounded history; for z,
    whose reference has constant p'', that history is zero) while the other row, whose input
    saturates, takes the error."""
    model, bounds = _planar()
    ts = jnp.linspace(0.0, 1.0, 101)
    p0, pd0, _ = _planar_ref(jnp.asarray(0.0))
    free = jaxctc.closed_loop(model, jaxctc.LagrangeCTC(model, _planar_servo()), p0, pd0, ts)
    ef = np.asarray(free.servo_error)
    assert np.abs(ef[:, 1]).max() < 1e-12 and float(jnp.max(jnp.abs(free.u[:, 0]))) > U1_MAX
    for prio, kept, relaxed in (((1,), 1, 0), ((0,), 0, 1)):
        ctl = jaxctc.LagrangeCTC(model, _planar_servo(), bounds=bounds, priority=prio)
        tr = jaxctc.closed_loop(model, ctl, p0, pd0, ts)
        e = np.asarray(tr.servo_error)
        assert np.asarray(tr.saturated)[:, 0].any() and not np.asarray(tr.saturated)[:, 1].any()
        assert np.abs(e[:, kept] - ef[:, kept]).max() < 1e-10, prio
        assert np.abs(e[:, relaxed] - ef[:, relaxed]).max() > 1e-3, prio
        assert float(jnp.max(jnp.abs(tr.u[:, 0]))) <= U1_MAX and np.all(np.asarray(tr.status) == 0)


# --- differentiability --------------------------------------------------------------------------
@pytest.mark.parametrize("priority", [(1,), None])
def test_gradient_through_bounded_ctc_matches_finite_differences(priority):
    """d/d(k_beta) and d/d(mass) (a model parameter of the controller) of sum(u^2) over a closed
    loop whose input 1 saturates (priority on z, and least squares) against central finite
    differences; the saturation pattern does not switch within the difference step (checked)."""
    model0, bounds = _planar()
    ts = jnp.linspace(0.0, 0.6, 31)
    p0, pd0, _ = _planar_ref(jnp.asarray(0.0))

    def run(kb, mass):
        model = model0.replace(mass=mass * jnp.eye(2))
        ctl = jaxctc.LagrangeCTC(model, _planar_servo(), k_beta=kb, bounds=bounds, priority=priority)
        tr = jaxctc.closed_loop(model0, ctl, p0, pd0, ts, throw=False)
        return jnp.sum(tr.u**2), tr.saturated

    loss = lambda kb, mass: run(kb, mass)[0]  # noqa: E731
    kb, mass = jnp.asarray(100.0), jnp.asarray(MP * 1.1)
    g_kb, g_m = jax.grad(loss, argnums=(0, 1))(kb, mass)
    for x, g, h in ((0, g_kb, 1e-3), (1, g_m, 1e-6)):
        args_p = [kb, mass]
        args_m = [kb, mass]
        args_p[x] = args_p[x] + h
        args_m[x] = args_m[x] - h
        (lp, sp), (lm, sm) = run(*args_p), run(*args_m)
        assert np.asarray(sp).any() and jnp.array_equal(sp, sm)  # saturated, same pattern: away from switching
        fd = (float(lp) - float(lm)) / (2 * h)
        assert abs(fd) > 1e-3  # a genuine dependence
        assert abs(float(g) - fd) <= 1e-5 * abs(fd) + 1e-8, (x, float(g), fd)


def test_bounded_solve_vmaps_like_a_loop():
    """Branch-free: under jax.vmap over states (some saturating, some not) the bounded solve gives
    the per-state results (to round-off) and the same saturation masks."""
    model, bounds = _planar()
    servo = _planar_servo()
    qs = jnp.stack([jnp.array([0.05, -0.02]), jnp.array([0.0, 0.0]), jnp.array([-0.1, 0.03])])
    qds = jnp.stack([jnp.array([0.3, 0.1]), jnp.array([4.55, 0.0]), jnp.array([-2.0, 0.0])])  # middle: u1 = 0 inside
    ts_ = jnp.array([0.3, 0.0, 1.1])
    f = lambda q, qd, t: jaxctc.ctc_accelerations(model, servo, q, qd, t, bounds=bounds, priority=(1,))  # noqa: E731
    batch = jax.vmap(f)(qs, qds, ts_)
    sats = []
    for k in range(3):
        one = f(qs[k], qds[k], ts_[k])
        np.testing.assert_allclose(np.asarray(batch.u[k]), np.asarray(one.u), rtol=1e-13, atol=1e-13)
        np.testing.assert_array_equal(np.asarray(batch.saturated[k]), np.asarray(one.saturated))
        sats.append(bool(one.saturated.any()))
    assert any(sats) and not all(sats)


def test_evaluate_saturation_metrics():
    """evaluate's saturation metrics on the pull-only cable, each recomputed from the rollout by
    hand (numpy): share of held samples per input, the smallest tension, the largest |sigma| while
    held; zeros for the unbounded controller's share."""
    model, servo = _cable_model(), _cable_servo()
    ts = jnp.linspace(0.0, 1.0, 51)
    tasks = jaxctc.TaskSet(q0=jnp.zeros((2, 1)), qd0=jnp.zeros((2, 1)))
    for bounds in (InputBounds(0.0, jnp.inf), None):
        ctl = jaxctc.LagrangeCTC(model, servo, bounds=bounds)
        res = jaxctc.evaluate(model, ctl, tasks, ts, metrics=("saturated_share", "u_min", "servo_max_saturated"))
        tr = jaxctc.closed_loop(model, ctl, jnp.zeros(1), jnp.zeros(1), ts)
        sat = np.asarray(tr.saturated)
        np.testing.assert_allclose(np.asarray(res["saturated_share"][0]), sat.mean(axis=0), rtol=0, atol=1e-15)
        np.testing.assert_allclose(np.asarray(res["u_min"][0]), np.asarray(tr.u).min(axis=0), rtol=1e-12)
        held_err = np.abs(np.asarray(tr.servo_error[:, 0]))[sat[:, 0]]
        np.testing.assert_allclose(float(res["servo_max_saturated"][0]), held_err.max() if held_err.size else 0.0,
                                   rtol=1e-12)
        assert (float(res["saturated_share"][0][0]) > 0) == (bounds is not None)


def test_cli_bounds_option():
    """The command line's --bounds: 'model' by default (LagrangeCTC takes the crane's cable bounds),
    'none' unbounded; a controller without bounds (DiscretizationCTC) is left as it is."""
    from jaxctc._bounds import FROM_MODEL, resolve_bounds
    from jaxctc._cli import build_parser
    from jaxctc._cli._batch import _make_controller

    args = build_parser().parse_args(["evaluate", "--model", "crane"])
    assert args.bounds == "model"
    assert build_parser().parse_args(["evaluate", "--model", "crane", "--bounds", "none"]).bounds == "none"
    crane = models.get("crane")
    quiet = lambda *a, **k: None  # noqa: E731
    c = _make_controller("lagrange", crane, crane.servo, "general", {}, 0.005, quiet, bounds="model")
    assert c.bounds is FROM_MODEL and resolve_bounds(c.bounds, c.model) is crane.model.input_bounds
    assert _make_controller("lagrange", crane, crane.servo, "general", {}, 0.005, quiet, bounds="none").bounds is None
    d = _make_controller("discretization", crane, crane.servo, "general", {}, 0.005, quiet, bounds="model")
    assert not hasattr(d, "bounds")
