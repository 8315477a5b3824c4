"""Issue 8: bad input, ill-posed problems, long horizons, property-based tests, reproducibility."""

import functools

import re

import jax
import jax.numpy as jnp
from jax.extend.core import jaxprs_in_params
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxctc
from jaxctc import models
from jaxctc.models.planar_arm import inverse_kinematics


@pytest.fixture(scope="module")
def arm():
    return models.get("planar_arm")


@pytest.fixture(scope="module")
def crane():
    return models.get("crane")


# --- bad input ---------------------------------------------------------------------------------


def test_callable_output_dtype_named():
    m = jaxctc.Model(jnp.eye(2), lambda q, qd, t, p: jnp.zeros(2, jnp.int32), jnp.eye(2))
    with pytest.raises(TypeError, match=r"'forces'.*floating-point array, got dtype int32 \(shape \(2,\)\)"):
        m.dims(jnp.zeros(2))


def test_inputs_callable_wrong_rows():
    m = jaxctc.Model(jnp.eye(2), lambda q, qd, t, p: jnp.zeros(2), lambda q, p: jnp.ones((3, 1)))
    with pytest.raises(ValueError, match=r"'inputs' must be \(2, l\).*got shape \(3, 1\)"):
        m.dims(jnp.zeros(2))


def test_servo_output_not_vector(arm):
    bad = jaxctc.ServoConstraint(lambda q, t, p: jnp.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"inverse_dynamics: argument 'servo' \(fn = .*\) must return a vector of shape "
                                         r"\(\d+,\) \(one servo-constraint per input, l = \d+\), got shape \(2, 2\)"):
        jaxctc.inverse_dynamics(arm.model, bad, jnp.linspace(0, 0.1, 3), arm.q0, arm.qd0)


def test_non_symmetric_and_singular_mass():
    f = lambda q, qd, t, p: jnp.zeros(2)  # noqa: E731
    with pytest.raises(ValueError, match=r"'mass' must be symmetric; M\[0, 1\] = 0.5 but M\[1, 0\] = 0"):
        jaxctc.Model(jnp.array([[1.0, 0.5], [0.0, 1.0]]), f, jnp.eye(2))
    with pytest.raises(ValueError, match="'mass' must be positive definite; its smallest eigenvalue"):
        jaxctc.Model(jnp.diag(jnp.array([1.0, 0.0])), f, jnp.eye(2))
    cm = jaxctc.Model(lambda q, p: jnp.array([[1.0, 2.0], [0.0, 1.0]]), f, jnp.eye(2))
    with pytest.raises(ValueError, match=r"simulate: the mass matrix mass\(q0, params\) must be symmetric"):
        jaxctc.simulate(cm, jnp.zeros(2), jnp.zeros(2), jnp.linspace(0, 1, 3), jnp.zeros(2))


def test_inconsistent_initial_conditions(crane):
    q_bad = crane.q0 + jnp.array([0.0, 0.0, 0.05, 0.0, 0.0, 0.0])  # stretches the payload bar
    ts = jnp.linspace(0, 0.1, 11)
    with pytest.raises(ValueError, match=r"inconsistent initial conditions: max \|phi\(q0, qd0, t0\)\| = 5\.\d+e-02"):
        jaxctc.inverse_dynamics(crane.model, crane.servo, ts, q_bad, crane.qd0)
    with pytest.raises(ValueError, match=r"closed_loop: inconsistent initial conditions.*consistent_initial_conditions"):
        jaxctc.closed_loop(crane.model, jaxctc.LagrangeCTC(crane.model, crane.servo), q_bad, crane.qd0, ts)
    p = jaxctc.consistent_initial_conditions(crane.model, q_bad, crane.qd0)  # consistent, off the task
    with pytest.raises(ValueError, match=r"max \|sigma\(q0, qd0, t0\)\|.*start on the task's reference"):
        jaxctc.inverse_dynamics(crane.model, crane.servo, ts, p.q, p.qd)


def test_time_grid_errors(crane):
    with pytest.raises(ValueError, match=r"'ts' must be strictly increasing; ts\[1\] = 0.2 >= ts\[2\] = 0.1"):
        jaxctc.inverse_dynamics(crane.model, crane.servo, jnp.array([0.0, 0.2, 0.1]), crane.q0, crane.qd0)
    with pytest.raises(ValueError, match="'ts' must be uniform"):  # Discretization's own requirement (named:
        # the default, chosen from the task structure, is Multipliers() for the crane, which takes any grid)
        jaxctc.inverse_dynamics(crane.model, crane.servo, jnp.array([0.0, 0.01, 0.03]), crane.q0, crane.qd0,
                                method=jaxctc.Discretization())


