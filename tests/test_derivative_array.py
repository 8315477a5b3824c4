"""Derivative arrays (docs/theory.md, section 4D): Taylor machinery, relative degree, exact
inverse dynamics independent of the step, DerivativeArrayCTC, implicit derivatives, batching.

Expected values come from independent derivations, named in each test: closed-form flat inputs
(trolley crane: `extras["exact_inputs"]`; the mass chain of `models_for_tests.mass_chain`: by
hand, evaluated with numpy polynomials), the acceleration-level methods (`LagrangeCTC`,
`inverse_dynamics(method=Multipliers())`) and central finite differences.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.experimental import jet

import jaxctc
from jaxctc import models
from jaxctc._method.derivative_array import (
    DerivativeArrayCTC,
    _Opts,
    _solve,
    derivative_array_inverse_dynamics,
    relative_degree,
)
from jaxctc._numerics.arrays import _Layout, _array_residual, _cold_guess
from jaxctc._structure import task_structure
from jaxctc._status import Status
from jaxctc._numerics.taylor import taylor_derivatives, taylor_shift, time_series

from models_for_tests import mass_chain

MODELS = ("crane", "trolley_crane", "cartpole", "planar_arm", "fivebar")
H_LIST = (16e-3, 8e-3, 4e-3, 2e-3, 1e-3, 0.5e-3, 0.25e-3)
N_WIN = 81  # grid points per step size (one compile for all step sizes)


# ------------------------------------------------------------------------------------------------
# Taylor machinery


def test_jet_uses_derivative_coefficients():
    """jet's series are derivatives x'(0), x''(0), ...: exp along x(s) = s has all derivatives 1,
    x^3 has third derivative 6 (analytic)."""
    y, ys = jet.jet(jnp.exp, (0.0,), ((1.0, 0.0, 0.0),))
    np.testing.assert_allclose([y] + list(ys), [1.0, 1.0, 1.0, 1.0], rtol=1e-14)
    _, ys = taylor_derivatives(lambda x: x**3, (jnp.asarray(0.0),), ((1.0, 0.0, 0.0, 0.0),))
    np.testing.assert_allclose(ys, [0.0, 0.0, 6.0, 0.0], atol=1e-15)
    # the shift of a cubic's derivatives is exact (Taylor's formula)
    c = np.array([0.3, -1.2, 0.7, 2.0])
    P = np.polynomial.Polynomial(c)
    X = jnp.asarray([P.deriv(k)(0.4) if k else P(0.4) for k in range(4)])
    want = [P.deriv(k)(0.65) if k else P(0.65) for k in range(4)]
    np.testing.assert_allclose(taylor_shift(X, 0.25), want, rtol=1e-14)


@pytest.fixture(scope="module")
def examples():
    """The shipped models, built once (the trolley crane with a 1 s move: fast tests)."""
    out = {name: models.get(name) for name in MODELS if name != "trolley_crane"}
    out["trolley_crane"] = models.get("trolley_crane", T=1.0, t_final=1.2)
    return out


@pytest.fixture(scope="module")
def trolley(examples):
    return examples["trolley_crane"]


@pytest.fixture(scope="module")
def chain():
    return mass_chain()


@pytest.mark.parametrize("name", MODELS)
def test_jet_and_nested_jvp_agree(name, examples):
    """One Taylor pass (jet) and three nested JVPs give the same derivatives of phi, sigma, C,
    M q'' and H u along a random path (forces by grad of a potential, norms, atan2)."""
    ex = examples[name]
    m, servo = ex.model, ex.servo
    rng = np.random.default_rng(0)
    n, K = ex.q0.shape[0], 3
    q = ex.q0 + 0.01 * rng.standard_normal(n)
    Q = [jnp.asarray(rng.standard_normal(n)) for _ in range(K + 1)]
    u = jnp.asarray(rng.standard_normal(ex.dims.l))
    t = jnp.asarray(0.7)
    fns = [
        (lambda q, t: m.phi(q, t), (q, t), (Q[1:], time_series(t, K))),
        (lambda q, t: servo(q, t), (q, t), (Q[1:], time_series(t, K))),
        (lambda q, qd, t: m.C(q, qd, t), (q, Q[0], t), (Q[1:], Q[1:], time_series(t, K))),
        (lambda q, a: m.M(q) @ a + m.H(q) @ u, (q, Q[0]), (Q[1:], Q[1:])),
    ]

    @jax.jit
    def both():
        out = []
        for f, p, s in fns:
            a = taylor_derivatives(f, p, s, mode="jet")[1]
            b = taylor_derivatives(f, p, s, mode="jvp")[1]
            out.append((jnp.stack(a), jnp.stack(b)))
        return out

    for a, b in both():
        scale = float(np.max(np.abs(a))) + 1e-300
        assert float(np.max(np.abs(a - b))) <= 1e-12 * scale


# ------------------------------------------------------------------------------------------------
# Relative degree and task structure


def test_relative_degree_trolley(trolley):
    """Trolley crane at rest with the cable vertical (hand derivation): the tension T acts on the
    load directly (z_p'' = T cos/m_p - g: order 2); x_p'' = T sin/m_p vanishes with sin = 0 and
    x_p''' with the rates, so the force F reaches x_p at order 4, through x_t''.  Decoupling
    matrix [dx_p''''/du; dz_p''/du] nonsingular: regular (4, 2), sum 6 = 2 (n - m): flat."""
    ex = trolley
    st = task_structure(ex.model, ex.servo, ex.q0, ex.qd0, 0.0)
    assert st.relative_degree == (4, 2) and st.regular
    assert st.order == 4 and st.internal_dimension == 0 and st.realisation == "mixed"
    assert "relative degrees (4, 2)" in str(st)


