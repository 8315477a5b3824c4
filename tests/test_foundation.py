"""Issue 2: model layer, autodiff kinematics, the four forward-dynamics methods, simulation."""

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxctc
from models_for_tests import double_pendulum, free_masses, pendulum


def random_consistent_states(model, n_states, seed, t=0.0):
    """Random (q, qd) projected onto phi = 0, phi' = 0 (consistent_initial_conditions)."""
    rng = np.random.default_rng(seed)
    n = 4 if model.constraints is None or model.phi(jnp.zeros(4), 0.0).shape[0] == 2 else 2
    out = []
    for _ in range(n_states):
        if n == 4:
            q = np.array([0.0, -1.0, 0.0, -1.8]) + 0.4 * rng.standard_normal(4)
        else:
            q = np.array([0.0, -1.0]) + 0.4 * rng.standard_normal(2)
        qd = rng.standard_normal(n)
        p = jaxctc.consistent_initial_conditions(model, q, qd, t)
        out.append((p.q, p.qd, rng.standard_normal(model.dims(p.q).l)))
    return out


MODELS = {"pendulum": pendulum(), "double_pendulum": double_pendulum(), "free_masses": free_masses()}
#: the four forward-dynamics formulations, by class name
FORMULATIONS = {type(f).__name__: f for f in (jaxctc.HyperMatrix(), jaxctc.ClosedFormMultipliers(),
                                              jaxctc.Projection(), jaxctc.WeightedProjection())}


@pytest.fixture(scope="module")
def fd_all():
    """forward_dynamics for all four methods, jitted once per model."""

    @jax.jit
    def run(model, q, qd, t, u):
        return {name: jaxctc.forward_dynamics(model, q, qd, t, u, alpha=3.0, beta=4.0, method=f)
                for name, f in FORMULATIONS.items()}

    return run


@pytest.mark.parametrize("name", ["pendulum", "double_pendulum", "free_masses"])
def test_four_methods_agree(fd_all, name):
    """(3.28), (3.32), (3.37)-(3.39) and (3.40)-(3.41) give the same q'' (1e-9 rel) and lam."""
    model = MODELS[name]
    for q, qd, u in random_consistent_states(model, 8, seed=1):
        res = fd_all(model, q, qd, 0.3, u)
        qdd0, lam0 = res["HyperMatrix"]
        for m in FORMULATIONS:
            qdd, lam = res[m]
            np.testing.assert_allclose(qdd, qdd0, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(qdd0))))
            np.testing.assert_allclose(lam, lam0, rtol=1e-9, atol=1e-9 * (1 + float(jnp.max(jnp.abs(lam0), initial=0))))


def test_hypermatrix_satisfies_equations():
    """Independent check: the hypermatrix solution satisfies (3.1) and (3.27) by substitution."""
    model = MODELS["double_pendulum"]
    (q, qd, u), = random_consistent_states(model, 1, seed=5)
    t = 0.7
    qdd, lam = jaxctc.forward_dynamics(model, q, qd, t, u, alpha=2.0, beta=3.0)
    A = jax.jacfwd(model.phi)(q, t)
    res = model.M(q) @ qdd + model.C(q, qd, t) + A.T @ lam - model.H(q) @ u
    np.testing.assert_allclose(res, 0.0, atol=1e-11)
    lv = jaxctc.constraint_levels(model, q, qd, t)
    np.testing.assert_allclose(A @ qdd + lv.gamma + 2 * 2.0 * lv.vel + 9.0 * lv.value, 0.0, atol=1e-11)


