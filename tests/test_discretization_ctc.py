"""Issue 33: `DiscretizationCTC`'s one-step prediction matches the zero-order-hold plant, so its
servo error vanishes with the sample time dt.

The controller used to predict the sample by one backward-Euler step, q1 = q + h v1 with
v1 = v + h a, i.e. q1 = q + h v + h^2 a, while the plant under the held input moves
q + h v + h^2/2 a: it asked for about half the acceleration the task needs and tracked with a
bias of about ref''/(2 K_P), the same at every dt (5 mm for a unit mass on x = t^2/2 with
K_P = 100, from 16 ms down to 0.25 ms; 5.8 % input error on the collocated cart-pole), every
sample SUCCESS.  Now the task and the geometric constraints are imposed at the held-input
position q1 = q + h v + h^2/2 a, v1 = v + h a, and the PD law is discretised over the sample with
the same constant acceleration (docs/theory.md, section 4B, "Feedback").

Expected values here come from hand derivations (the sampled loop of a unit point mass is linear:
its 2 x 2 recursion is written out below) and from an independent method (the derivative-array
inverse dynamics, section 4D), not from the controller.
"""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxctc
from jaxctc import models

KP, KD = 100.0, 20.0
DTS = (16e-3, 8e-3, 4e-3, 2e-3, 1e-3)


def _grid(t_final, dt):
    return jnp.asarray(np.arange(int(round(t_final / dt)) + 1) * dt)


# --- unit point mass: the sampled loop by hand -----------------------------------------------------


def _unit_mass():
    """x'' = u: mass 1, no forces, input matrix 1, no constraints (n = l = 1, m = 0)."""
    return jaxctc.Model(mass=jnp.eye(1), forces=lambda q, qd, t, p: jnp.zeros(1), inputs=jnp.eye(1))


def _recursion(h, e0, ed0, n_steps, defect):
    """The sampled loop of the unit mass with DiscretizationCTC(kp=KP, kd=KD) and the exact plant,
    derived by hand.

    Controller, from the measured x, v at t (errors e = x - r(t), e' = v - r'(t)): the PD law over
    one held-input sample (constant error acceleration a_e, implicit) gives the target
        e* = ((1 + h kd) e + h (1 + h kd/2) e') / D,   D = 1 + h kd + h^2 kp/2.
    Its Newton system (dynamics v1 - v - h u = 0, task x + h/2 (v + v1) - r(t + h) = e*) is linear
    and solved exactly: u = 2 (r(t + h) + e* - x - h v) / h^2.  Plant (u held; RK4 is exact for a
    constant acceleration): x+ = x + h v + h^2/2 u = r(t + h) + e*, v+ = v + h u.  So
        e_{k+1}  = e*,
        e'_{k+1} = e' + 2 (e* - e - h e') / h + d_k = (-h kp e + (1 - h^2 kp/2) e') / D + d_k,
    with d_k = 2 (r(t+h) - r(t) - h r'(t)) / h - (r'(t+h) - r'(t)) the reference's defect under
    constant acceleration: 0 for r = t^2/2, -h^2/6 for r = t^3/6.  The state after each sample is
    linear in the one before:  x_{k+1} = M x_k + (0, d_k),
        M = [[1 + h kd, h (1 + h kd/2)], [-h kp, 1 - h^2 kp/2]] / D.
    Returns the (n_steps + 1, 2) history of (e, e')."""
    D = 1 + h * KD + 0.5 * h * h * KP
    M = np.array([[1 + h * KD, h * (1 + 0.5 * h * KD)], [-h * KP, 1 - 0.5 * h * h * KP]]) / D
    x = np.array([e0, ed0], float)
    out = [x]
    for _ in range(n_steps):
        x = M @ x + np.array([0.0, defect])
        out.append(x)
    return np.array(out)


