"""DerivativeArrayCTC over long horizons (docs/theory.md, section 4D; issue 33): the controller
state stays bounded at rest and the loop stays at the zero-order-hold level for tens of
thousands of samples.

The plant is two cars on a line joined by a spring (masses m1, m2, stiffness k, rest length d),
force F on car 2, output x1 - p(t): relative degree 4, flat, no constraints.  Expected values by
hand from the equations of motion

    m1 x1'' = k (x2 - x1 - d),      m2 x2'' = -k (x2 - x1 - d) + F

so that with x1 = p:  x2 = p + d + m1 p'' / k  and  F = m1 p'' + m2 x2'' = (m1 + m2) p'' +
m1 m2 p'''' / k, evaluated with numpy polynomials of the 9th-order rest-to-rest profile written
out here (no autodiff, no jaxctc).  The one-sample law: sigma'''' + K3 sigma''' + K2 sigma'' +
K1 sigma' + K0 sigma = 0 with x1''' = k (x2' - x1') / m1 and x1'''' = k (x2'' - x1'') / m1 is
linear in F (`_ctc_input_by_hand`).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy.polynomial import Polynomial

import jaxctc
from jaxctc._status import Status
from jaxctc.models import rest_to_rest

M1, M2, K, D = 1.0, 2.0, 40.0, 0.5
T_MOVE, AMP = 1.0, 1.0  # a 1 m move on [0, 1] s
BW = 20.0  # default gains: (s + BW)^4
N = 10001  # samples per run: 10 s at 1 ms, 40 s at 4 ms (one compile for both)

# s(tau) = 126 tau^5 - 420 tau^6 + 540 tau^7 - 315 tau^8 + 70 tau^9 (derivatives 1..4 zero at 0, 1)
S = Polynomial([0.0, 0.0, 0.0, 0.0, 0.0, 126.0, -420.0, 540.0, -315.0, 70.0])


def p_deriv(t, j):
    """p^(j)(t) for p = AMP s(t / T_MOVE), constant outside the move."""
    t = np.asarray(t, dtype=float)
    tau = np.clip(t / T_MOVE, 0.0, 1.0)
    if j == 0:
        return AMP * S(tau)
    inside = (t >= 0.0) & (t <= T_MOVE)
    return np.where(inside, AMP * S.deriv(j)(tau) / T_MOVE**j, 0.0)


def exact_force(t):
    """F = (m1 + m2) p'' + m1 m2 p'''' / k (by hand, see the module docstring)."""
    return (M1 + M2) * p_deriv(t, 2) + M1 * M2 / K * p_deriv(t, 4)


def exact_force_rate_bound():
    """max |F'| over the move (F' = (m1 + m2) p''' + m1 m2 p''''' / k; 756 N/s at the ends, where
    F has a kink: F' jumps to 0 outside the move)."""
    t = np.linspace(0.0, T_MOVE, 200001)
    return float(np.max(np.abs((M1 + M2) * p_deriv(t, 3) + M1 * M2 / K * p_deriv(t, 5))))


def two_cars():
    model = jaxctc.Model(
        mass=jnp.diag(jnp.array([M1, M2])),
        forces=lambda q, qd, t, p: jnp.array([-K * (q[1] - q[0] - D), K * (q[1] - q[0] - D)]),
        inputs=jnp.array([[0.0], [1.0]]),
    )
    servo = jaxctc.ServoConstraint(
        lambda q, t, p: jnp.stack([q[0] - rest_to_rest(t, jnp.zeros(1), AMP * jnp.ones(1), T_MOVE)[0]]))
    return model, servo


@pytest.fixture(scope="module")
def cars():
    model, servo = two_cars()
    ctrl = jaxctc.DerivativeArrayCTC(model, servo, bandwidth=BW, relative_degree=(4,))
    q0, qd0 = jnp.array([0.0, D]), jnp.zeros(2)

    @jax.jit
    def run(ts):
        roll = jaxctc.closed_loop(model, ctrl, q0, qd0, ts, substeps=2, throw=False)

        # the controller's state along the run: the controller replayed at the recorded plant
        # states (deterministic: it reproduces the applied inputs, checked below)
        def replay(state, x):
            out = ctrl.step(state, x[0], x[1], x[2], ts[1] - ts[0])
            return out.state, (out.state.y, out.u)

        ys, us = jax.lax.scan(replay, ctrl.init(q0, qd0, ts[0]), (roll.q, roll.qd, ts))[1]
        return roll, ys, us

    return ctrl, run


@pytest.mark.parametrize("h", [1e-3, 4e-3])
def test_two_cars_long_horizon_bounded_at_rest(cars, h):
    """Two cars, 1 s move, N = 10001 samples (10 s at 1 ms, 40 s at 4 ms), exact plant: SUCCESS
    at every sample; servo error at the zero-order-hold level during the move (<= 0.02 m/s x h;
    measured 6.4e-3 h) and at round-off at rest (the last half: <= 1e-6 x the move's; measured
    5e-15 m); the input within 0.6 h max|F'| of the closed form everywhere (the held input lags
    the kinks of F at the ends of the move by half a sample; measured 0.48 h max|F'|) and <= 1e-9
    x its peak after 3 s; the controller state's input derivatives u^(1..2) zero (the
    zero-order-hold closure: the array determines everything else) and its coefficients at rest
    <= 1e-8 x those of the move.  The old controller failed the first assertion: at 1 ms 4607
    samples NOT_CONVERGED or DIVERGED from t = 4.78 s, at 4 ms 1194 from t = 31.7 s (its u^(1..2),
    the output of a step of round-off, grew x1.015 and x1.08 per sample; at 1 ms 2e94 at 10 s,
    servo error 4e87 m, inputs 2e94 N).  With 10 s at 4 ms it would have passed the first
    assertions and failed the last two (u^(1..2) 7e81 at 10 s)."""
    ctrl, run = cars
    ts = h * np.arange(N)
    roll, ys, us = jax.tree_util.tree_map(np.asarray, run(jnp.asarray(ts)))
    F = exact_force(ts)
    peak = float(np.max(np.abs(F)))
    move = ts <= T_MOVE
    rest = ts >= ts[N // 2]

    bad = np.flatnonzero(roll.status != Status.SUCCESS)
    assert bad.size == 0, (bad.size, ts[bad[:3]], np.unique(roll.status[bad]))
    # the replay is the run's controller (to the solver's tolerance: its iterations may stop one
    # pass apart when XLA fuses the two programs differently; measured 4e-11 x peak)
    assert float(np.max(np.abs(us - roll.u))) <= 1e-8 * peak, float(np.max(np.abs(us - roll.u)))

    se = np.abs(roll.servo_error[:, 0])
    assert float(np.max(se[move])) <= 0.02 * h, float(np.max(se[move]))
    assert float(np.max(se[rest])) <= 1e-6 * float(np.max(se[move])), (float(np.max(se[rest])), float(np.max(se[move])))

    du = np.abs(roll.u[:, 0] - F)
    assert float(np.max(du)) <= 0.6 * h * exact_force_rate_bound(), (float(np.max(du)), h * exact_force_rate_bound())
    assert float(np.max(np.abs(roll.u[ts >= 3.0 * T_MOVE]))) <= 1e-9 * peak

    # y = (q^(2..4) (3 x 2), u^(0..2)): the top input coefficients and the state at rest
    assert float(np.max(np.abs(ys[:, 7:]))) <= 1e-12 * peak, float(np.max(np.abs(ys[:, 7:])))
    assert float(np.max(np.abs(ys[rest]))) <= 1e-8 * float(np.max(np.abs(ys[move]))), (
        float(np.max(np.abs(ys[rest]))), float(np.max(np.abs(ys[move]))))


def _ctc_input_by_hand(q, qd, t):
    """The input that makes sigma'''' + sum_p K_p sigma^(p) = 0 at the measured state (by hand)."""
    Kp = [math.comb(4, p) * BW ** (4 - p) for p in range(4)]
    e = q[1] - q[0] - D
    x1dd = K * e / M1
    x1ddd = K * (qd[1] - qd[0]) / M1
    sig = [q[0] - p_deriv(t, 0), qd[0] - p_deriv(t, 1), x1dd - p_deriv(t, 2), x1ddd - p_deriv(t, 3)]
    # sigma'''' = k / m1 (x2'' - x1'') - p'''' with x2'' = (-k e + F) / m2: affine in F
    s4_at_zero = K / M1 * (-K * e / M2 - x1dd) - p_deriv(t, 4)
    return -(s4_at_zero + sum(k_ * s for k_, s in zip(Kp, sig))) / (K / (M1 * M2))


