"""One result type for time histories (issue 32, item 5): `simulate`, `closed_loop` and
`inverse_dynamics` all return a `jaxctc.Trajectory` with the same fields; its residual fields
are sigma and phi at the returned states; its repr is a summary; the other results are frozen
dataclass pytrees too (no tuples to unpack)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxctc
from jaxctc import models

FIELDS = ("t", "q", "qd", "u", "lam", "status", "servo_error", "constraint_error", "saturated", "stats")
N = 600


@pytest.fixture(scope="module")
def crane():
    return models.get("crane")


@pytest.fixture(scope="module")
def ts():
    return jnp.arange(N, dtype=jnp.float64) * 1e-3


@pytest.fixture(scope="module")
def histories(crane, ts):
    """The three producers on the crane's default task (600 samples; the closed loop 60)."""
    inv = jaxctc.inverse_dynamics(crane.model, crane.servo, ts, crane.q0, crane.qd0, method=jaxctc.Multipliers())
    sim = jaxctc.simulate(crane.model, crane.q0, crane.qd0, ts, inv.u)
    sim_task = jaxctc.simulate(crane.model, crane.q0, crane.qd0, ts, inv.u, servo=crane.servo)
    ctrl = jaxctc.LagrangeCTC(crane.model, crane.servo)
    loop = jaxctc.closed_loop(crane.model, ctrl, crane.q0, crane.qd0, ts[:60])
    return dict(inverse_dynamics=inv, simulate=sim, simulate_task=sim_task, closed_loop=loop)


def _direct(crane, tr):
    """sigma(q[k], t[k]) and phi(q[k], t[k]) by direct calls of the user's functions, sample by sample."""
    q, t = np.asarray(tr.q), np.asarray(tr.t)
    sigma = np.stack([np.asarray(crane.servo.fn(jnp.asarray(q[k]), t[k], crane.servo.params)) for k in range(0, len(t), 37)])
    phi = np.stack([np.asarray(crane.model.constraints(jnp.asarray(q[k]), t[k], crane.model.params))
                    for k in range(0, len(t), 37)])
    return sigma, phi


def test_every_producer_returns_a_trajectory(crane, histories):
    """Same type, same fields, shapes (N, n), (N, l), (N, m), status (N,), stats a dict."""
    n, m, l = 6, 1, 4
    assert tuple(f.name for f in dataclasses.fields(jaxctc.Trajectory)) == FIELDS
    assert not hasattr(jaxctc, "Rollout")
    for name, tr in histories.items():
        assert type(tr) is jaxctc.Trajectory, name
        k = tr.t.shape[0]
        assert k == (60 if name == "closed_loop" else N)
        assert tr.q.shape == tr.qd.shape == (k, n) and tr.u.shape == (k, l) and tr.lam.shape == (k, m)
        assert tr.status.shape == (k,) and np.all(np.asarray(tr.status) == 0)
        assert tr.constraint_error.shape == (k, m)
        assert tr.servo_error.shape == ((k, 0) if name == "simulate" else (k, l))
        if name.startswith("simulate"):  # no controller: nothing to saturate (issue 36)
            assert tr.saturated is None
        else:  # no bounds: all False
            assert tr.saturated.shape == (k, l) and tr.saturated.dtype == bool and not np.asarray(tr.saturated).any()
        assert isinstance(tr.stats, dict)
        assert (len(tr.stats) > 0) == (name == "inverse_dynamics"), name
    assert "coupling_rcond" in histories["inverse_dynamics"].stats


@pytest.mark.parametrize("method", ["multipliers", "discretization"])
def test_inverse_dynamics_residuals_are_sigma_and_phi(crane, ts, histories, method):
    """inverse_dynamics' servo_error and constraint_error equal sigma and phi evaluated
    independently (the user's functions called directly) at the returned q, t."""
    tr = (histories["inverse_dynamics"] if method == "multipliers" else
          jaxctc.inverse_dynamics(crane.model, crane.servo, ts[:120], crane.q0, crane.qd0,
                                  method=jaxctc.Discretization(rtol=None)))
    sigma, phi = _direct(crane, tr)
    np.testing.assert_allclose(np.asarray(tr.servo_error)[::37], sigma, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(tr.constraint_error)[::37], phi, rtol=0, atol=1e-15)
    assert float(np.max(np.abs(sigma))) < 1e-6  # the task is realised: the values are small, not zero-filled
    # the closed loop's and the simulation's residuals are the same functions of their states
    for other in ("closed_loop", "simulate_task"):
        s2, p2 = _direct(crane, histories[other])
        np.testing.assert_allclose(np.asarray(histories[other].servo_error)[::37], s2, rtol=0, atol=1e-15)
        np.testing.assert_allclose(np.asarray(histories[other].constraint_error)[::37], p2, rtol=0, atol=1e-15)


def test_inverse_dynamics_has_no_return_info(crane, ts):
    with pytest.raises(TypeError):
        jaxctc.inverse_dynamics(crane.model, crane.servo, ts[:10], crane.q0, crane.qd0, return_info=True)


def test_repr_is_a_short_summary(histories):
    """A 600-sample history prints as sizes, status counts, largest errors and stats keys."""
    tr = histories["inverse_dynamics"]
    r = repr(tr)
    assert len(r) < 300, r
    assert r.startswith("Trajectory(N=600, n=6, m=1, l=4,") and "SUCCESS 600" in r, r
    assert "max |servo_error|" in r and "max |constraint_error|" in r and "coupling_rcond" in r, r
    assert len(repr(histories["simulate"])) < 300
    # traced (inside a jit): the sizes only, no values
    seen = []
    jax.jit(lambda q: seen.append(repr(dataclasses.replace(tr, q=q))) or 0)(tr.q)
    assert "traced" in seen[0] and len(seen[0]) < 300, seen[0]
    # a batch (vmap) shows its leading axes
    two = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), tr)
    assert "batch=(2,)" in repr(two) and "SUCCESS 1200" in repr(two)


def test_results_are_dataclass_pytrees(crane):
    """The results that were NamedTuples are frozen dataclass pytrees: fields by name, no tuple."""
    p = jaxctc.consistent_initial_conditions(crane.model, crane.q0, crane.qd0)
    sol = jaxctc.newton(lambda z: z**2 - 2.0, jnp.ones(1))
    cp = jaxctc.coupling(crane.model, crane.servo, crane.q0)
    lv = jaxctc.constraint_levels(crane.model, crane.q0, crane.qd0, 0.0)
    ctc = jaxctc.ctc_accelerations(crane.model, crane.servo, crane.q0, crane.qd0, 0.0)
    ctrl = jaxctc.LagrangeCTC(crane.model, crane.servo)
    out = ctrl.step(ctrl.init(crane.q0, crane.qd0, 0.0), crane.q0, crane.qd0, 0.0, 1e-3)
    for x in (p, sol, cp, lv, ctc, out):
        assert dataclasses.is_dataclass(x) and not isinstance(x, tuple), type(x)
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(x, dataclasses.fields(x)[0].name, None)
        leaves = jax.tree_util.tree_leaves(x)
        assert leaves and all(isinstance(v, jax.Array) for v in leaves), type(x)
    np.testing.assert_allclose(sol.z, [np.sqrt(2.0)], rtol=1e-12)
    assert int(p.status) == 0 and cp.realisation == "orthogonal" and lv.jac.shape == (1, 6)
    assert out.u.shape == (4,) and ctc.u.shape == (4,)
