"""The shared choice of method and controller (jaxctc._auto; docs/theory.md, sections 4 and 8) and
the phase of a task's zero dynamics (`TaskStructure.phase`).

Expected values come from closed forms derived by hand, never from the code under test:
- a unit mass following x = t^2 / 2: the input is exactly 1 (m x'' = u);
- the trolley crane: its closed-form flat inputs (`jaxctc.models.trolley_crane.exact_inputs`);
- the cart-pole tip with a massive rod: lambda = +-sqrt(6 S g / (m_bar L^2)) (the model's docstring);
- two masses m1 (actuated), m2 on a spring k (and a damper c), output x1: with x1 = 0 held the
  zero dynamics are m2 x2'' + c x2' + k x2 = 0, eigenvalues (-c +- sqrt(c^2 - 4 m2 k)) / (2 m2),
  i.e. +-i sqrt(k / m2) undamped.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxctc
from jaxctc import _auto, models

# ------------------------------------------------------------------------------------------------
# the simplest task: a unit mass following x = t^2 / 2


def _no_forces(q, qd, t, p):
    return jnp.zeros(1)


def _half_t_squared(q, t, p):
    return q - 0.5 * t**2


UNIT_MASS = jaxctc.Model(mass=jnp.eye(1), forces=_no_forces, inputs=jnp.eye(1))
PARABOLA = jaxctc.ServoConstraint(_half_t_squared)


def test_unit_mass_default_gives_the_exact_input():
    """Without method=: u = 1 at every sample (to 1e-10), x = t^2/2, no exception; the rule picks
    FullyActuated (orthogonal, n = m + l = 1: no integration) and the stats say so and why."""
    ts = jnp.linspace(0.0, 1.0, 11)
    tr = jaxctc.inverse_dynamics(UNIT_MASS, PARABOLA, ts, jnp.zeros(1), jnp.zeros(1))
    np.testing.assert_allclose(np.asarray(tr.u)[:, 0], np.ones(11), rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(tr.q)[:, 0], 0.5 * np.asarray(ts) ** 2, rtol=0, atol=1e-10)
    assert tr.stats["method"] == "FullyActuated"
    reason = tr.stats["method_reason"]
    assert "orthogonal realisation" in reason and "fully actuated" in reason and "no zero dynamics" in reason
    # the two strings are static pytree metadata: tree_map, jit and repr pass them through
    assert all(isinstance(x, jax.Array) for x in jax.tree_util.tree_leaves(tr))
    assert jax.tree_util.tree_map(lambda x: x[:2], tr).stats["method"] == "FullyActuated"
    assert jax.jit(lambda tr: tr)(tr).stats["method_reason"] == reason
    assert "method_reason" in repr(tr)
    # a given method is recorded too
    given = jaxctc.inverse_dynamics(UNIT_MASS, PARABOLA, ts, jnp.zeros(1), jnp.zeros(1), method=jaxctc.Multipliers())
    assert given.stats["method"] == "Multipliers" and given.stats["method_reason"] == "given by the caller (method=...)"


def test_default_under_jit_asks_for_a_method():
    """method=None reads task_structure from concrete values: under jax.jit a clear ValueError
    asking for an explicit method; with one, the same call traces."""
    ts = jnp.linspace(0.0, 1.0, 5)
    with pytest.raises(ValueError, match=r"inverse_dynamics\(method=None\).*traced.*pass the method explicitly"):
        jax.jit(lambda q0: jaxctc.inverse_dynamics(UNIT_MASS, PARABOLA, ts, q0, jnp.zeros(1)))(jnp.zeros(1))
    u = jax.jit(lambda q0: jaxctc.inverse_dynamics(UNIT_MASS, PARABOLA, ts, q0, jnp.zeros(1),
                                                   method=jaxctc.FullyActuated()).u)(jnp.zeros(1))
    np.testing.assert_allclose(np.asarray(u), 1.0, rtol=0, atol=1e-10)


# ------------------------------------------------------------------------------------------------
# shipped models


@pytest.fixture(scope="module")
def trolley():
    return models.get("trolley_crane")


@pytest.fixture(scope="module")
def crane():
    return models.get("crane")


def test_trolley_crane_default_is_the_derivative_array_and_exact(trolley):
    """The trolley crane (mixed realisation, relative degrees (4, 2), flat): the default picks
    DerivativeArray and its inputs equal the closed-form flat inputs to 1e-8 of the peak."""
    ex = trolley
    ts = jnp.linspace(0.0, 6.5, 27)
    tr = jaxctc.inverse_dynamics(ex.model, ex.servo, ts, ex.q0, ex.qd0)
    exact = np.asarray(jax.vmap(lambda t: models.trolley_crane.exact_inputs(t, ex.model.params, ex.servo.params))(ts))
    assert tr.stats["method"] == "DerivativeArray"
    assert "mixed realisation, relative degrees (4, 2)" in tr.stats["method_reason"]
    err = float(np.max(np.abs(np.asarray(tr.u) - exact))) / float(np.max(np.abs(exact)))
    assert err <= 1e-8, err


def test_auto_controller_picks_per_realisation(crane, trolley):
    """auto_controller: LagrangeCTC for the (orthogonal) crane, DerivativeArrayCTC with the relative
    degrees (4, 2) for the trolley crane; gains reach the constructor; an unknown gain is a
    TypeError naming the chosen class and its gains."""
    c = jaxctc.auto_controller(crane.model, crane.servo, crane.q0, crane.qd0, k_alpha=10.0)
    assert type(c) is jaxctc.LagrangeCTC and c.k_alpha == 10.0
    t = jaxctc.auto_controller(trolley.model, trolley.servo, trolley.q0, trolley.qd0, 0.0, bandwidth=12.0)
    assert type(t) is jaxctc.DerivativeArrayCTC and t.relative_degree == (4, 2) and t.bandwidth == 12.0
    with pytest.raises(TypeError, match=r"'kp' is not a gain of LagrangeCTC.*its gains: k_alpha, k_beta, alpha, beta"):
        jaxctc.auto_controller(crane.model, crane.servo, crane.q0, crane.qd0, kp=3.0)
    with pytest.raises(TypeError, match=r"'k_alpha' is not a gain of DerivativeArrayCTC.*its gains: .*bandwidth"):
        jaxctc.auto_controller(trolley.model, trolley.servo, trolley.q0, trolley.qd0, k_alpha=3.0)


def test_one_rule_for_inverse_dynamics_controllers_and_the_command_line(monkeypatch, crane, trolley, capsys):
    """inverse_dynamics(method=None), auto_controller and --controller auto all go through the
    one function of jaxctc._auto, and the command line's names map to the same classes."""
    from jaxctc._cli._batch import _make_controller
    from jaxctc._cli._common import controller_class

    calls = []
    real = _auto._choose
    monkeypatch.setattr(_auto, "_choose", lambda *a: calls.append(a[-1]) or real(*a))
    c = _make_controller("auto", trolley, trolley.servo, "load", {}, 0.005)
    assert type(c) is jaxctc.DerivativeArrayCTC and c.relative_degree == (4, 2)
    assert "auto -> derivative_array (trolley_crane/load: mixed realisation" in capsys.readouterr().out
    jaxctc.auto_controller(crane.model, crane.servo, crane.q0, crane.qd0)
    jaxctc.inverse_dynamics(UNIT_MASS, PARABOLA, jnp.linspace(0.0, 1.0, 3), jnp.zeros(1), jnp.zeros(1))
    assert calls == ["--controller auto", "auto_controller", "inverse_dynamics(method=None)"]
    for cls_name, cli in _auto.CLI_NAMES.items():
        assert controller_class(cli).__name__ == cls_name
    assert crane.task_info()["controller"] == "lagrange" and trolley.task_info()["controller"] == "derivative_array"