def _run_unit_mass(ref, dref, t_final, dt, x0=0.0):
    servo = jaxctc.ServoConstraint(lambda q, t, p: q - ref(t))
    ts = _grid(t_final, dt)
    ctrl = jaxctc.DiscretizationCTC(_unit_mass(), servo, kp=KP, kd=KD, rtol=None)
    r = jaxctc.closed_loop(_unit_mass(), ctrl, jnp.full(1, x0), jnp.zeros(1), ts)
    e = np.asarray(r.servo_error[:, 0])
    ed = np.asarray(r.qd[:, 0]) - np.asarray([dref(t) for t in np.asarray(ts)])
    return np.stack([e, ed], axis=1), np.asarray(r.status)


@pytest.mark.parametrize("x0", [0.0, 0.01])
def test_unit_mass_quadratic_reference_is_the_hand_recursion(x0):
    """x = t^2/2 from rest at x(0) = 0 (and from a 10 mm offset, so the transient is tested too):
    the rollout is the recursion of `_recursion` with d = 0 to 1e-10 at every dt; from rest its
    fixed point, the steady servo error, is 0 (a constant acceleration is what the held input
    makes).  The old backward-Euler prediction tracked this with the steady error
    -ref'' (1 + h kd + h^2 kp) / (2 kp) = -5.0 mm (1 ms) ... -6.7 mm (16 ms), SUCCESS throughout."""
    for dt in DTS:
        got, status = _run_unit_mass(lambda t: 0.5 * t**2, lambda t: t, 2.0, dt, x0)
        want = _recursion(dt, x0, 0.0, got.shape[0] - 1, 0.0)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10, err_msg=f"dt = {dt}")
        assert np.all(status == 0)
        if x0 == 0.0:
            assert np.max(np.abs(got[:, 0])) < 1e-10  # was 5 mm


def test_unit_mass_cubic_reference_steady_error_is_first_order():
    """x = t^3/6 (constant jerk: a held input cannot follow it within a sample) from rest: the
    rollout is the recursion of `_recursion` with d = -h^2/6 to 1e-10, and it settles at its fixed
    point, solved by hand from (I - M) x = (0, d):
        e_ss = -h (2 + h kd) / (12 kp),   e'_ss = -h^2 / 12,
    O(dt): it halves as dt halves (16, 8, 4, 2, 1 ms).  The old prediction's error was about
    -ref''(t) / (2 kp) = -t / (2 kp) (-15 mm at t = 3 s), growing with t, the same at every dt."""
    steady = []
    for dt in DTS:
        got, status = _run_unit_mass(lambda t: t**3 / 6, lambda t: 0.5 * t**2, 3.0, dt)
        want = _recursion(dt, 0.0, 0.0, got.shape[0] - 1, -dt * dt / 6)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10, err_msg=f"dt = {dt}")
        assert np.all(status == 0)
        e_ss = -dt * (2 + dt * KD) / (12 * KP)
        np.testing.assert_allclose(got[-1], [e_ss, -dt * dt / 12], rtol=1e-6, atol=1e-10)
        steady.append(got[-1, 0])
    ratio = np.asarray(steady[:-1]) / np.asarray(steady[1:])
    print("cubic reference: steady servo error per dt", dict(zip(DTS, steady)), "ratios", ratio)
    assert np.all((ratio > 1.95) & (ratio < 2.2))  # 2 (2 + 2 h kd) / (2 + h kd): 2.15 ... 2.01


# --- cart-pole, collocated task -------------------------------------------------------------------


@pytest.fixture(scope="module")
def cartpole():
    return models.get("cartpole")