def test_task_structure_crane(examples):
    """Crane of Fig. 3.1, task (3.16): all outputs see the cable tensions at acceleration level
    (sigma_q N H nonsingular, test_models), so r = (2, 2, 2, 2), orthogonal, internal dimension
    2 (n - m) - sum r_i = 10 - 8 = 2 (the connector's horizontal swing x2)."""
    ex = examples["crane"]
    st = task_structure(ex.model, ex.servo, ex.q0, ex.qd0, 0.0)
    assert st.relative_degree == (2, 2, 2, 2) and st.regular
    assert (st.order, st.internal_dimension, st.realisation) == (2, 2, "orthogonal")


def test_relative_degree_cartpole_and_chain(examples, chain):
    """Cart-pole (m_bar = 0): the cart is actuated (collocated r = 2); the tip of a massless rod,
    hanging vertically at rest, sees F first in its 4th derivative (x_tip'' = T sin(theta)/m
    with sin(theta) = 0).  Mass chain: x1'' ~ x2, x2'' ~ x3, x3'' ~ u: r = 6."""
    ex = examples["cartpole"]
    assert relative_degree(ex.model, ex.tasks["collocated"], ex.q0, ex.qd0, 0.0).tolist() == [2]
    assert relative_degree(ex.model, ex.tasks["noncollocated"], ex.q0, ex.qd0, 0.0).tolist() == [4]
    model, servo, exact = chain
    x = exact(1.5)
    assert relative_degree(model, servo, x["q"], x["qd"], 1.5).tolist() == [6]


def test_task_structure_names_unreachable_output():
    """A servo-constraint on a coordinate no input reaches raises ValueError naming it."""
    model, _, _ = mass_chain()
    servo = jaxctc.ServoConstraint(lambda q, t, p: jnp.stack([jnp.sin(t)]), None)
    with pytest.raises(ValueError, match=r"servo-constraint\(s\) \[0\]"):
        task_structure(model, servo, jnp.zeros(3), jnp.zeros(3), 0.0, max_order=4)


# ------------------------------------------------------------------------------------------------
# Inverse dynamics independent of h (flat tasks)


