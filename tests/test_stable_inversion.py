"""Stable (non-causal) inversion (`jaxctc.stable_inversion`; docs/theory.md, "Stable inversion").

Expected values come from derivations by hand, never from the code under test:

- a linear two-mass chain (masses m1, m2, spring k, force u on mass 1) with the output "a point
  beyond mass 2", y = x2 + c (x2 - x1), c > 0.  y'' = (1 + c) x2'' - c x1'' contains u / m1: relative
  degree 2.  With y = y_d(t): x1 = ((1 + c) z - y_d) / c for z = x2, and m2 z'' = k (x1 - z) =
  k (z - y_d) / c, i.e. z'' = a^2 (z - y_d), a = sqrt(k / (c m2)): the zero dynamics are the saddle
  +-a.  With w = z - y_d, w'' = a^2 w - y_d'', whose bounded solution (the two-sided Green's
  function of the saddle, y_d'' of compact support) is w(t) = (1/(2a)) int e^(-a|t-s|) y_d''(s) ds;
  then z'' = a^2 w, x1'' = ((1 + c) a^2 w - y_d'') / c and u = m1 x1'' + k (x1 - z) =
  m1 ((1 + c) a^2 w - y_d'') / c + k w / c.  The integral is evaluated by adaptive quadrature
  (scipy.integrate.quad, the kink at s = t given as a break point) on the nodes;
- the cart-pole tip with a massive rod: its zero dynamics are the saddle +-sqrt(6 S g / (m_bar L^2))
  (the model's docstring); the exact inverse is not known in closed form, so the test checks the
  servo residual, boundedness and the convergence rate of the input in h;
- the same chain with a damper c_d and the collocated output x1: zero dynamics m2 x2'' + c_d x2' +
  k x2 = 0, stable, so the bounded inverse is the causal one, which `inverse_dynamics` with
  `DerivativeArray()` computes (exactly at the nodes up to its RK4 integration of the internal
  dynamics, O(h^4)); the difference must fall like h^2, the collocation's order.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxctc
from jaxctc import models

quad = pytest.importorskip("scipy.integrate").quad

M1, M2, K, C, A = 1.0, 1.0, 64.0, 1.0, 1.0
ALPHA = np.sqrt(K / (C * M2))  # the saddle's rate, 8 1/s
MOVE = 1.0  # duration of the move, s
S7 = np.polynomial.Polynomial([0, 0, 0, 0, 35, -84, 70, -20])  # C^3 rest-to-rest smoothstep


def _yd_np(t, d=0):
    tau = np.clip(np.asarray(t) / MOVE, 0.0, 1.0)
    return A * (S7.deriv(d)(tau) if d else S7(tau)) / MOVE**d * ((tau > 0) & (tau < 1) if d else 1.0)


def _yd(t, p):
    tau = jnp.clip(t / MOVE, 0.0, 1.0)
    return p["A"] * (35 * tau**4 - 84 * tau**5 + 70 * tau**6 - 20 * tau**7)


def _spring(q, qd, t, p):
    return p["k"] * jnp.array([q[0] - q[1], q[1] - q[0]]) + p.get("c", 0.0) * jnp.array([qd[0] - qd[1], qd[1] - qd[0]])


def _chain(params):
    return jaxctc.Model(mass=jnp.diag(jnp.array([M1, M2])), forces=_spring, inputs=jnp.array([[1.0], [0.0]]),
                        params=params)


def _beyond(q, t, p):
    return jnp.atleast_1d((1 + C) * q[1] - C * q[0] - _yd(t, p))


def _collocated(q, t, p):
    return jnp.atleast_1d(q[0] - _yd(t, p))


CHAIN = _chain({"k": K})
BEYOND = jaxctc.ServoConstraint(_beyond, {"A": A})
Q0 = jnp.zeros(2)


def _grid(h, T):
    return jnp.asarray(np.arange(int(round(T / h)) + 1) * h)


def _exact_input(t):
    """u of the bounded inverse of the module docstring, by quadrature."""
    f = lambda s: _yd_np(s, 2)
    w = np.array([quad(lambda s: np.exp(-ALPHA * abs(x - s)) * f(s), 0.0, MOVE, points=[min(max(x, 0.0), MOVE)],
                       limit=200, epsabs=1e-13, epsrel=1e-12)[0] for x in t]) / (2 * ALPHA)
    return M1 * ((1 + C) * ALPHA**2 * w - _yd_np(t, 2)) / C + K * w / C


@pytest.fixture(scope="module")
def chain_structure():
    return jaxctc.task_structure(CHAIN, BEYOND, Q0, Q0, 0.0)


@pytest.fixture(scope="module")
def chain_runs(chain_structure):
    out = {}
    for h in (8e-3, 4e-3, 2e-3):
        r = jaxctc.stable_inversion(CHAIN, BEYOND, _grid(h, MOVE), Q0, Q0, preview=1.0, structure=chain_structure)
        out[h] = (r, _exact_input(np.asarray(r.t)))
    return out


def test_chain_is_a_saddle(chain_structure):
    """task_structure finds the hand-derived saddle +-sqrt(k / (c m2)) = +-8 1/s."""
    ev = np.sort(chain_structure.zero_dynamics_eigenvalues.real)
    np.testing.assert_allclose(ev, [-ALPHA, ALPHA], rtol=1e-8)
    assert chain_structure.phase == "non-minimum"


def test_chain_matches_the_two_sided_convolution_at_order_two(chain_runs):
    """The input equals the Green's-function inverse with an error falling like h^2 (ratio ~4 per
    halving) and below 1e-4 of the peak at h = 2 ms; the input acts before the output moves."""
    errs = {}
    for h, (r, ue) in chain_runs.items():
        assert np.all(np.asarray(r.status) == jaxctc.Status.SUCCESS)
        assert float(r.t[0]) == pytest.approx(-1.0) and float(r.t[-1]) == pytest.approx(MOVE + 1.0)
        errs[h] = float(np.max(np.abs(np.asarray(r.u[:, 0]) - ue)) / np.max(np.abs(ue)))
        assert float(np.max(np.abs(r.servo_error))) < 1e-12  # imposed at the nodes
    rates = [errs[8e-3] / errs[4e-3], errs[4e-3] / errs[2e-3]]
    assert all(3.5 < x < 4.5 for x in rates), (errs, rates)
    assert errs[2e-3] < 1e-4, errs
    r, ue = chain_runs[2e-3]
    before = np.asarray(r.t) < -0.05
    assert np.max(np.abs(np.asarray(r.u[before, 0]))) > 0.1 * np.max(np.abs(ue))  # moves before ts[0]
    # at rest at both ends of the extended grid (up to exp(-a T_pre) = exp(-8))
    assert np.max(np.abs(np.asarray(r.qd)[[0, -1]])) < 1e-2 and abs(float(r.u[-1, 0])) < 1e-2


def test_short_preview_warns_with_the_eigenvalue_and_the_needed_preview(chain_structure):
    """exp(-8 * 0.2) = 0.2 > 1e-3: warned, naming lambda = 8 and ln(1e3) / 8 = 0.863 s."""
    with pytest.warns(UserWarning, match=r"eigenvalue 8 1/s.*at least 0\.863 s"):
        jaxctc.stable_inversion(CHAIN, BEYOND, _grid(8e-3, MOVE), Q0, Q0, preview=(0.2, 1.0),
                                structure=chain_structure, throw=False)


def test_gradient_through_the_solution_matches_central_differences(chain_structure):
    """d/dk of int u^2 dt by the implicit function theorem (custom_root with the banded solve) against
    a central difference of step 1e-3 (truncation ~1e-6 relative)."""
    ts = _grid(8e-3, MOVE)

    def loss(k):
        r = jaxctc.stable_inversion(_chain({"k": k}), BEYOND, ts, Q0, Q0, preview=1.0, structure=chain_structure,
                                    throw=False)
        return jnp.sum(r.u**2) * 8e-3

    g = float(jax.grad(loss)(K))
    fd = float((loss(K + 1e-3) - loss(K - 1e-3)) / 2e-3)
    assert g == pytest.approx(fd, rel=1e-5)


def test_vmap_over_two_amplitudes(chain_structure):
    """The chain is linear: the inputs scale with the amplitude (u(2.5 A) = 2.5 u(A))."""
    ts = _grid(8e-3, MOVE)
    U = jax.vmap(lambda a: jaxctc.stable_inversion(CHAIN, BEYOND.replace(params={"A": a}), ts, Q0, Q0, preview=1.0,
                                                   structure=chain_structure).u)(jnp.array([1.0, 2.5]))
    assert float(jnp.max(jnp.abs(U[1] - 2.5 * U[0]))) < 1e-7 * float(jnp.max(jnp.abs(U[1])))
    # under a jax.jit of the caller (the grid closed over) the same result; without structure= a
    # traced call asks for it
    jitted = jax.jit(lambda a: jaxctc.stable_inversion(CHAIN, BEYOND.replace(params={"A": a}), ts, Q0, Q0,
                                                       preview=1.0, structure=chain_structure).u)
    assert float(jnp.max(jnp.abs(jitted(1.0) - U[0]))) < 1e-9 * float(jnp.max(jnp.abs(U[0])))
    with pytest.raises(ValueError, match="structure=jaxctc.task_structure"):
        jax.jit(lambda a: jaxctc.stable_inversion(CHAIN, BEYOND.replace(params={"A": a}), ts, Q0, Q0).u)(1.0)


def test_minimum_phase_task_reproduces_the_causal_inverse():
    """Damped chain, collocated output: the difference to DerivativeArray falls like h^2."""
    model = _chain({"k": K, "c": 4.0})
    servo = jaxctc.ServoConstraint(_collocated, {"A": A})
    diffs = []
    for h in (8e-3, 4e-3):
        ts = _grid(h, 2.0)
        r = jaxctc.stable_inversion(model, servo, ts, Q0, Q0, preview=0.0)
        rc = jaxctc.inverse_dynamics(model, servo, ts, Q0, Q0, method=jaxctc.DerivativeArray())
        diffs.append(float(jnp.max(jnp.abs(r.u - rc.u)) / jnp.max(jnp.abs(rc.u))))
    assert diffs[0] < 3e-3 and 3.5 < diffs[0] / diffs[1] < 4.5, diffs


@pytest.fixture(scope="module")
def massive_cartpole():
    return models.get("cartpole", m_bar=0.2)


def test_cartpole_tip_with_a_massive_rod(massive_cartpole):
    """SUCCESS, servo residual at round-off (imposed at the nodes), bounded input, order-2 convergence
    of the input at t = 0.5 s (differences between h = 20, 10, 5 ms in ratio ~4); the causal
    derivative-array inverse blows up on the same grid (NONFINITE or |u| > 1e6)."""
    ex = massive_cartpole
    servo = ex.tasks["noncollocated"]
    st = jaxctc.task_structure(ex.model, servo, ex.q0, ex.qd0, 0.0)
    assert st.phase == "non-minimum"
    vals = []
    for h in (0.02, 0.01, 0.005):
        ts = _grid(h, ex.t_final)
        r = jaxctc.stable_inversion(ex.model, servo, ts, ex.q0, ex.qd0, preview=1.0, structure=st)
        assert np.all(np.asarray(r.status) == jaxctc.Status.SUCCESS)
        assert float(jnp.max(jnp.abs(r.servo_error))) < 1e-12
        assert float(jnp.max(jnp.abs(r.constraint_error))) < 1e-12
        assert float(jnp.max(jnp.abs(r.u))) < 2.0
        vals.append(float(r.u[int(np.argmin(np.abs(np.asarray(r.t) - 0.5))), 0]))
    d1, d2 = vals[1] - vals[0], vals[2] - vals[1]
    assert 3.5 < d1 / d2 < 4.5, vals
    # the nonlinear problem needs more than two Newton iterations: NOT_CONVERGED, and with throw a SolverError
    few = dict(preview=1.0, structure=st, max_iter=2)
    r2 = jaxctc.stable_inversion(ex.model, servo, ts, ex.q0, ex.qd0, throw=False, **few)
    assert np.all(np.asarray(r2.status) == jaxctc.Status.NOT_CONVERGED)
    with pytest.raises(jaxctc.SolverError, match="NOT_CONVERGED"):
        jaxctc.stable_inversion(ex.model, servo, ts, ex.q0, ex.qd0, **few)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", jaxctc.NonMinimumPhaseWarning)
        rc = jaxctc.inverse_dynamics(ex.model, servo, ts, ex.q0, ex.qd0, method=jaxctc.DerivativeArray(), throw=False)
    u = np.asarray(rc.u)
    assert np.any(np.asarray(rc.status) == jaxctc.Status.NONFINITE) or np.nanmax(np.abs(u)) > 1e6


def test_automatic_choice_points_to_stable_inversion(massive_cartpole):
    """inverse_dynamics without method= refuses the non-minimum-phase task and names jaxctc.stable_inversion."""
    ex = massive_cartpole
    with pytest.raises(ValueError, match=r"non-minimum phase.*jaxctc\.stable_inversion\("):
        jaxctc.inverse_dynamics(ex.model, ex.tasks["noncollocated"], jnp.linspace(0.0, 0.1, 5), ex.q0, ex.qd0)


def test_feedforward_ctc_follows_the_reference_and_its_feedback_helps(massive_cartpole):
    """FeedforwardCTC in closed_loop on the extended grid, from the reference's start.  Exact model:
    the servo error stays at the sampling level (< 1e-3 m).  A plant with a 10 % heavier tip: the LQR
    feedback keeps the error after the move (t > 3.5 s) below a third of the pure feedforward's
    (gains = 0), whose undamped pendulum swing goes on."""
    ex = massive_cartpole
    servo = ex.tasks["noncollocated"]
    r = jaxctc.stable_inversion(ex.model, servo, _grid(0.01, ex.t_final), ex.q0, ex.qd0, preview=1.0)
    ctrl = jaxctc.FeedforwardCTC(ex.model, servo, r)
    assert ctrl.gains.shape == (1, 8)
    plant = models.get("cartpole", m_bar=0.2, m_tip=0.33).model
    tail = np.asarray(r.t) > 3.5
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", jaxctc.NonMinimumPhaseWarning)
        exact = jaxctc.closed_loop(ex.model, ctrl, r.q[0], r.qd[0], r.t, substeps=2)
        fb = jaxctc.closed_loop(plant, ctrl, r.q[0], r.qd[0], r.t, substeps=2)
        ff = jaxctc.closed_loop(plant, jaxctc.FeedforwardCTC(ex.model, servo, r, gains=jnp.zeros((1, 8))),
                                r.q[0], r.qd[0], r.t, substeps=2)
    assert float(jnp.max(jnp.abs(exact.servo_error))) < 1e-3
    e_fb, e_ff = (float(np.max(np.abs(np.asarray(x.servo_error))[tail])) for x in (fb, ff))
    assert e_fb < e_ff / 3, (e_fb, e_ff)


# --- a flat task of relative degree 4: the two-car chain of docs/calibration.py (`two_cars`) ---
# m1 x1'' = k (x2 - x1 - d), m2 x2'' = F - k (x2 - x1 - d), output x1 = p: x2 = p + d + m1 p'' / k and
# F = (m1 + m2) p'' + m1 m2 p'''' / k (flatness, by hand); p a C^5 rest-to-rest move (the degree-11
# smoothstep, the integral of tau^5 (1 - tau)^5 normalised), so that p'''' is continuous.
CAR_K, CAR_D, CAR_A, CAR_T = 100.0, 0.5, 0.1, 0.5
_S11 = (np.polynomial.Polynomial([0, 0, 0, 0, 0, 1]) * np.polynomial.Polynomial([1, -1]) ** 5).integ()
_S11 = _S11 / _S11(1.0)


def _car_move(t, p):
    tau = jnp.clip(t / CAR_T, 0.0, 1.0)
    return p["A"] * sum(float(c) * tau**i for i, c in enumerate(_S11.coef))


def _car_forces(q, qd, t, p):
    f = p["k"] * (q[1] - q[0] - p["d"])
    return -jnp.stack([f, -f])


def _car_flat_input(t):
    tau = np.clip(t / CAR_T, 0.0, 1.0)
    d = lambda j: CAR_A * _S11.deriv(j)(tau) / CAR_T**j
    return 2.0 * d(2) + d(4) / CAR_K


def test_flat_two_car_chain_of_relative_degree_4_matches_flatness_and_derivative_array():
    """No zero dynamics (flat): with preview 0 the stable inverse is the causal one.  Its input agrees
    with the flatness input and with DerivativeArray to the collocation's order 2 (error ratio ~4 per
    halving of h; measured 3.7 and 3.8), and x2 with the flat p + d + p'' / k."""
    model = jaxctc.Model(mass=jnp.eye(2), forces=_car_forces, inputs=jnp.array([[0.0], [1.0]]),
                         params={"k": CAR_K, "d": CAR_D})
    servo = jaxctc.ServoConstraint(lambda q, t, p: jnp.atleast_1d(q[0] - _car_move(t, p)), {"A": CAR_A})
    q0, qd0 = jnp.array([0.0, CAR_D]), jnp.zeros(2)
    st = jaxctc.task_structure(model, servo, q0, qd0, 0.0)
    assert st.relative_degree == (4,) and st.phase != "non-minimum"
    errs, errs_da = [], []
    for h in (0.01, 0.005, 0.0025):
        ts = _grid(h, 1.0)
        r = jaxctc.stable_inversion(model, servo, ts, q0, qd0, preview=0.0, structure=st)
        rc = jaxctc.inverse_dynamics(model, servo, ts, q0, qd0, method=jaxctc.DerivativeArray())
        t = np.asarray(ts)
        ue = _car_flat_input(t)
        peak = np.max(np.abs(ue))
        assert np.max(np.abs(np.asarray(rc.u[:, 0]) - ue)) < 1e-8 * peak  # the reference itself is exact
        errs.append(float(np.max(np.abs(np.asarray(r.u[:, 0]) - ue)) / peak))
        errs_da.append(float(np.max(np.abs(np.asarray(r.u - rc.u))) / peak))
        x2 = CAR_D + CAR_A * _S11(np.clip(t / CAR_T, 0, 1)) + CAR_A * _S11.deriv(2)(np.clip(t / CAR_T, 0, 1)) / CAR_T**2 / CAR_K
        assert np.max(np.abs(np.asarray(r.q[:, 1]) - x2)) < 2e-3 * CAR_A
    rates = [errs[0] / errs[1], errs[1] / errs[2]]
    assert all(3.3 < x < 4.5 for x in rates), (errs, rates)
    assert errs[-1] < 3e-3 and np.allclose(errs, errs_da, rtol=1e-6), (errs, errs_da)


def test_closed_loop_with_5_percent_mass_mismatch_tracks_where_causal_controllers_diverge(massive_cartpole):
    """Plant: the pendulum (bar mass, its inertia, tip mass) 5 % heavier than the controller's model.
    The causal controllers on the tip task (LagrangeCTC, the one `jaxctc.auto_controller` would
    pick for relative degree 2 with an orthogonal realisation, and DerivativeArrayCTC) integrate
    the unstable zero dynamics (+15.3 1/s) and blow up within 0.5 s: DIVERGED / NONFINITE, |u| >
    1e6 (measured ~1e150).  FeedforwardCTC (the stable inverse of the nominal model plus LQR)
    stays SUCCESS with |sigma| < 1 cm everywhere (2 % of the 0.5 m move; measured 4.5 mm) and
    < 5 mm after the move (measured 1.9 mm), at most 0.6 of the pure feedforward's error (gains
    = 0; measured 9.5 mm): a 5 % error in the pendulum's inertia gives a feedforward error of the
    order of 5 % of the pendulum's share of the input, which the feedback halves."""
    ex = massive_cartpole
    servo = ex.tasks["noncollocated"]
    p = dict(ex.model.params)
    plant = ex.model.replace(params={**p, **{k: 1.05 * p[k] for k in ("m_tip", "m_pendulum", "J_pendulum")}})
    ts = _grid(0.01, ex.t_final)
    r = jaxctc.stable_inversion(ex.model, servo, ts, ex.q0, ex.qd0, preview=1.0)
    t = np.asarray(r.t)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", jaxctc.NonMinimumPhaseWarning)
        for causal in (jaxctc.LagrangeCTC(ex.model, servo), jaxctc.DerivativeArrayCTC(ex.model, servo)):
            c = jaxctc.closed_loop(plant, causal, ex.q0, ex.qd0, ts, substeps=2, throw=False)
            st, u = np.asarray(c.status), np.asarray(c.u)
            assert np.any((st == jaxctc.Status.DIVERGED) | (st == jaxctc.Status.NONFINITE)), type(causal).__name__
            assert np.max(np.abs(u[np.isfinite(u)])) > 1e6, type(causal).__name__
        fb = jaxctc.closed_loop(plant, jaxctc.FeedforwardCTC(ex.model, servo, r), r.q[0], r.qd[0], r.t, substeps=2)
        ff = jaxctc.closed_loop(plant, jaxctc.FeedforwardCTC(ex.model, servo, r, gains=jnp.zeros((1, 8))),
                                r.q[0], r.qd[0], r.t, substeps=2)
    assert np.all(np.asarray(fb.status) == jaxctc.Status.SUCCESS)
    e = np.abs(np.asarray(fb.servo_error[:, 0]))
    assert e.max() < 0.01 and e[t > ex.t_final].max() < 5e-3, (e.max(), e[t > ex.t_final].max())
    assert e.max() < 0.6 * float(np.max(np.abs(np.asarray(ff.servo_error)))), e.max()
    assert float(np.max(np.abs(np.asarray(fb.u)))) < 2.0