@pytest.fixture(scope="module")
def massive_cartpole():
    return models.get("cartpole", m_bar=0.2)


def test_non_minimum_phase_task_is_refused(massive_cartpole):
    """The cart-pole tip with a massive rod: lambda = sqrt(6 S g / (m_bar L^2)), S = (m_bar/2 +
    m_tip) L; the default inverse dynamics, auto_controller and --controller auto raise, naming
    it, saying that causal inversion diverges and pointing to jaxctc.stable_inversion."""
    from jaxctc._cli._batch import _make_controller
    from jaxctc._cli._common import UsageError

    ex, m_bar, m_tip, L, g = massive_cartpole, 0.2, 0.3, 0.5, 9.81
    servo = ex.tasks["noncollocated"]
    lam = np.sqrt(6 * (m_bar / 2 + m_tip) * L * g / (m_bar * L**2))
    msg = (rf"non-minimum phase.*unstable eigenvalue {lam:.4g} 1/s.*diverges.*"
           r"[Ss]table \(non-causal\) inversion, jaxctc\.stable_inversion\(")
    with pytest.raises(ValueError, match=r"inverse_dynamics\(method=None\): the task is " + msg):
        jaxctc.inverse_dynamics(ex.model, servo, jnp.linspace(0.0, 0.1, 5), ex.q0, ex.qd0)
    with pytest.raises(ValueError, match=r"auto_controller: .*" + msg):
        jaxctc.auto_controller(ex.model, servo, ex.q0, ex.qd0)
    with pytest.raises(UsageError, match=msg):
        _make_controller("auto", ex, servo, "noncollocated", {}, 0.005)
    st = jaxctc.task_structure(ex.model, servo, ex.q0, ex.qd0)
    assert st.phase == "non-minimum" and st.minimum_phase is False and "NON-MINIMUM PHASE" in str(st)