def _windows(t_start):
    return np.stack([t_start + h * np.arange(N_WIN) for h in H_LIST])


@pytest.fixture(scope="module")
def trolley_runs(trolley):
    """The trolley inverse dynamics on 7 windows (one per step size, N_WIN points from t = 0.3 s:
    the whole motion for h >= 8 ms) and 3 extra members for the batch tests (targets A, B and a
    NaN start), as one vmapped call."""
    ex = trolley
    exact_sol = jax.jit(jax.vmap(jax.vmap(lambda t, ref: ex.extras["exact_solution"](t, ex.model.params, ref),
                                          (0, None)), (0, 0)))
    ts = np.concatenate([_windows(0.3), np.stack([0.2 + 4e-3 * np.arange(N_WIN)] * 3)])
    ref = {k: np.stack([np.asarray(v)] * ts.shape[0]) for k, v in ex.servo.params.items()}
    ref["target"][-3], ref["target"][-2] = (0.8, -0.5), (1.2, -0.7)
    sol = jax.tree_util.tree_map(np.asarray, exact_sol(ts, ref))
    q0 = sol.q[:, 0].copy()
    q0[-1, 0] = np.nan

    @jax.jit
    def run(ts, ref, q0, qd0):
        def one(ts, ref, q0, qd0):
            return derivative_array_inverse_dynamics(ex.model, ex.servo.replace(params=ref), ts, q0, qd0, order=4,
                                                     integrate=False)[:5]
        return jax.vmap(one)(ts, ref, q0, qd0)

    out = jax.tree_util.tree_map(np.asarray, run(ts, ref, q0, sol.qd[:, 0]))
    # the same batch with other companions (all copies of member 7): members 0 and 7 must not change
    other = np.r_[0, [7] * 6, 7, 7, 7]
    out2 = jax.tree_util.tree_map(np.asarray, run(ts[other], {k: v[other] for k, v in ref.items()}, q0[other],
                                                 sol.qd[other, 0]))
    return dict(ts=ts, exact=sol, out=out, out2=out2)


def test_trolley_inputs_exact_at_every_step(trolley_runs):
    """Trolley crane (flat): input error <= 1e-8 of the peak against the closed-form flat inputs
    (extras["exact_inputs"]) at every h from 16 ms to 0.25 ms, status SUCCESS everywhere."""
    u_ex = trolley_runs["exact"].u
    q, qd, u, lam, st = trolley_runs["out"]
    peak = float(np.max(np.abs(u_ex[0])))
    for i, h in enumerate(H_LIST):
        err = float(np.max(np.abs(u[i] - u_ex[i]))) / peak
        assert err <= 1e-8, (h, err)
        assert np.all(np.asarray(st[i]) == Status.SUCCESS)
    np.testing.assert_allclose(q[:7], trolley_runs["exact"].q[:7], atol=1e-9)


def test_batch_members_independent(trolley_runs):
    """vmap over servo params: a member's result does not depend on its companions (two calls
    with different companions agree bitwise), the two targets differ, and the NaN start is
    NONFINITE without touching the others; each member also matches its closed form."""
    out, out2 = trolley_runs["out"], trolley_runs["out2"]
    u_ex = trolley_runs["exact"].u
    for i in (0, 7):
        np.testing.assert_array_equal(out[2][i], out2[2][i])
    assert float(np.max(np.abs(out[2][7] - out[2][8]))) > 1e-2
    for i in (7, 8):
        assert float(np.max(np.abs(out[2][i] - u_ex[i]))) <= 1e-8 * float(np.max(np.abs(u_ex[i])))
        assert np.all(np.asarray(out[4][i]) == Status.SUCCESS)
    assert np.all(np.asarray(out[4][9]) == Status.NONFINITE)