def test_float32_warning(crane):
    ts = jnp.linspace(0, 0.02, 3)
    with pytest.warns(RuntimeWarning, match="float32 data.*float32 gives wrong inputs.*converted to float64"):
        tr = jaxctc.inverse_dynamics(  # 3 samples: too few for the accuracy monitor, hence throw=False
            crane.model, crane.servo, ts, crane.q0.astype(jnp.float32), crane.qd0.astype(jnp.float32), throw=False,
            method=jaxctc.Discretization(),  # its own float32 reason (it was the default; now Multipliers() is)
        )
    assert tr.u.dtype == jnp.float64


# --- ill-posed problems ------------------------------------------------------------------------


def _redundant_pendulum():
    """A point mass on a rod whose length constraint is stated twice: phi_q has rank 1 < m = 2."""
    return jaxctc.Model(
        2.0 * jnp.eye(2),
        lambda q, qd, t, p: jnp.array([0.0, 2.0 * 9.81]),
        jnp.array([[1.0], [0.0]]),
        lambda q, t, p: jnp.array([q @ q - 1.0, 2.0 * (q @ q - 1.0)]),
    )


def test_redundant_constraints_singular():
    """Redundant constraints: eagerly (concrete start) a ValueError naming the rank of phi_q before
    any solve, with throw=False too (as for an inconsistent start; was SINGULAR statuses /
    SolverError); the solvers themselves, reached under a jit of the caller's (the eager check
    skipped), report SINGULAR at the first failing step."""
    model = _redundant_pendulum()
    servo = jaxctc.ServoConstraint(lambda q, t, p: q[:1] - 0.6)
    q0, qd0 = jnp.array([0.6, -0.8]), jnp.zeros(2)
    ts = jnp.linspace(0, 0.05, 6)
    from jaxctc._numerics.taylor import _input_sensitivity

    for method in (jaxctc.Multipliers(), jaxctc.Discretization()):
        for throw in (False, True):
            with pytest.raises(ValueError, match=r"inverse_dynamics: redundant constraints: .* must have full row rank "
                                                 r"m = 2 at q0, got rank 1: constraint row\(s\) 1 depend"):
                jaxctc.inverse_dynamics(model, servo, ts, q0, qd0, method=method, throw=throw)
        built = _input_sensitivity._cache_size()
        prepared = method.prepare(model, servo, ts, q0, qd0)
        # Discretization's two searches (the input's relative degree for its lag, and the task
        # structure of its derivative-array check): the Taylor series of the motion is NaN from its
        # first solve, so each stops at its first truncation (one trace each, not 2, 4, 6, 8)
        assert _input_sensitivity._cache_size() - built == 2 * isinstance(method, jaxctc.Discretization)
        status = jax.jit(lambda q: jaxctc.inverse_dynamics(model, servo, ts, q, qd0, method=prepared,
                                                           throw=False).status)(q0)
        # the first failing step says why (multipliers: at t0 already; discretization: at the
        # first Newton solve), later steps may be NONFINITE after a failed step
        first = int(np.flatnonzero(np.asarray(status))[0])
        assert int(status[first]) == jaxctc.Status.SINGULAR, method
        assert first <= 1


def test_unreachable_target_flagged(arm):
    """A tip target beyond the arm's reach (0.9 m > L1 + L2): Newton fails from the step where the
    reference leaves the workspace; throw names it; no NaN appears without a status."""
    servo = arm.servo.replace(params=dict(arm.servo.params, target=jnp.array([1.2, 0.5])))
    ts = jnp.linspace(0, 2.0, 101)
    tr = jaxctc.inverse_dynamics(arm.model, servo, ts, arm.q0, arm.qd0, method=jaxctc.FullyActuated(), throw=False)
    bad = np.asarray(tr.status) != 0
    assert bad.any() and not bad[:10].any()
    assert np.all(np.asarray(tr.status)[bad] == jaxctc.Status.NOT_CONVERGED)
    nonfinite = ~np.all(np.isfinite(np.asarray(tr.u)), axis=1)
    assert np.all(bad[nonfinite])  # every NaN carries a status
    first = int(np.flatnonzero(bad)[0])
    with pytest.raises(jaxctc.SolverError, match=rf"failed at step {first}: NOT_CONVERGED"):
        jaxctc.inverse_dynamics(arm.model, servo, ts, arm.q0, arm.qd0, method=jaxctc.FullyActuated())