def test_10000_node_grid_compiles_without_a_dense_jacobian(massive_cartpole):
    """XLA's memory analysis of the compiled solve on a 10 000-node extended grid (the cart-pole tip,
    p = 2 n + m + l = 11 unknowns per node): one dense (N p)^2 float64 Jacobian would take
    (1.1e5)^2 * 8 B = 96.8 GB; the banded solve's scratch must stay below 1 % of that and within
    O(N p^2) (64 * N p^2 * 8 B = 620 MB; measured 251 MB, 0.26 % of the dense size).  Compile only
    (no run: 0.7 s on two CPU cores, bench/ times it)."""
    ex = massive_cartpole
    servo = ex.tasks["noncollocated"]
    st = jaxctc.task_structure(ex.model, servo, ex.q0, ex.qd0, 0.0)
    N, n_task = 10_000, 6000
    h = ex.t_final / (n_task - 1)
    ts = jnp.asarray(np.arange(n_task) * h)
    pre = (N - n_task) / 2 * h

    def solve(params):
        return jaxctc.stable_inversion(ex.model, servo.replace(params=params), ts, ex.q0, ex.qd0, preview=pre,
                                       structure=st, throw=False).u

    compiled = jax.jit(solve).lower(servo.params).compile()
    assert compiled.out_info.shape == (N, 1)
    temp = compiled.memory_analysis().temp_size_in_bytes
    p = 2 * 4 + 2 + 1
    dense = (N * p) ** 2 * 8
    assert 0 < temp < 0.01 * dense and temp < 64 * N * p**2 * 8, (temp, dense)