def test_chain_inputs_exact_at_every_step(chain):
    """Mass chain, relative degree 6, monomial reference with large cancelling coefficients:
    input error <= 1e-8 of the peak against the hand-derived flat input at every h."""
    model, servo, exact = chain
    ts = _windows(1.3)
    ex = exact(np.asarray(ts))
    run = jax.jit(jax.vmap(lambda ts, q0, qd0: derivative_array_inverse_dynamics(
        model, servo, ts, q0, qd0, order=6, integrate=False)[:5]))
    q, qd, u, lam, st = jax.tree_util.tree_map(np.asarray, run(ts, ex["q"][:, 0], ex["qd"][:, 0]))
    peak = float(np.max(np.abs(exact(np.linspace(1.0, 4.0, 301))["u"])))
    for i, h in enumerate(H_LIST):
        err = float(np.max(np.abs(np.asarray(u[i]) - ex["u"][i]))) / peak
        assert err <= 1e-8, (h, err)
        assert np.all(np.asarray(st[i]) == Status.SUCCESS)


# ------------------------------------------------------------------------------------------------
# Internal dynamics: crane of Fig. 3.1


def _acceleration_level_reference(model, servo, ts, q0, qd0, substeps):
    """Inverse dynamics of an orthogonal task by the acceleration-level hyper-matrix (the
    equations of method=Multipliers(): (3.1), (3.27), (3.31), here with exact constraints and a
    LAPACK solve) integrated by RK4 with `substeps` steps per interval: independent of the
    derivative array."""
    n = q0.shape[0]

    def accel(q, qd, t):
        p, s = jaxctc.constraint_levels(model, q, qd, t), jaxctc.servo_levels(servo, q, qd, t)
        m, l = p.jac.shape[0], s.jac.shape[0]
        K = jnp.block([[model.M(q), p.jac.T, -model.H(q)], [p.jac, jnp.zeros((m, m + l))],
                       [s.jac, jnp.zeros((l, m + l))]])
        x = jnp.linalg.solve(K, jnp.concatenate([-model.C(q, qd, t), -p.gamma, -s.gamma]))
        return x[:n], x[n + m:]

    def rk4(c, tt):
        (q, qd), (t, h) = c, tt
        f = lambda q, v, t: (v, accel(q, v, t)[0])  # noqa: E731
        k1 = f(q, qd, t)
        k2 = f(q + h / 2 * k1[0], qd + h / 2 * k1[1], t + h / 2)
        k3 = f(q + h / 2 * k2[0], qd + h / 2 * k2[1], t + h / 2)
        k4 = f(q + h * k3[0], qd + h * k3[1], t + h)
        return (q + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]),
                qd + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])), None

    def step(c, k):
        u = accel(c[0], c[1], ts[k])[1]
        h = (ts[k + 1] - ts[k]) / substeps
        c, _ = jax.lax.scan(rk4, c, (ts[k] + h * jnp.arange(substeps, dtype=float), jnp.full(substeps, h)))
        return c, u

    c, us = jax.lax.scan(step, (q0, qd0), jnp.arange(ts.shape[0] - 1))
    return jnp.concatenate([us, accel(c[0], c[1], ts[-1])[1][None]])


def test_crane_converges_to_acceleration_level_reference(examples):
    """Crane (orthogonal, internal dimension 2): RK4 on the projected state against the
    acceleration-level hyper-matrix on a fine grid (`_acceleration_level_reference`, 8 RK4
    substeps of 0.625 ms); errors at h = 40, 20, 10 ms on [0, 0.6] s fall with observed order
    >= 3.5 (RK4: 4); the equilibrated condition number stays ~15."""
    ex = examples["crane"]
    T, N = 0.6, 61
    hs = (0.04, 0.02, 0.01)
    ref_ts = jnp.linspace(0.0, T, 121)
    u_ref = np.asarray(jax.jit(lambda: _acceleration_level_reference(ex.model, ex.servo, ref_ts, ex.q0, ex.qd0, 8))())
    ts = jnp.asarray(np.stack([h * np.arange(N) for h in hs]))  # same length: coarse grids run past T

    def one(ts):
        out = derivative_array_inverse_dynamics(ex.model, ex.servo, ts, ex.q0, ex.qd0, order=2, integrate=True)
        return out[:5] + ({k: out[5][k] for k in ("cond", "free_state")},)

    q, qd, u, lam, st, stats = jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(one))(ts))
    errs = []
    for i, h in enumerate(hs):
        k = int(round(T / h))
        every = int(round(h / 0.005))
        errs.append(float(np.max(np.abs(u[i, : k + 1] - u_ref[::every]))) / float(np.max(np.abs(u_ref))))
        assert np.all(np.asarray(st[i]) == Status.SUCCESS)
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert errs[-1] < 1e-7 and np.all(orders >= 3.5), (errs, orders)
    assert np.all(np.asarray(stats["free_state"]) == 2)
    assert float(jnp.max(stats["cond"])) < 30.0