def test_gamma_matches_finite_differences():
    """phi'' along a smooth curve q(t) by central FD equals phi_q q'' + gamma (3.26), and phi'
    by FD equals phi_q q' + phi_t (3.25), for a rheonomic constraint."""
    model = MODELS["double_pendulum"]
    a, b, c = jnp.array([0.1, -1.0, 0.3, -1.7]), jnp.array([0.4, 0.2, -0.3, 0.5]), jnp.array([0.2, -0.1, 0.5, 0.3])

    def curve(t):
        return a + b * t + c * jnp.sin(2.0 * t)

    for t in [0.1, 0.6, 1.3]:
        q, qd = curve(t), jax.jacfwd(curve)(t)
        qdd = jax.jacfwd(jax.jacfwd(curve))(t)
        lv = jaxctc.constraint_levels(model, q, qd, t)
        h = 1e-4
        phi = lambda s: model.phi(curve(s), s)  # noqa: E731
        fd2 = (phi(t + h) - 2 * phi(t) + phi(t - h)) / h**2
        fd1 = (phi(t + h) - phi(t - h)) / (2 * h)
        np.testing.assert_allclose(lv.jac @ qdd + lv.gamma, fd2, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(lv.vel, fd1, rtol=1e-7, atol=1e-8)


def test_servo_levels_three_forms_consistent():
    """ServoConstraint general / output / coordinates forms give identical levels (3.29)-(3.30)."""
    ref = lambda t, p: jnp.array([p * jnp.sin(t), -1.0 + 0.1 * t**2])  # noqa: E731
    Sc = jnp.eye(4)[:, 2:]
    general = jaxctc.ServoConstraint(lambda q, t, p: q[2:] - ref(t, p), params=0.2)
    output = jaxctc.ServoConstraint.output(lambda q, p: q[2:], ref, params=0.2)
    coords = jaxctc.ServoConstraint.coordinates(Sc, ref, params=0.2)
    q, qd = jnp.array([0.1, -1.0, 0.3, -1.7]), jnp.array([0.4, 0.2, -0.3, 0.5])
    l0 = jaxctc.servo_levels(general, q, qd, 0.4)
    for s in (output, coords):
        ls = jaxctc.servo_levels(s, q, qd, 0.4)
        for name in ("value", "jac", "vel", "gamma"):
            np.testing.assert_allclose(getattr(ls, name), getattr(l0, name), atol=1e-14)


@pytest.fixture(scope="module")
def drift():
    """Max |phi| over 10^4 RK4 steps (h = 10 ms, 100 s) of the free pendulum, with and without
    Baumgarte stabilisation."""
    model = pendulum()
    q, qd = jnp.array([0.6, -0.8]), jnp.array([0.8, 0.6])
    ts = jnp.arange(10001.0) * 1e-2

    @jax.jit
    def run(a):
        tr = jaxctc.simulate(model, q, qd, ts, jnp.zeros(1), alpha=a, beta=a)
        return jnp.max(jnp.abs(jax.vmap(lambda q: model.phi(q, 0.0))(tr.q))), tr.status

    return {a: run(a) for a in (0.0, 10.0)}


def test_baumgarte_bounds_drift(drift):
    """With alpha = beta = 10: |phi| <= 1e-6 over 10^4 steps (measured 1.7e-7)."""
    err, status = drift[10.0]
    assert err <= 1e-6
    assert int(jnp.max(status)) == 0


def test_without_baumgarte_drifts(drift):
    """Without stabilisation the drift is measurable: > 1e-4 (measured 5.8e-4), 100x the stabilised."""
    assert drift[0.0][0] > 1e-4
    assert drift[0.0][0] > 100 * drift[10.0][0]


def test_simulate_vmap_and_grad():
    """simulate vmaps over params and differentiates (gradient vs central FD)."""
    base = double_pendulum()
    ts = jnp.linspace(0.0, 0.3, 31)
    p0 = jaxctc.consistent_initial_conditions(base, jnp.array([0.0, -1.0, 0.3, -1.7]), jnp.zeros(4))

    def final_x(k):
        model = base.replace(params={**base.params, "k": k})
        return jaxctc.simulate(model, p0.q, p0.qd, ts, jnp.array([0.5, 0.0])).q[-1, 2]

    ks = jnp.array([1.0, 3.0, 5.0])
    batched = jax.jit(jax.vmap(final_x))(ks)
    single = jax.jit(final_x)  # one trace for the separate calls and the FD evaluations
    np.testing.assert_allclose(batched, [single(k) for k in ks], rtol=1e-13)
    g = jax.jit(jax.grad(final_x))(3.0)
    h = 1e-4
    fd = (single(3.0 + h) - single(3.0 - h)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-6)


def test_consistent_initial_conditions_projects():
    model = double_pendulum()
    p = jaxctc.consistent_initial_conditions(model, jnp.array([0.3, -0.8, 0.5, -1.9]), jnp.ones(4), t0=0.4)
    lv = jaxctc.constraint_levels(model, p.q, p.qd, 0.4)
    assert float(jnp.max(jnp.abs(lv.value))) < 1e-10
    assert float(jnp.max(jnp.abs(lv.vel))) < 1e-10
    assert int(p.status) == 0


def test_consistent_initial_conditions_error():
    """An unreachable configuration (the origin, where phi_q = 0) gives a clear error with residual."""
    with pytest.raises(ValueError, match=r"could not project q0.*max \|phi\|"):
        jaxctc.consistent_initial_conditions(pendulum(), jnp.zeros(2), jnp.zeros(2))


# --- bad input ---------------------------------------------------------------------------------


def _ok_forces(q, qd, t, p):
    return jnp.zeros(2)


def test_bad_mass_shape():
    with pytest.raises(ValueError, match=r"'mass' must be an \(n, n\) array, got shape \(2, 3\)"):
        jaxctc.Model(jnp.ones((2, 3)), _ok_forces, jnp.ones((2, 1)))


def test_bad_inputs_rows():
    with pytest.raises(ValueError, match=r"'inputs' must have n = 2 rows.*got shape \(3, 1\)"):
        jaxctc.Model(jnp.eye(2), _ok_forces, jnp.ones((3, 1)))


def test_callable_mass_wrong_shape():
    model = jaxctc.Model(lambda q, p: jnp.eye(3), _ok_forces, jnp.ones((2, 1)))
    with pytest.raises(ValueError, match=r"'mass' must be \(2, 2\).*got shape \(3, 3\)"):
        model.dims(jnp.zeros(2))


def test_constraints_not_vector():
    model = jaxctc.Model(jnp.eye(2), _ok_forces, jnp.ones((2, 1)), constraints=lambda q, t, p: jnp.eye(2))
    with pytest.raises(ValueError, match=r"'constraints' must return a vector \(m,\), got shape \(2, 2\)"):
        jaxctc.simulate(model, jnp.zeros(2), jnp.zeros(2), jnp.linspace(0, 1, 3), jnp.zeros(1))


def test_forces_wrong_shape():
    model = jaxctc.Model(jnp.eye(2), lambda q, qd, t, p: jnp.zeros(3), jnp.ones((2, 1)))
    with pytest.raises(ValueError, match=r"'forces' must return shape \(2,\), got \(3,\)"):
        model.dims(jnp.zeros(2))


def test_q0_wrong_length():
    with pytest.raises(ValueError, match=r"argument 'q0' must have shape \(2,\).*got shape \(3,\)"):
        jaxctc.simulate(pendulum(), jnp.zeros(3), jnp.zeros(3), jnp.linspace(0, 1, 3), jnp.zeros(1))


def test_q0_non_finite():
    with pytest.raises(ValueError, match=r"argument 'q0' has non-finite entries at indices \[1\]"):
        jaxctc.simulate(pendulum(), jnp.array([0.6, jnp.nan]), jnp.zeros(2), jnp.linspace(0, 1, 3), jnp.zeros(1))


def test_forces_not_callable():
    with pytest.raises(TypeError, match="'forces' must be a callable"):
        jaxctc.Model(jnp.eye(2), jnp.zeros(2), jnp.ones((2, 1)))


def test_bad_u_and_ts():
    m = pendulum()
    with pytest.raises(ValueError, match=r"argument 'u' must have shape \(3, 1\).*got \(3, 2\)"):
        jaxctc.simulate(m, jnp.array([0.6, -0.8]), jnp.zeros(2), jnp.linspace(0, 1, 3), jnp.zeros((3, 2)))
    with pytest.raises(ValueError, match="strictly increasing"):
        jaxctc.simulate(m, jnp.array([0.6, -0.8]), jnp.zeros(2), jnp.array([0.0, 0.2, 0.1]), jnp.zeros(1))
    with pytest.raises(TypeError, match="argument 'method' must be a Formulation object .*got the string 'nope'"):
        jaxctc.forward_dynamics(m, jnp.array([0.6, -0.8]), jnp.zeros(2), 0.0, jnp.zeros(1), method="nope")


def test_model_is_pytree_with_static_callables():
    """params and array fields are leaves, callables are static: jit caches on them."""
    model = double_pendulum()
    leaves = jax.tree_util.tree_leaves(model)
    assert len(leaves) == len(model.params)
    m2 = jax.tree_util.tree_map(lambda x: x * 2.0, model)
    assert m2.forces is model.forces and m2.params["m1"] == 2.0


def test_levels_jacobian_either_mode():
    """levels(...).jac (reverse mode for fewer rows than q, forward mode otherwise) equals the
    forward-mode Jacobian jax.jacfwd(g) for a 1 x 4, a 2 x 4 and a 5 x 4 constraint function."""
    q, qd, t = jnp.array([0.3, -0.9, 0.5, -1.7]), jnp.array([0.2, 0.1, -0.4, 0.3]), 0.6

    def g(k):
        return lambda q, t: jnp.stack([jnp.sin(q[i % 4] * q[(i + 1) % 4] + t * i) for i in range(k)])

    for k in (1, 2, 5):
        lv = jaxctc.levels(g(k), q, qd, t)
        np.testing.assert_allclose(lv.jac, jax.jacfwd(g(k))(q, t), rtol=1e-14, atol=1e-15)


def test_small_matmul_derivatives_match_matmul():
    """jaxctc._numerics.small.matmul (unrolled or XLA's dot, custom JVP that skips symbolic-zero tangents)
    has the JVP and VJP of A @ B (jnp.matmul, another formulation): both operands differentiated, one held
    constant (an unbatched constant under vmap, as M^-1 in the plant), matrix and vector B."""
    from jaxctc._numerics import small as _small

    rng = np.random.default_rng(3)
    A, B, b = (jnp.asarray(rng.standard_normal(s)) for s in ((3, 4), (4, 2), (4,)))
    dA, dB, db = (jnp.asarray(rng.standard_normal(s)) for s in ((3, 4), (4, 2), (4,)))
    for (Y, dY), unroll in itertools.product(((B, dB), (b, db)), (True, False)):
        mm = functools.partial(_small.matmul, unroll=unroll)
        for f, g, args, tans in (
            (mm, jnp.matmul, (A, Y), (dA, dY)),
            (lambda y: mm(A, y), lambda y: A @ y, (Y,), (dY,)),
            (lambda a: mm(a, Y), lambda a: a @ Y, (A,), (dA,)),
        ):
            (o1, t1), (o2, t2) = jax.jvp(f, args, tans), jax.jvp(g, args, tans)
            np.testing.assert_allclose(o1, o2, rtol=1e-14)
            np.testing.assert_allclose(t1, t2, rtol=1e-13)
            ct = jnp.ones_like(o1)
            for v1, v2 in zip(jax.vjp(f, *args)[1](ct), jax.vjp(g, *args)[1](ct)):
                np.testing.assert_allclose(v1, v2, rtol=1e-13)
    Ys, dYs = jnp.stack([B, 2 * B]), jnp.stack([dB, -dB])
    t1 = jax.jvp(jax.vmap(lambda y: _small.matmul(A, y)), (Ys,), (dYs,))[1]
    np.testing.assert_allclose(t1, jnp.einsum("ij,bjk->bik", A, dYs), rtol=1e-13)


def test_schur_solve_and_its_derivatives_match_the_hypermatrix():
    """jaxctc._numerics.small.schur_solve (Schur complement, implicit custom JVP) against a dense solve of
    the hyper-matrix [[M, A^T], [A, 0]] [q''; lam] = [f; b] (3.28) differentiated by JAX (another
    formulation): values, JVP and VJP with every argument varying, and the JVP with a constant
    M^-1 (symbolic-zero tangent, as in the plant) under vmap."""
    from jaxctc._numerics import small as _small

    rng = np.random.default_rng(7)
    L = rng.standard_normal((6, 6))
    Minv = jnp.asarray(np.linalg.inv(L @ L.T + 6.0 * np.eye(6)))
    A, f, b = (jnp.asarray(rng.standard_normal(s)) for s in ((2, 6), (6,), (2,)))

    def dense(Minv, A, f, b):
        K = jnp.block([[jnp.linalg.inv(Minv), A.T], [A, jnp.zeros((2, 2))]])
        x = jnp.linalg.solve(K, jnp.concatenate([f, b]))
        return x[:6], x[6:]

    # each derivative as one compiled program (the same rules as eagerly, without one small
    # program per operation)
    jvp = jax.jit(jax.jvp, static_argnums=0)
    vjp = jax.jit(lambda fun, args, ct: jax.vjp(fun, *args)[1](ct), static_argnums=0)
    args = (Minv, A, f, b)
    tans = tuple(jnp.asarray(rng.standard_normal(a.shape)) for a in args)
    (o1, t1), (o2, t2) = jvp(_small.schur_solve, args, tans), jvp(dense, args, tans)
    for x, y in zip(o1 + t1, o2 + t2):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-13)
    ct = (jnp.asarray(rng.standard_normal(6)), jnp.asarray(rng.standard_normal(2)))
    for x, y in zip(vjp(_small.schur_solve, args, ct), vjp(dense, args, ct)):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-13)
    As = jnp.stack([A, 1.5 * A]); dAs = jnp.stack([tans[1], -tans[1]])
    fs, dfs = jnp.stack([f, -f]), jnp.stack([tans[2], tans[2]])
    t1 = jvp(jax.vmap(lambda A_, f_: _small.schur_solve(Minv, A_, f_, b)), (As, fs), (dAs, dfs))[1]
    t2 = jvp(jax.vmap(lambda A_, f_: dense(Minv, A_, f_, b)), (As, fs), (dAs, dfs))[1]
    for x, y in zip(t1, t2):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-13)