def test_two_cars_one_sample_input_independent_of_predictor(cars):
    """One sample from arbitrary measured states and arbitrary warm starts (coefficients up to
    1e6, as a long run's state would be if anything integrated in it): u^(0) equals the
    hand-derived control law, and the new state's u^(1..2) are zero whatever the predictor held
    (the old controller returned u^(1..2) of the size of the predictor's residual: a step of
    round-off, see `_numerics.taylor._step`)."""
    ctrl, _ = cars
    rng = np.random.default_rng(3)
    q = np.array([0.0, D]) + 0.1 * rng.standard_normal((6, 2))
    qd = 0.3 * rng.standard_normal((6, 2))
    t = rng.uniform(0.0, 1.5, 6)
    y = rng.standard_normal((6, 9)) * np.array([1.0, 1.0, 10.0, 1e6, 1e3, 1e6, 1.0, 1e6, 1e6])[None, :]

    @jax.jit
    @jax.vmap
    def one(q, qd, t, y):
        state = ctrl.init(q, qd, t)
        out = ctrl.step(type(state)(y, t - 1e-3, state.relative_degree), q, qd, t, 1e-3)
        return out.u, out.state.y, out.status

    u, y_new, status = jax.tree_util.tree_map(np.asarray, one(jnp.asarray(q), jnp.asarray(qd), jnp.asarray(t), jnp.asarray(y)))
    want = np.array([_ctc_input_by_hand(*x) for x in zip(q, qd, t)])
    assert np.all(status == Status.SUCCESS)
    np.testing.assert_allclose(u[:, 0], want, rtol=1e-9, atol=1e-9 * float(np.max(np.abs(want))))
    assert float(np.max(np.abs(y_new[:, 7:]))) <= 1e-9, y_new[:, 7:]