# ------------------------------------------------------------------------------------------------
# DerivativeArrayCTC


def test_ctc_equals_lagrange_ctc_on_crane(examples):
    """All r_i = 2 with gains (K_beta, K_alpha): the controller's array is the extended
    hyper-matrix of LagrangeCTC ((3.1), (3.27), (3.31)); inputs agree to round-off at perturbed,
    constraint-consistent states off the task."""
    ex = examples["crane"]
    ka, kb, al, be = 14.0, 49.0, 7.0, 9.0
    lag = jaxctc.LagrangeCTC(ex.model, ex.servo, k_alpha=ka, k_beta=kb, alpha=al, beta=be)
    ctrl = DerivativeArrayCTC(ex.model, ex.servo, gains=[(kb, ka)] * 4, alpha=al, beta=be, relative_degree=(2,) * 4)
    rng = np.random.default_rng(1)
    q_off = np.asarray(ex.q0) + 0.02 * rng.standard_normal((3, 6))
    qd_off = 0.1 * rng.standard_normal((3, 6))
    t = np.array([0.0, 0.3, 0.6])

    @jax.jit
    def both(q, qd, t):
        ps = jaxctc.consistent_initial_conditions(ex.model, q, qd, t, throw=False)
        ul = lag.step((), ps.q, ps.qd, t, 1e-3).u
        out = ctrl.step(ctrl.init(ps.q, ps.qd, t), ps.q, ps.qd, t, 1e-3)
        ud, status = out.u, out.status
        return ul, ud, status, ps.status

    ul, ud, status, ps_status = jax.tree_util.tree_map(np.asarray, jax.vmap(both)(q_off, qd_off, t))
    assert np.all(np.asarray(ps_status) == 0) and np.all(np.asarray(status) == Status.SUCCESS)
    assert float(np.max(np.abs(ud - ul))) <= 1e-9 * float(np.max(np.abs(ul)))


def test_ctc_trolley_closed_loop(trolley):
    """Trolley crane, exact model, r = (4, 2): at 1 ms and 0.2 ms sampling the servo error stays
    at the zero-order-hold level (<= 0.1 m/s x h) and the input within 2 % of the closed-form
    exact input."""
    ex = trolley
    ctrl = DerivativeArrayCTC(ex.model, ex.servo, bandwidth=20.0, relative_degree=(4, 2))
    loop = jax.jit(lambda q0, qd0, ts: jaxctc.closed_loop(ex.model, ctrl, q0, qd0, ts, substeps=2))
    exact = jax.jit(jax.vmap(lambda t: ex.extras["exact_solution"](t, ex.model.params, ex.servo.params)))
    for h, t0 in ((1e-3, 0.0), (2e-4, 0.3)):
        ts = jnp.asarray(t0 + h * np.arange(301))
        e0 = exact(ts[:1])
        roll = jax.tree_util.tree_map(np.asarray, loop(e0.q[0], e0.qd[0], ts))
        u_ex = np.asarray(exact(ts).u)
        assert np.all(np.asarray(roll.status) == Status.SUCCESS)
        assert float(np.max(np.abs(roll.servo_error))) <= 0.1 * h
        assert float(np.max(np.abs(roll.u - u_ex))) <= 0.02 * float(np.max(np.abs(u_ex)))