# ------------------------------------------------------------------------------------------------
# phase: minimum, marginal, non-minimum, none

M1, M2, K = 1.0, 2.0, 50.0


def _spring_damper(q, qd, t, p):
    S = jnp.array([[1.0, -1.0], [-1.0, 1.0]])
    return p["k"] * S @ q + p["c"] * S @ qd


def two_masses(c):
    """Masses M1 (forced) and M2 on a spring K with a damper c; output x1 (collocated)."""
    model = jaxctc.Model(mass=jnp.diag(jnp.array([M1, M2])), forces=_spring_damper, inputs=jnp.array([[1.0], [0.0]]),
                         params={"k": jnp.asarray(K), "c": jnp.asarray(c, jnp.float64)})
    return model, jaxctc.ServoConstraint(lambda q, t, p: q[:1])


def _by_imag(ev):
    ev = np.asarray(ev, complex)
    return ev[np.argsort(-ev.imag)]


def test_undamped_zero_dynamics_are_marginal():
    """c = 0: eigenvalues +-i sqrt(K / M2) (to 1e-8), phase "marginal", not minimum phase, said in
    str and repr; no NonMinimumPhaseWarning, and the rule still chooses (Multipliers: n = 2 > m + l),
    noting the marginal zero dynamics in its reason."""
    model, servo = two_masses(0.0)
    z = jnp.zeros(2)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        st = jaxctc.task_structure(model, servo, z, z)
        method, cls, reason = _auto.choose(model, servo, z, z)
    w = np.sqrt(K / M2)
    np.testing.assert_allclose(_by_imag(st.zero_dynamics_eigenvalues), [1j * w, -1j * w], rtol=0, atol=1e-8)
    assert st.phase == "marginal" and st.minimum_phase is False and st.unstable_eigenvalues.size == 0
    np.testing.assert_allclose(_by_imag(st.marginal_eigenvalues), [1j * w, -1j * w], rtol=0, atol=1e-8)
    assert "MARGINAL" in str(st) and "minimum phase" not in str(st) and "phase='marginal'" in repr(st)
    assert not [x for x in seen if issubclass(x.category, jaxctc.NonMinimumPhaseWarning)]
    assert type(method) is jaxctc.Multipliers and cls is jaxctc.LagrangeCTC and "zero dynamics marginal" in reason


@pytest.mark.parametrize("c, phase", [(4.0, "minimum"), (1e-3, "minimum"), (1e-9, "marginal")])
def test_damped_zero_dynamics_and_the_tolerance(c, phase):
    """With a damper c: eigenvalues (-c +- sqrt(c^2 - 4 M2 K)) / (2 M2) (to 1e-8); real part
    -c / (2 M2) = -2.5e-4 is resolved ("minimum": strictly minimum phase), -2.5e-10 lies within
    MINIMUM_PHASE_TOL x max(1, |lambda| = 5) = 5e-6 of the axis ("marginal")."""
    model, servo = two_masses(c)
    z = jnp.zeros(2)
    st = jaxctc.task_structure(model, servo, z, z)
    want = np.roots([M2, c, K]).astype(complex)
    np.testing.assert_allclose(_by_imag(st.zero_dynamics_eigenvalues), _by_imag(want), rtol=0, atol=1e-8)
    assert st.phase == phase and st.minimum_phase is (phase == "minimum")
    assert ("minimum phase" in str(st)) is (phase == "minimum")


def test_no_internal_dynamics_is_phase_none():
    """The unit mass (n = 1, l = 1): no zero dynamics, phase "none", (trivially) minimum phase."""
    st = jaxctc.task_structure(UNIT_MASS, PARABOLA, jnp.zeros(1), jnp.zeros(1))
    assert st.internal_dimension == 0 and st.phase == "none" and st.minimum_phase is True
    assert st.zero_dynamics_eigenvalues.size == 0 and "no zero dynamics" in str(st)