def test_newton_not_converging_reported(crane):
    ts = jnp.linspace(0, 0.05, 6)
    tr = jaxctc.inverse_dynamics(crane.model, crane.servo, ts, crane.q0, crane.qd0,
                                 method=jaxctc.Discretization(max_iter=1, tol=1e-15), throw=False)
    assert np.all(np.asarray(tr.status[1:]) == jaxctc.Status.NOT_CONVERGED)
    # step 0's input is backward Euler's aligned output of the first solve (step 1), so the accuracy
    # monitor gives it that solve's status too
    with pytest.raises(jaxctc.SolverError, match=r"failed at step [01]: NOT_CONVERGED.*max_iter"):
        jaxctc.inverse_dynamics(crane.model, crane.servo, ts, crane.q0, crane.qd0,
                                method=jaxctc.Discretization(max_iter=1, tol=1e-15))


def test_batch_failure_names_task_index(arm):
    """In a vmapped batch, throw reports the task index and the step."""
    targets = jnp.array([[0.3, 0.5], [1.2, 0.5], [0.35, 0.45]])
    ts = jnp.linspace(0, 2.0, 51)

    def one(target):
        servo = arm.servo.replace(params=dict(arm.servo.params, target=target))
        return jaxctc.inverse_dynamics(arm.model, servo, ts, arm.q0, arm.qd0, method=jaxctc.FullyActuated(),
                                       throw=False).status

    status = jax.jit(jax.vmap(one))(targets)
    assert not np.any(np.asarray(status[0])) and not np.any(np.asarray(status[2])) and np.any(np.asarray(status[1]))
    with pytest.raises(jaxctc.SolverError, match=r"failed at task 1, step \d+: NOT_CONVERGED"):
        jaxctc._status.raise_on_failure(status, "batch", axis_names=("task", "step"))


def test_traced_failure_check_is_one_callback_per_batch():
    """throw=True under jit(vmap(...)): the status check is one host callback with the whole
    batch, not one per batch member (JAX unrolls a debug callback under vmap: B callbacks in the
    program, slow to compile for large batches), and the error still names the failing task and
    step.  Counted in the compiled program (the callback custom calls)."""

    def one(code):  # a run whose status has `code` at step 2 (0: success)
        st = jnp.zeros(5, jnp.int32).at[2].set(code)
        jaxctc._status.raise_on_failure(st, "run")
        return st

    codes = jnp.zeros(16, jnp.int32).at[11].set(int(jaxctc.Status.SINGULAR))
    f = jax.jit(jax.vmap(one))
    hlo = f.lower(codes).compile().as_text()
    assert len(re.findall(r'custom_call_target="[a-z_]*python[a-z_]*callback"', hlo)) == 1
    with pytest.raises(jax.errors.JaxRuntimeError, match=r"run failed at task 11, step 2: SINGULAR"):
        f(codes).block_until_ready()
    np.testing.assert_array_equal(f(jnp.zeros(16, jnp.int32)), np.zeros((16, 5)))  # no failure: no error
    nested = jax.jit(jax.vmap(jax.vmap(one)))
    with pytest.raises(jax.errors.JaxRuntimeError, match=r"failed at task axis 0 1, task axis 1 3, step 2: SINGULAR"):
        nested(jnp.zeros((2, 4), jnp.int32).at[1, 3].set(int(jaxctc.Status.SINGULAR))).block_until_ready()


_LAPACK = frozenset("cholesky eig eigh lu qr svd triangular_solve tridiagonal tridiagonal_solve schur "
                    "hessenberg geqrf geqp3 householder_product".split())