def test_amax_over_equals_the_direct_maximum():
    """`amax_over` (blocks of 32 grid times in a loop, the last block padded with repeats of
    the last time) returns max_k |f(t_k)| of the direct vmap, bit for bit: grids shorter than a
    block, a multiple of it, and one past it; under a vmap over a parameter of f."""
    from jaxctc._stepping import amax_over

    def f(t, a):
        return jnp.stack([a * jnp.sin(3.0 * t), jnp.cos(t) - a * t])

    a = jnp.linspace(0.5, 2.0, 5)
    for N in (7, 64, 97):
        ts = jnp.linspace(0.0, 2.0, N)
        got, direct = jax.jit(jax.vmap(lambda a_: (amax_over(lambda t: f(t, a_), ts),
                                                   jnp.max(jnp.abs(jax.vmap(lambda t: f(t, a_))(ts))))))(a)
        np.testing.assert_array_equal(got, direct)
        expected = np.max(np.abs(np.stack([np.asarray(a)[:, None] * np.sin(3.0 * np.asarray(ts)),
                                           np.cos(np.asarray(ts)) - np.asarray(a)[:, None] * np.asarray(ts)])), axis=(0, 2))
        np.testing.assert_allclose(got, expected, rtol=1e-15)  # NumPy's own evaluation
