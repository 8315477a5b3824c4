"""Issue 36, item 4: `jaxctc.feasibility`, the screen of a task set against input bounds (which
tasks ever need a slack cable) from the unbounded open-loop inverse dynamics.  Expected values:
a closed form for a pull-only cable lifting a mass, and on the shipped crane an independent
per-task eager loop of `inverse_dynamics` with a numpy min."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxctc
from jaxctc import InputBounds, models

M1, G, T = 2.0, 9.81, 1.0  # mass, gravity, duration of the commanded downward move
A = np.array([5.0, 9.0, 12.0, 15.0])  # peak downward accelerations of the tasks


def _cable_model():
    """1 DoF: a point mass m under gravity on a cable whose tension u pulls it up, m z'' + m g = u."""
    return jaxctc.Model(mass=jnp.array([[M1]]), forces=lambda q, qd, t, p: jnp.array([M1 * G]) + 0.0 * q,
                        inputs=jnp.array([[1.0]]))


def _ref(t, a):
    """z(t) with z'' = -a sin^2(pi t / T), z(0) = z'(0) = 0 (integrated twice by hand with
    sin^2 = (1 - cos(2 w t)) / 2, w = pi / T)."""
    w = jnp.pi / T
    return -0.5 * a * (0.5 * t**2 + (jnp.cos(2 * w * t) - 1.0) / (4 * w**2))


def _cable_servo():
    return jaxctc.ServoConstraint.output(lambda q, p: q[:1], lambda t, p: jnp.atleast_1d(_ref(t, p["a"])),
                                         params={"a": jnp.asarray(1.0)})


def test_pull_only_cable_closed_form():
    """The exact tension is u(t) = m (g + z'') = m (g - a sin^2(pi t / T)): negative exactly when
    a > g, first at t* = T / pi * asin(sqrt(g / a)) (so the first violating grid point is the first
    one after t*), worst at t = T/2 with violation m (a - g), share of negative samples the share of
    grid points in (t*, T - t*)."""
    ts = jnp.linspace(0.0, T, 41)
    tasks = jaxctc.TaskSet(q0=jnp.zeros((4, 1)), qd0=jnp.zeros((4, 1)), servo_params={"a": jnp.asarray(A)})
    res = jaxctc.feasibility(_cable_model(), _cable_servo(), tasks, ts, bounds=InputBounds(0.0, jnp.inf))
    assert res.method == "FullyActuated"  # n = m + l: the automatic rule of inverse_dynamics
    need = A > G
    np.testing.assert_array_equal(res.feasible, ~need)
    np.testing.assert_array_equal(res.infeasible, np.flatnonzero(need))
    t = np.asarray(ts)
    for i, a in enumerate(A):
        u = M1 * (G - a * np.sin(np.pi * t / T) ** 2)
        np.testing.assert_allclose(res.u_min[i, 0], u.min(), rtol=0, atol=1e-6)
        if not need[i]:
            assert res.first_index[i] == -1 and np.isnan(res.first_violation[i]) and res.worst[i, 0] == 0.0
            assert res.share[i] == 0.0
            continue
        t_star = T / np.pi * np.arcsin(np.sqrt(G / a))
        k = int(np.argmax(t > t_star))
        assert res.first_index[i] == k and res.first_violation[i] == pytest.approx(t[k])
        np.testing.assert_allclose(res.worst[i, 0], M1 * (a - G), rtol=1e-6)
        np.testing.assert_allclose(res.share[i], np.mean((t > t_star) & (t < T - t_star)))
    assert "2 of 4 [2, 3]" in res.summary()


@pytest.mark.filterwarnings("ignore:inverse_dynamics.*would have to push")
def test_crane_screen_matches_hand_check_and_eager_loop():
    """The shipped crane (cables bounded below by 0 by the builder) on five rest-to-rest tasks: the
    shipped default, and pure vertical moves of the whole hanging system (payload centre z_C
    moved, connector height above it h and tilt 0 kept) down 0.8 m in 0.6 s, 3 s and 1.2 s and up
    0.3 m in 0.8 s.

    Hand check (vertical force balance): in a pure vertical move every body accelerates with
    z_C''; the fan thrust lies along the level bar, so the only vertical forces are gravity and
    the cables.  For the payload, m_p (z_C'' + g) is the upward pull of F23 and F24 (equal by
    symmetry); for payload plus connector, (m_p + m_c)(z_C'' + g) is that of F12.  So all three
    tensions are negative exactly where z_C'' < -g, z_C'' = (dz / T^2) s''(t / T) with s the
    9th-order smoothstep of the reference: peak |s''| = 9.37, so only the 0.6 s drop
    (peak 20.8 m/s^2) needs slack, the 1.2 s drop (5.2) and the lift (4.4) do not.  The first
    violating sample and the share of violating samples follow from the sign of z_C'' + g on the
    grid.  Second, independent formulation: an eager loop of one `inverse_dynamics` per task
    (automatic method) and a numpy min of the tensions."""
    crane = models.get("crane")
    p = {k: jnp.asarray(v, jnp.float64) for k, v in crane.servo.params.items()}
    start = np.asarray(p["start"])
    dz = [None, -0.8, -0.8, 0.3, -0.8]
    Ts = [float(p["T"]), 0.6, 3.0, 0.8, 1.2]
    targets = [np.asarray(p["target"])] + [start + [0.0, d, 0.0, 0.0] for d in dz[1:]]
    B = len(Ts)
    sp = {**{k: jnp.stack([v] * B) for k, v in p.items()}, "target": jnp.asarray(np.stack(targets)),
          "T": jnp.asarray(Ts)}
    tasks = jaxctc.TaskSet(q0=jnp.stack([crane.q0] * B), qd0=jnp.stack([crane.qd0] * B), servo_params=sp)
    ts = jnp.arange(0.0, 1.0, 0.01)
    res = jaxctc.feasibility(crane.model, crane.servo, tasks, ts, chunk_size=3)  # 2 chunks, the last padded
    assert res.method == "Multipliers"
    # hand check
    t = np.asarray(ts)
    s2 = jax.vmap(jax.grad(jax.grad(models.smoothstep9)))
    for i in range(1, B):
        zdd = dz[i] / Ts[i] ** 2 * np.asarray(s2(jnp.asarray(np.clip(t / Ts[i], 0.0, 1.0))))
        slack = zdd < -G
        assert res.feasible[i] == (not slack.any())
        if slack.any():
            assert res.first_index[i] == int(np.argmax(slack))
            np.testing.assert_allclose(res.share[i], slack.mean())
    np.testing.assert_array_equal(res.feasible, [True, False, True, True, True])
    # eager loop
    u_min = []
    for i in range(B):
        servo = crane.servo.replace(params={k: v[i] for k, v in sp.items()})
        tr = jaxctc.inverse_dynamics(crane.model, servo, ts, crane.q0, crane.qd0, throw=False)
        u_min.append(np.asarray(tr.u).min(axis=0))
    u_min = np.asarray(u_min)
    np.testing.assert_allclose(res.u_min, u_min, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(res.feasible, u_min[:, :3].min(axis=1) >= 0.0)
    np.testing.assert_allclose(res.worst[:, :3], np.maximum(-u_min[:, :3], 0.0), rtol=1e-9, atol=1e-9)
    assert np.all(res.worst[:, 3] == 0.0)  # the fan thrust is unbounded


def test_feasibility_argument_errors():
    tasks = jaxctc.TaskSet(q0=jnp.zeros((1, 1)), qd0=jnp.zeros((1, 1)), servo_params={"a": jnp.ones(1)})
    with pytest.raises(ValueError, match="no bounds"):
        jaxctc.feasibility(_cable_model(), _cable_servo(), tasks, jnp.linspace(0, 1, 5))
    with pytest.raises(TypeError, match="must be a jaxctc.TaskSet"):
        jaxctc.feasibility(_cable_model(), _cable_servo(), {"q0": 1}, jnp.linspace(0, 1, 5), bounds=InputBounds(0.0))


def test_cli_evaluate_screen(tmp_path, capsys):
    """`jaxctc evaluate --screen` prints the screen's line before the closed loop; on two sampled
    crane tasks (small moves around the shipped one, which needs no slack: the test above) no task
    needs a slack cable."""
    from jaxctc._cli import main

    rc = main(["evaluate", "--model", "crane", "--tasks", "2", "--horizon", "0.3", "--screen", "--out", str(tmp_path),
               "--no-plots", "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "screen: tasks needing an input beyond its bounds (a slack cable): 0 of 2" in out


@pytest.mark.filterwarnings("ignore:inverse_dynamics.*would have to push")
def test_trolley_crane_tangential_screen_uses_the_derivative_array():
    """The trolley crane's load task is tangential (relative degrees (4, 2)): the screen runs
    `DerivativeArray` (the rule of inverse_dynamics) vmapped over the tasks.  Tasks: the shipped
    move, and pure vertical lowerings of the load by 0.8 m in 0.5 s and in 2 s.  Hand check: the
    load hangs from the hoist cable alone, so the cable tension is negative exactly where the
    load's downward acceleration exceeds g: (0.8 / T^2) s''(t / T) peaks at 30 m/s^2 for
    T = 0.5 s (slack) and 1.9 m/s^2 for T = 2 s (none).  Second formulation: eager
    `inverse_dynamics` per task and a numpy min."""
    ex = models.get("trolley_crane")
    p = {k: jnp.asarray(v, jnp.float64) for k, v in ex.servo.params.items()}
    Ts = [float(p["T"]), 0.5, 2.0]
    targets = [p["target"], p["start"] + jnp.array([0.0, -0.8]), p["start"] + jnp.array([0.0, -0.8])]
    B = len(Ts)
    sp = {**{k: jnp.stack([v] * B) for k, v in p.items()}, "target": jnp.stack(targets), "T": jnp.asarray(Ts)}
    tasks = jaxctc.TaskSet(q0=jnp.stack([ex.q0] * B), qd0=jnp.stack([ex.qd0] * B), servo_params=sp)
    ts = jnp.arange(0.0, 1.5, 0.01)
    res = jaxctc.feasibility(ex.model, ex.servo, tasks, ts)
    assert res.method == "DerivativeArray"
    np.testing.assert_array_equal(res.feasible, [True, False, True])
    t = np.asarray(ts)
    zdd = -0.8 / Ts[1] ** 2 * np.asarray(jax.vmap(jax.grad(jax.grad(models.smoothstep9)))(jnp.asarray(np.clip(t / Ts[1], 0, 1))))
    slack = zdd < -G
    assert res.first_index[1] == int(np.argmax(slack))
    np.testing.assert_allclose(res.share[1], slack.mean())
    for i in range(B):
        servo = ex.servo.replace(params={k: v[i] for k, v in sp.items()})
        tr = jaxctc.inverse_dynamics(ex.model, servo, ts, ex.q0, ex.qd0, throw=False)
        u = np.asarray(tr.u)
        # the eager and the vmapped Gauss-Newton may stop at different iterations (a batch runs until
        # its last member converges), each within the solver's tol = 1e-10 of the scaled residual:
        # they agree to that times the input's scale, not absolutely (an input near 0, the trolley's
        # force at rest, differs by ~1e-9 N against a 40 N hoist tension)
        np.testing.assert_allclose(res.u_min[i], u.min(axis=0), rtol=1e-9, atol=1e-10 * np.abs(u).max())