def _unordered_batched_lapack(jaxpr) -> list:
    """Pairs of equations of one (sub-)jaxpr, at any depth, that each hold a batched LAPACK call
    (batch > 1) and that no data dependence orders: XLA may run them at the same time."""

    def batched(e):
        return e.primitive.name in _LAPACK and int(np.prod(e.invars[0].aval.shape[:-2])) > 1

    @functools.lru_cache(None)
    def holds(j):
        return any(batched(e) or any(holds(s) for s in jaxprs_in_params(e.params)) for e in j.eqns)

    pairs = []

    def visit(j):
        producer = {v: i for i, e in enumerate(j.eqns) for v in e.outvars}
        before = []  # before[i]: the equations i depends on
        for e in j.eqns:
            dep = set()
            for v in e.invars:
                k = None if hasattr(v, "val") else producer.get(v)
                if k is not None:
                    dep |= {k} | before[k]
            before.append(dep)
        hold = [i for i, e in enumerate(j.eqns) if batched(e) or any(holds(s) for s in jaxprs_in_params(e.params))]
        pairs.extend((j.eqns[a], j.eqns[b]) for n, a in enumerate(hold) for b in hold[n + 1:] if a not in before[b])
        for e in j.eqns:
            for s in jaxprs_in_params(e.params):
                visit(s)

    visit(jaxpr)
    return pairs


def test_batched_lapack_calls_are_ordered(crane):
    """No two batched LAPACK calls of a vmapped derivative-array program can run at once.  jaxlib
    0.10's batched LAPACK kernels split the batch over XLA's CPU thread pool and wait for the parts
    on a thread of that pool; with as many such calls running at once as the pool has threads,
    the program never returns (a DerivativeArrayCTC closed loop of the crane vmapped over 4096
    starts hung on two cores; it runs since the first guess's SVD and the state series' LU are
    ordered).  Checked on the jaxprs: the first guess (the crane's closed loop), the diagnostics'
    two SVDs and the lexicographic step (the trolley crane's inverse dynamics with internal
    dynamics; its closed loop has the same two).  The checker finds the three unordered pairs of
    the code before the change."""
    tc = models.get("trolley_crane")
    ts = jnp.linspace(0.0, 0.1, 11)

    def batch(x):
        return jnp.tile(jnp.asarray(x), (4, 1))

    # the relative degrees DerivativeArrayCTC.for_task finds at the start (fixed: its programs cost time)
    ctrl = jaxctc.DerivativeArrayCTC(crane.model, crane.servo, relative_degree=(2, 2, 2, 2))
    programs = {
        "crane closed loop": jax.make_jaxpr(jax.vmap(lambda q, qd: jaxctc.closed_loop(
            crane.model, ctrl, q, qd, ts, throw=False).u))(batch(crane.q0), batch(crane.qd0)),
        "trolley inverse dynamics": jax.make_jaxpr(jax.vmap(lambda q, qd: jaxctc.inverse_dynamics(
            tc.model, tc.servo, ts, q, qd, method=jaxctc.DerivativeArray(order=4, integrate=True), throw=False).u))(
            batch(tc.q0), batch(tc.qd0)),
    }
    for name, cj in programs.items():
        found = _unordered_batched_lapack(cj.jaxpr)
        where = [[ln for ln in str(e.source_info.traceback).splitlines() if "jaxctc/" in ln][:2] for pair in found for e in pair]
        assert not found, (name, where[:4])
    # the checker itself: two SVDs of one batch, unordered, then ordered by a barrier
    two = jax.make_jaxpr(jax.vmap(lambda a: (jnp.linalg.svd(a)[1], jnp.linalg.svd(a.T)[1])))(jnp.ones((4, 3, 3)))
    assert len(_unordered_batched_lapack(two.jaxpr)) == 1

    def chained(a):
        s = jnp.linalg.svd(a)[1]
        return s, jnp.linalg.svd(jax.lax.optimization_barrier((a.T, s))[0])[1]

    assert _unordered_batched_lapack(jax.make_jaxpr(jax.vmap(chained))(jnp.ones((4, 3, 3))).jaxpr) == []
    one = jax.make_jaxpr(lambda a: (jnp.linalg.svd(a)[1], jnp.linalg.svd(a.T)[1]))(jnp.ones((3, 3)))
    assert _unordered_batched_lapack(one.jaxpr) == []  # unbatched calls run inline: no pair


# --- long horizon ------------------------------------------------------------------------------


