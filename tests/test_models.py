"""Tests of the example models `jaxctc.models`.

Independent derivations: consistency conditions evaluated by autodiff of the position-level
functions; the crane task forms compared on configurations built from reference points; the
planar arm against a hand-written minimal-coordinate (joint angle) Lagrangian model; the trolley
crane's flat solution against the equations of motion and against a simulation.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxctc
import jaxctc.models as models
from jaxctc._kinematics import levels
from jaxctc.models import crane as crane_mod

RNG = np.random.default_rng(7)

# jitted once per (model, task) structure: faster than op-by-op dispatch of the autodiff graphs
jit_levels = jax.jit(levels, static_argnums=0)
jit_forward = jax.jit(lambda model, q, qd, u: jaxctc.forward_dynamics(model, q, qd, 0.0, u))


@pytest.fixture(scope="module")
def examples():
    return {name: models.get(name) for name in models.available()}


@jax.jit
def coupling(model, servo, q, t=0.0):
    """sigma_q N H with N = M^-1 - M^-1 A^T (A M^-1 A^T)^-1 A M^-1 (docs/theory.md, section 4A), written out."""
    A = jax.jacfwd(model.phi)(q, t)
    Mi = jnp.linalg.inv(model.M(q))
    N = Mi - Mi @ A.T @ jnp.linalg.solve(A @ Mi @ A.T, A @ Mi)
    return jax.jacfwd(servo)(q, t) @ N @ model.H(q)


def test_registry():
    assert models.available() == ("cartpole", "crane", "fivebar", "planar_arm", "trolley_crane")
    ex = models.get("crane", m_payload=5.0)
    assert float(ex.model.params["m_payload"]) == 5.0
    with pytest.raises(ValueError, match="unknown model 'nope'"):
        models.get("nope")
    with pytest.raises(ValueError, match=r"no option\(s\) \['mass'\]"):
        models.get("crane", mass=3.0)
    # one Example per name and hashable overrides (its functions are then the same objects for
    # every jit cache); an array override builds a new one
    assert models.get("crane", m_payload=5.0) is ex and models.get("crane") is not ex
    assert models.get("crane", m_payload=np.float64(5.0)) is ex
    arr = models.get("crane", m_payload=jnp.asarray(5.0))
    assert arr is not ex and float(arr.model.params["m_payload"]) == 5.0


@pytest.mark.parametrize("name", ["cartpole", "crane", "fivebar", "planar_arm", "trolley_crane"])
def test_initial_state_is_consistent(examples, name):
    """phi, phi', sigma, sigma' vanish at (q0, qd0, t=0) for every task of every example."""
    ex = examples[name]
    assert isinstance(ex, models.Example) and ex.name == name
    lp = jit_levels(ex.model.phi, ex.q0, ex.qd0, 0.0)
    np.testing.assert_allclose(lp.value, 0.0, atol=1e-12)
    np.testing.assert_allclose(lp.vel, 0.0, atol=1e-12)
    assert any(s is ex.servo for s in ex.tasks.values())
    for task, servo in ex.tasks.items():
        ls = jit_levels(servo, ex.q0, ex.qd0, 0.0)
        np.testing.assert_allclose(ls.value, 0.0, atol=1e-12, err_msg=task)
        np.testing.assert_allclose(ls.vel, 0.0, atol=1e-12, err_msg=task)
    d = ex.dims
    assert ex.servo(ex.q0, 0.0).shape == (d.l,)
    assert ex.model.names["q"] == ex.mechanism.coordinate_names
    qdd, lam = jit_forward(ex.model, ex.q0, ex.qd0, jnp.zeros(d.l))
    assert np.all(np.isfinite(qdd)) and lam.shape == (d.m,)
    assert ex.t_final > float(ex.servo.params["T"])


@pytest.mark.parametrize(
    "name, n, m, l, underactuated",
    [("crane", 6, 1, 4, True), ("cartpole", 4, 2, 1, True), ("planar_arm", 4, 2, 2, False),
     ("fivebar", 6, 4, 2, False), ("trolley_crane", 4, 1, 2, True)],
)
def test_dimensions(examples, name, n, m, l, underactuated):
    """crane: 6 - 1 = 5 DoF, 4 inputs (3.13)-(3.15); arm and five-bar: DoF = l (fully actuated)."""
    d = examples[name].model.dims(examples[name].q0)
    assert (d.n, d.m, d.l, d.underactuated) == (n, m, l, underactuated)


# --- crane: the three task forms (3.16), (3.17)-(3.18), (3.19)-(3.22) ---------------------------


def random_reference_point():
    return jnp.asarray([RNG.uniform(-0.5, 0.5), RNG.uniform(-2.0, -1.0), RNG.uniform(0.3, 0.7), RNG.uniform(-0.5, 0.5)])


def test_crane_selectors(examples):
    """q_c = Sc^T q = [z2 x3 z3 z4] (3.20), q_u = Su^T q = [x2 x4] (3.21), q = Sc q_c + Su q_u (3.12)."""
    q = jnp.arange(1.0, 7.0)
    Sc, Su = crane_mod.Sc, crane_mod.Su
    np.testing.assert_array_equal(Sc.T @ q, [2.0, 3.0, 4.0, 6.0])
    np.testing.assert_array_equal(Su.T @ q, [1.0, 5.0])
    np.testing.assert_array_equal(Sc @ (Sc.T @ q) + Su @ (Su.T @ q), q)
    assert examples["crane"].extras["Sc"] is Sc


@pytest.mark.parametrize("trial", range(4))
def test_crane_task_forms_describe_the_same_motion(examples, trial):
    """At a configuration built from the reference point (x_C, z_C, h_cc, alpha)(t) (phi = 0, any
    x2) all three forms vanish; on configurations with phi = 0 built from a different point all
    three are nonzero; [sigma_q; phi_q] has the same row space (rank 5) for the three forms."""
    ex = examples["crane"]
    t = RNG.uniform(0.0, 4.0)
    ref = dict(ex.servo.params, start=random_reference_point(), target=random_reference_point())
    tasks = {k: s.replace(params=ref) for k, s in ex.tasks.items()}
    L = ref["L34"]
    r = crane_mod.reference(t, ref)
    q = crane_mod.configuration(r, L, x2=r[0] + RNG.normal(scale=0.3))
    assert abs(float(ex.model.phi(q, t)[0])) < 1e-12
    for k, s in tasks.items():
        np.testing.assert_allclose(s(q, t), 0.0, atol=1e-12, err_msg=k)
    # off the reference (each component perturbed in turn, phi still 0): all three nonzero
    for i in range(4):
        dr = jnp.zeros(4).at[i].set(0.05)
        qp = crane_mod.configuration(r + dr, L, x2=q[0])
        assert abs(float(ex.model.phi(qp, t)[0])) < 1e-12
        for k, s in tasks.items():
            assert float(jnp.max(jnp.abs(s(qp, t)))) > 1e-3, (k, i)
    A = jax.jacfwd(ex.model.phi)(q, t)
    jacs = [jax.jacfwd(s)(q, t) for s in tasks.values()]
    for S in jacs:
        assert np.linalg.matrix_rank(np.vstack([S, A]), tol=1e-9) == 5
    assert np.linalg.matrix_rank(np.vstack(jacs + [A]), tol=1e-9) == 5


def test_crane_default_task_is_well_conditioned(examples):
    """The default task is the orthogonal (fully coupled) case: cond(sigma_q N H) < 20 along the
    reference, connector within 0.2 m of straight above P_C."""
    ex = examples["crane"]
    for t in np.linspace(0.0, ex.t_final, 5):
        r = crane_mod.reference(t, ex.servo.params)
        for dx in (-0.2, 0.0, 0.2):
            q = crane_mod.configuration(r, ex.servo.params["L34"], r[0] + dx)
            assert np.linalg.cond(coupling(ex.model, ex.servo, q, t)) < 20.0


def test_coupling_of_non_collocated_tasks(examples):
    """trolley crane: sigma_q N H has rank 1 (F does not reach the load: tangential case);
    cart-pole tip task: coupling only through the bar's inertia, zero with the default massless
    rod (tangential, relative degree 4)."""
    ex = examples["trolley_crane"]
    K = coupling(ex.model, ex.servo, ex.q0)
    assert np.linalg.matrix_rank(K, tol=1e-9) == 1
    ex = models.get("cartpole", m_bar=0.2)
    assert abs(float(coupling(ex.model, ex.tasks["noncollocated"], ex.q0)[0, 0])) > 1e-2
    ex0 = examples["cartpole"]
    assert abs(float(coupling(ex0.model, ex0.tasks["noncollocated"], ex0.q0)[0, 0])) < 1e-12


# --- planar arm versus a minimal-coordinate Lagrangian model -----------------------------------


def lagrangian_arm_accelerations(th, thd, tau, p):
    """Absolute link angles theta_i (from +x towards +z), uniform bars (com at L/2, inertia J),
    tip mass mt: M(theta) theta'' + c(theta, theta') + G(theta) = Q with Q = [tau1 - tau2, tau2]."""
    m1, m2, mt, L1, L2, J1, J2, g = (float(p[k]) for k in ("m_link1", "m_link2", "m_tip", "L_link1", "L_link2", "J_link1", "J_link2", "g"))
    a = (m2 * L2 / 2 + mt * L2) * L1
    s12, c12 = np.sin(th[0] - th[1]), np.cos(th[0] - th[1])
    M = np.array([[m1 * L1**2 / 4 + J1 + (m2 + mt) * L1**2, a * c12], [a * c12, m2 * L2**2 / 4 + J2 + mt * L2**2]])
    c = np.array([a * s12 * thd[1] ** 2, -a * s12 * thd[0] ** 2])
    G = g * np.array([(m1 * L1 / 2 + (m2 + mt) * L1) * np.cos(th[0]), (m2 * L2 / 2 + mt * L2) * np.cos(th[1])])
    Q = np.array([tau[0] - tau[1], tau[1]])
    return np.linalg.solve(M, Q - c - G)


@pytest.mark.parametrize("trial", range(5))
def test_planar_arm_matches_joint_angle_model(examples, trial):
    ex = examples["planar_arm"]
    p = ex.model.params
    L1, L2 = float(p["L_link1"]), float(p["L_link2"])
    th, thd, tau = RNG.uniform(-np.pi, np.pi, 2), RNG.normal(size=2), RNG.normal(scale=5.0, size=2)
    e1, e2 = np.array([np.cos(th[0]), np.sin(th[0])]), np.array([np.cos(th[1]), np.sin(th[1])])
    n1, n2 = np.array([-e1[1], e1[0]]), np.array([-e2[1], e2[0]])
    q = np.r_[L1 * e1, L1 * e1 + L2 * e2]
    qd = np.r_[L1 * thd[0] * n1, L1 * thd[0] * n1 + L2 * thd[1] * n2]
    qdd, _ = jaxctc.forward_dynamics(ex.model, jnp.asarray(q), jnp.asarray(qd), 0.0, jnp.asarray(tau))
    qdd = np.asarray(qdd)
    d1, d2 = q[0:2], q[2:4] - q[0:2]
    dd1, dd2 = qdd[0:2], qdd[2:4] - qdd[0:2]
    thdd = np.array([(d1[0] * dd1[1] - d1[1] * dd1[0]) / L1**2, (d2[0] * dd2[1] - d2[1] * dd2[0]) / L2**2])
    np.testing.assert_allclose(thdd, lagrangian_arm_accelerations(th, thd, tau, p), rtol=1e-9, atol=1e-9)


# --- trolley crane: exact inputs by differential flatness ---------------------------------------


def test_trolley_exact_solution_satisfies_the_equations_of_motion(examples):
    """M q'' + C + phi_q^T lam - H u = 0 and sigma = 0 along the flat solution (3.1)."""
    ex = examples["trolley_crane"]
    model, servo = ex.model, ex.servo

    @jax.jit
    @jax.vmap
    def residuals(t):
        s = ex.extras["exact_solution"](t, model.params, servo.params)
        A = jax.jacfwd(model.phi)(s.q, t)
        res = model.M(s.q) @ s.qdd + model.C(s.q, s.qd, t) + A.T @ s.lam - model.H(s.q) @ s.u
        return res, servo(s.q, t), s.u[1]

    res, sig, tension = residuals(jnp.linspace(0.0, ex.t_final, 21))
    np.testing.assert_allclose(res, 0.0, atol=1e-10)
    np.testing.assert_allclose(sig, 0.0, atol=1e-12)
    assert np.all(tension > 0)  # the cable stays taut


def test_trolley_exact_inputs_reproduce_the_reference(examples):
    """Open-loop simulation with u(t) = exact_inputs(t) from the exact initial state: the load
    follows the reference, error small and falling with the step (RK4)."""
    ex = examples["trolley_crane"]
    u_exact = ex.extras["exact_inputs"]
    params, ref = ex.model.params, ex.servo.params
    u_of_t = jax.jit(lambda t: u_exact(t, params, ref))  # traced once for both grids
    errors = []
    for h in (0.05, 0.025):
        ts = jnp.arange(0.0, ex.t_final + 1e-9, h)
        traj = jaxctc.simulate(ex.model, ex.q0, ex.qd0, ts, u_of_t)
        sig = jax.vmap(lambda q, t: ex.servo(q, t))(traj.q, ts)
        errors.append(float(jnp.max(jnp.abs(sig))))
    assert errors[0] < 1e-4, errors
    assert errors[1] < errors[0] / 4, errors


def test_task_sets_vmap_over_reference_params(examples):
    """Targets and durations live in servo.params: a batch of tasks is one vmap; at t = 0 every
    task of the batch starts on the same state (sigma = 0), at t = T it is at its own target."""
    ex = examples["crane"]
    targets = jnp.asarray([[0.1, -1.4, 0.5, 0.0], [0.3, -1.3, 0.45, 0.1], [-0.2, -1.6, 0.55, -0.1]])

    def sig(target, t):
        return ex.servo.replace(params={**ex.servo.params, "target": target})(ex.q0, t)

    np.testing.assert_allclose(jax.vmap(sig, (0, None))(targets, 0.0), 0.0, atol=1e-12)
    T = float(ex.servo.params["T"])
    for target in targets:
        q = crane_mod.configuration(target, ex.servo.params["L34"])
        np.testing.assert_allclose(ex.servo.replace(params={**ex.servo.params, "target": target})(q, T), 0.0, atol=1e-12)