def test_ctc_cartpole_tip_closed_loop(examples):
    """Cart-pole tip (m_bar = 0, r = 4 at the vertical start): the closed loop tracks the tip
    (servo error <= 1e-4 m) with an input within 5 % of the derivative-array inverse dynamics,
    and SUCCESS at every sample.  Off the vertical the tip's first-appearance relative degree is
    2 with a weak coupling (~ sin^2 theta), so the order-4 equation alone leaves u^(0) traded
    against u^(1), u^(2) (the old controller reported SINGULAR at ~80 % of the samples); the
    zero-order-hold closure (the held input has u^(1..2) = 0 over the sample) determines it.
    (Not compared with an "exact" input: this task's exact inputs are not unique, the internal
    pendulum mode has a frequency ~ sqrt(g / L) / |theta| that is unbounded at the vertical.)"""
    ex = examples["cartpole"]
    servo = ex.tasks["noncollocated"]
    ts = jnp.asarray(1e-3 * np.arange(301))
    ctrl = DerivativeArrayCTC(ex.model, servo, bandwidth=20.0, relative_degree=(4,))
    roll, u = jax.jit(lambda: (
        jaxctc.closed_loop(ex.model, ctrl, ex.q0, ex.qd0, ts, substeps=2, throw=False),
        derivative_array_inverse_dynamics(ex.model, servo, ts, ex.q0, ex.qd0, order=4, integrate=False)[2]))()
    roll, u = jax.tree_util.tree_map(np.asarray, (roll, u))
    assert float(np.max(np.abs(roll.servo_error))) <= 1e-4
    assert float(np.max(np.abs(roll.u - u))) <= 0.05 * float(np.max(np.abs(u)))
    assert np.all(np.asarray(roll.status) == Status.SUCCESS)


# ------------------------------------------------------------------------------------------------
# Implicit derivatives


def test_gradient_of_input_matches_finite_differences(trolley):
    """d u^(0) / d target of one trolley array solve (underdetermined: u's top coefficients are
    free) by forward mode (jax.jvp) and reverse mode (jax.grad), through the implicit
    derivative, against central differences."""
    ex = trolley
    lay = _Layout(4, 1, 2, 4)
    F = _array_residual(lay, "jet")
    t = jnp.asarray(0.45)
    e = jax.jit(ex.extras["exact_solution"])(t, ex.model.params, ex.servo.params)
    z0 = _cold_guess(ex.model, e.q, e.qd, t, lay, "jet")
    opts = _Opts(1e-12, 12, lay.u_cols, lay.state_cols)

    def u0(target):
        servo = ex.servo.replace(params=dict(ex.servo.params, target=target))
        sol = _solve(F, (ex.model, servo, t), z0, opts)
        return lay.split(sol.z)[2][0]

    x = np.asarray(ex.servo.params["target"])
    v = np.array([0.3, -0.7])
    # one compile: value, forward tangent and reverse gradient of u^(0)[0]
    both = jax.jit(lambda x, v: (jax.jvp(u0, (x,), (v,)), jax.grad(lambda x: u0(x)[0])(x)))
    (_, fwd), rev = jax.tree_util.tree_map(np.asarray, both(x, v))
    eps = 1e-5
    f = lambda x: np.asarray(both(x, v)[0][0])  # noqa: E731
    fd = (f(x + eps * v) - f(x - eps * v)) / (2 * eps)
    fd0 = np.stack([(f(x + eps * e_) - f(x - eps * e_))[0] / (2 * eps) for e_ in np.eye(2)])
    np.testing.assert_allclose(fwd, fd, rtol=1e-6, atol=1e-8 * float(np.max(np.abs(fd))))
    np.testing.assert_allclose(rev, fd0, rtol=1e-6, atol=1e-8 * float(np.max(np.abs(fd0))))