def test_long_horizon_crane(crane):
    """10^5 closed-loop steps (dt = 1 ms, 100 s) of the crane with LagrangeCTC at its default gains
    and the plant's default Baumgarte gains: max |phi| < 1e-9 m and, after the 3 s move,
    max |sigma| < 1e-4 over the remaining 96.5 s (measured 6.6e-14 and 1.4e-5)."""
    ctrl = jaxctc.LagrangeCTC(crane.model, crane.servo)
    ts = jnp.arange(100_001.0) * 1e-3
    q0 = jaxctc.consistent_initial_conditions(crane.model, crane.q0 + jnp.array([0.01, 0, 0, 0, 0, 0]), crane.qd0)
    r = jax.jit(lambda: jaxctc.closed_loop(crane.model, ctrl, q0.q, q0.qd, ts))()
    drift = float(jnp.max(jnp.abs(r.constraint_error)))
    late = float(jnp.max(jnp.abs(r.servo_error[ts >= 3.5])))
    print(f"10^5 steps: max |phi| = {drift:.2e}, max |sigma| after 3.5 s = {late:.2e}")
    assert int(jnp.max(r.status)) == 0
    assert drift < 1e-9
    assert late < 1e-4


# --- property-based tests over random natural-coordinate models ---------------------------------


@pytest.fixture(scope="module")
def arm_fns(arm):
    """Compiled once: model params are pytree leaves, so random models reuse the traces."""

    @jax.jit
    def four(model, q, qd, u):
        return [jaxctc.forward_dynamics(model, q, qd, 0.2, u, alpha=5.0, beta=5.0, method=m)
                for m in (jaxctc.HyperMatrix(), jaxctc.ClosedFormMultipliers(), jaxctc.Projection(),
                          jaxctc.WeightedProjection())]

    @jax.jit
    def ctc_residual(model, q, qd, ka, kb):
        ctrl = jaxctc.LagrangeCTC(model, arm.servo, k_alpha=ka, k_beta=kb, alpha=5.0, beta=5.0)
        u = ctrl.step((), q, qd, 0.3, 1e-3).u
        qdd, _ = jaxctc.forward_dynamics(model, q, qd, 0.3, u, alpha=5.0, beta=5.0)  # independent solve
        sl = jaxctc.servo_levels(arm.servo, q, qd, 0.3)
        return sl.jac @ qdd + sl.gamma + ka * sl.vel + kb * sl.value, u

    @functools.partial(jax.jit, static_argnames="substeps")
    def energy_error(model, q, qd, substeps):
        ts = jnp.arange(101.0) * 4e-3  # 0.4 s; RK4 step 4 ms / substeps
        tr = jaxctc.simulate(model, q, qd, ts, jnp.zeros(2), substeps=substeps)
        C0 = model.C(q, jnp.zeros_like(q), 0.0)  # gravity only: V(q) = C . q (constant C)
        E = jax.vmap(lambda q_, v_: 0.5 * v_ @ model.M(q_) @ v_ + C0 @ q_)(tr.q, tr.qd)
        return jnp.max(jnp.abs(E - E[0])), tr.status

    return four, ctc_residual, energy_error


def random_arm(arm, m1, m2, mt, L1, L2, j1, j2):
    p = dict(arm.model.params)
    p.update(m_link1=m1, m_link2=m2, m_tip=mt, L_link1=L1, L_link2=L2, J_link1=j1 * m1 * L1**2, J_link2=j2 * m2 * L2**2)
    return arm.model.replace(params={k: jnp.asarray(v, jnp.float64) for k, v in p.items()})


def random_state(model, rng, radius, angle, speed):
    p = model.params
    L1, L2 = float(p["L_link1"]), float(p["L_link2"])
    r = abs(L1 - L2) + 0.05 + radius * (L1 + L2 - abs(L1 - L2) - 0.1)
    tip = jnp.array([r * np.cos(angle), r * np.sin(angle)])
    q = inverse_kinematics(tip, L1, L2)
    qd = speed * jnp.asarray(rng.standard_normal(4))
    s = jaxctc.consistent_initial_conditions(model, q, qd)
    return s.q, s.qd


arm_params = dict(
    m1=st.floats(0.2, 5.0), m2=st.floats(0.2, 5.0), mt=st.floats(0.05, 2.0), L1=st.floats(0.2, 1.0),
    L2=st.floats(0.2, 1.0), j1=st.floats(0.02, 0.3), j2=st.floats(0.02, 0.3),
    radius=st.floats(0.0, 1.0), angle=st.floats(-3.0, 3.0), speed=st.floats(0.0, 2.0), seed=st.integers(0, 2**16),
)
PROP = settings(max_examples=12, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])