def test_one_sample_lands_on_the_target(cartpole):
    """The prediction is the zero-order-hold motion: from a state mid-move (off the reference), the
    plant driven by the held input for one sample (RK4, 32 substeps) lands on the controller's
    target servo error e1 (`target_error`) to O(h^3), the local error of a constant-acceleration
    prediction (measured ratio 7.6 ... 7.9 per halving).  The backward-Euler prediction missed it
    by h^2/2 q_c'' (ratio 4)."""
    ex, servo = cartpole, cartpole.tasks["collocated"]
    ts = _grid(0.8, 2e-3)
    r = jaxctc.closed_loop(ex.model, jaxctc.LagrangeCTC(ex.model, servo), ex.q0, ex.qd0, ts)
    q, qd, t = r.q[-1], r.qd[-1], ts[-1]
    miss = []
    for h in (16e-3, 8e-3, 4e-3, 2e-3):
        ctrl = jaxctc.DiscretizationCTC(ex.model, servo, kp=KP, kd=KD, rtol=None)
        out = ctrl.step(ctrl.init(q, qd, t), q, qd, t, h)
        assert int(out.status) == 0
        sim = jaxctc.simulate(ex.model, q, qd, jnp.stack([t, t + h]), jnp.stack([out.u, out.u]), substeps=32)
        miss.append(float(jnp.abs(servo(sim.q[1], t + h) - ctrl.target_error(q, qd, t, h))[0]))
    ratio = np.asarray(miss[:-1]) / np.asarray(miss[1:])
    print("one sample: |sigma(plant) - e1| per h", miss, "ratios", ratio)
    assert np.all(ratio > 6.5)  # h^3: 8


def test_cartpole_collocated_input_error_falls_with_dt(cartpole):
    """Cart-pole, collocated task (cart position, relative degree 2), exact plant: the input of
    DiscretizationCTC against two independent references, each on the grid of the run: the
    derivative-array inverse dynamics along the task (`DerivativeArray()`, section 4D: the input
    that realises sigma = 0 exactly) and LagrangeCTC (same gains, K_alpha = K_D, K_beta = K_P) on
    the same closed loop.  Relative to the peak input, both differences fall at least first order
    over dt = 16 -> 2 ms (measured: 2.9 % -> 0.35 % and 1.3 % -> 0.15 %; the u[k] held over
    [t_k, t_k + h) is half a sample ahead of u(t_k), so first order is what a held input can do);
    the old prediction's error was 5.8 % / 6.0 % at every dt.  Every sample SUCCESS with the
    default accuracy monitor."""
    ex, servo = cartpole, cartpole.tasks["collocated"]
    err_id, err_l = [], []
    dts = (16e-3, 8e-3, 4e-3, 2e-3)
    for dt in dts:
        ts = _grid(ex.t_final, dt)
        d = jaxctc.closed_loop(ex.model, jaxctc.DiscretizationCTC(ex.model, servo, kp=KP, kd=KD), ex.q0, ex.qd0, ts,
                               substeps=2)
        lag = jaxctc.closed_loop(ex.model, jaxctc.LagrangeCTC(ex.model, servo, k_alpha=KD, k_beta=KP), ex.q0, ex.qd0,
                                 ts, substeps=2)
        ida = jaxctc.inverse_dynamics(ex.model, servo, ts, ex.q0, ex.qd0, method=jaxctc.DerivativeArray())
        assert np.all(np.asarray(d.status) == 0)
        peak = float(jnp.max(jnp.abs(ida.u)))
        err_id.append(float(jnp.max(jnp.abs(d.u - ida.u))) / peak)
        err_l.append(float(jnp.max(jnp.abs(d.u - lag.u))) / peak)
    print("cart-pole collocated, relative input error per dt: vs inverse dynamics", dict(zip(dts, err_id)),
          "vs LagrangeCTC", dict(zip(dts, err_l)))
    for err in (err_id, err_l):
        order = np.log2(np.asarray(err[:-1]) / np.asarray(err[1:]))
        assert np.all(order > 0.9), order
        assert err[-1] < err[0] / 7  # 16 -> 2 ms: at least first order overall
    assert err_id[-1] < 0.01 and err_l[-1] < 0.005  # was 5.7 % and 6.0 % at 2 ms