@PROP
@given(**arm_params)
def test_property_four_methods_agree(arm, arm_fns, m1, m2, mt, L1, L2, j1, j2, radius, angle, speed, seed):
    model = random_arm(arm, m1, m2, mt, L1, L2, j1, j2)
    rng = np.random.default_rng(seed)
    q, qd = random_state(model, rng, radius, angle, speed)
    res = arm_fns[0](model, q, qd, jnp.asarray(rng.standard_normal(2)))
    scale = float(jnp.max(jnp.abs(res[0][0])))
    for qdd, lam in res[1:]:
        np.testing.assert_allclose(qdd, res[0][0], rtol=1e-9, atol=1e-9 * scale)
        np.testing.assert_allclose(lam, res[0][1], rtol=1e-8, atol=1e-8 * float(jnp.max(jnp.abs(res[0][1]))))


@PROP
@given(**arm_params, ka=st.floats(1.0, 40.0), kb=st.floats(1.0, 400.0))
def test_property_lagrange_step_imposes_gain_dynamics(arm, arm_fns, m1, m2, mt, L1, L2, j1, j2, radius, angle, speed, seed, ka, kb):
    """After one LagrangeCTC step, sigma'' + K_alpha sigma' + K_beta sigma = 0 (3.31), with sigma''
    evaluated from an independent forward-dynamics solve under the computed u."""
    model = random_arm(arm, m1, m2, mt, L1, L2, j1, j2)
    rng = np.random.default_rng(seed)
    q, qd = random_state(model, rng, radius, angle, speed)
    res, u = arm_fns[1](model, q, qd, ka, kb)
    assert np.all(np.isfinite(np.asarray(u)))
    sl = jaxctc.servo_levels(arm.servo, q, qd, 0.3)
    scale = 1.0 + float(jnp.max(jnp.abs(sl.gamma))) + ka * float(jnp.max(jnp.abs(sl.vel))) + kb * float(jnp.max(jnp.abs(sl.value)))
    assert float(jnp.max(jnp.abs(res))) < 1e-8 * scale


@settings(max_examples=8, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(**arm_params)
def test_property_energy_balance(arm, arm_fns, m1, m2, mt, L1, L2, j1, j2, radius, angle, speed, seed):
    """Unforced, undamped arm (gravity only): the energy error over the same 0.4 s falls at the
    integrator's order when the step is halved (4 ms -> 2 ms): RK4 (global order 4) gives ~16
    (seen 11.7-19.6 on 25 random arms); we require >= 8 (observed order >= 3)."""
    model = random_arm(arm, m1, m2, mt, L1, L2, j1, j2)
    rng = np.random.default_rng(seed)
    q, qd = random_state(model, rng, radius, angle, speed)
    e1, s1 = arm_fns[2](model, q, qd, 1)
    e2, s2 = arm_fns[2](model, q, qd, 2)
    assert int(jnp.max(s1)) == 0 and int(jnp.max(s2)) == 0
    E_scale = float(0.5 * qd @ model.M(q) @ qd) + float(jnp.sum(jnp.abs(model.C(q, 0 * q, 0.0)))) + 1e-3
    if float(e1) < 1e-11 * E_scale:  # already at round-off: nothing to compare
        return
    assert float(e1) / float(e2) >= 8.0


# --- reproducibility ---------------------------------------------------------------------------


def test_same_seed_bitwise_identical(arm, tmp_path):
    """The same seed gives bitwise the same BatchResult (sampling, noise and metrics), and the
    result carries the version and configuration."""
    from jaxctc._batch.evaluate import evaluate, load
    from jaxctc._batch.tasks import TaskSet

    ctrl = jaxctc.LagrangeCTC(arm.model, arm.servo)
    ts = np.arange(11) * 0.01

    def once():
        tasks = TaskSet.sample(arm, 12, seed=7, target_radius=0.05, param_spread=0.1)
        return evaluate(jaxctc.Plant(arm.model), ctrl, tasks, ts, chunk_size=6, progress=False, options=jaxctc.LoopOptions(noise_std=1e-4))

    a, b = once(), once()
    for name in a.metrics:
        assert np.array_equal(a[name], b[name], equal_nan=True), name
    a.save(tmp_path / "r.npz")
    meta = load(tmp_path / "r.npz").meta
    assert meta["jaxctc_version"] == jaxctc.__version__
    assert "controller" in meta and "ts" in meta


# --- errors under a plain jax.jit / jax.vmap of the user's (no jaxctc wrapper) -------------------


@pytest.fixture(scope="module")
def user_batch():
    """A jitted, vmapped closed loop over 4 crane starts, as a user writes it, for both throw
    settings, and the starts (task 2 gets a NaN velocity in the failing batch)."""
    ex = models.get("crane")
    plant, ctrl = jaxctc.Plant(ex.model), jaxctc.LagrangeCTC(ex.model, ex.servo)
    ts = jnp.linspace(0.0, 0.05, 11)

    def make(throw):
        return jax.jit(jax.vmap(lambda q0, qd0: jaxctc.closed_loop(plant, ctrl, q0, qd0, ts, throw=throw)))

    q0 = jnp.broadcast_to(ex.q0, (4,) + ex.q0.shape)
    qd0 = jnp.zeros_like(q0)
    return make(True), make(False), q0, qd0, qd0.at[2, 0].set(jnp.nan)


def test_throw_under_plain_jit_and_vmap_names_status_and_task(user_batch):
    """throw=True inside jax.jit(jax.vmap(...)): JAX's runtime error carries jaxctc's message
    (the status, the failing task's index and its first failing step); no failure, no error."""
    raising, _, q0, qd0, bad = user_batch
    r = raising(q0, qd0)
    assert np.all(np.asarray(r.status) == 0)
    with pytest.raises(jax.errors.JaxRuntimeError, match=r"closed_loop failed at task 2, step 0: NONFINITE"):
        jax.block_until_ready(raising(q0, bad))


def test_eager_call_raises_solver_error():
    """The same entry point called eagerly raises jaxctc.SolverError with the status and step: a
    disturbance that turns NaN from t = 0.02 s on makes the plant state non-finite at step 3."""
    ex = models.get("crane")
    push = jaxctc.LoopOptions(disturbance=lambda t: jnp.where(t > 0.015, jnp.nan, 0.0) * jnp.ones(6))
    with pytest.raises(jaxctc.SolverError, match=r"closed_loop failed at step \d+: NONFINITE") as e:
        jaxctc.closed_loop(ex.model, jaxctc.LagrangeCTC(ex.model, ex.servo), ex.q0, ex.qd0, jnp.linspace(0.0, 0.05, 11),
                           options=push)
    assert e.value.status == jaxctc.Status.NONFINITE and e.value.index[0] in (3, 4)


def test_throw_false_per_task_status_others_bitwise(user_batch):
    """throw=False: the failing task's status says so, the other tasks' histories are bitwise those
    of the batch without the failure."""
    _, quiet, q0, qd0, bad = user_batch
    good, mixed = quiet(q0, qd0), quiet(q0, bad)
    assert int(np.max(np.asarray(mixed.status[2]))) == int(jaxctc.Status.NONFINITE)
    for i in (0, 1, 3):
        assert np.all(np.asarray(mixed.status[i]) == 0)
        for f in ("q", "qd", "u", "lam", "servo_error", "constraint_error", "status"):
            np.testing.assert_array_equal(np.asarray(getattr(mixed, f)[i]), np.asarray(getattr(good, f)[i]), err_msg=f)


def test_jit_dispatch_stays_asynchronous():
    """jaxctc adds no blocking call: a jitted closed loop with throw=False holds no host callback
    and returns before its result is ready (asynchronous dispatch).  With throw=True the program
    holds one host callback (the status check), and JAX's CPU runtime runs any program holding a
    host callback synchronously (equinox's error_if alike), so there the call returns when done."""
    ex = models.get("crane")
    plant, ctrl = jaxctc.Plant(ex.model), jaxctc.LagrangeCTC(ex.model, ex.servo)
    ts = jnp.arange(20001.0) * 0.005  # ~0.2 s of work for 16 starts: far more than a dispatch
    q0 = jnp.broadcast_to(ex.q0, (16,) + ex.q0.shape)
    f = jax.jit(jax.vmap(lambda a, b: jaxctc.closed_loop(plant, ctrl, a, b, ts, throw=False,
                                                         options=jaxctc.LoopOptions(save="final")).status))
    hlo = f.lower(q0, jnp.zeros_like(q0)).compile().as_text()
    assert "callback" not in hlo
    jax.block_until_ready(f(q0, jnp.zeros_like(q0)))  # compiled
    out = f(q0, jnp.zeros_like(q0))
    assert not out.is_ready()  # returned while the loop still runs
    assert np.all(np.asarray(out) == 0)
