"""A new inverse-dynamics method and a new controller plug in without editing jaxctc: both are
defined here, taken by the same entry points as the shipped ones, and checked against a shipped
method / controller on a problem where the two must agree (a point mass m x'' = u following
x = p(t): the exact input is m p''(t), and LagrangeCTC's law (3.31) reduces to m (p'' - k_alpha e'
- k_beta e) for this unconstrained, fully actuated model)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import jaxctc

M = 2.0


def _ref(t, p):
    return p["a"] * jnp.sin(p["w"] * t)


def point_mass():
    model = jaxctc.Model(mass=M * jnp.eye(1), forces=lambda q, qd, t, p: jnp.zeros(1, q.dtype), inputs=jnp.eye(1))
    servo = jaxctc.ServoConstraint(lambda q, t, p: q[:1] - _ref(t, p), dict(a=0.1, w=3.0))
    return model, servo


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FlatPointMass(jaxctc.InverseDynamicsMethod):
    """Toy method: the servo-constraint x - p(t) = 0 differentiated twice by autodiff, u = m p''."""

    def solve(self, model, servo, ts, q0, qd0):
        p = servo.params
        x = jax.vmap(lambda t: _ref(t, p))(ts)
        v = jax.vmap(jax.grad(lambda t: _ref(t, p)))(ts)
        a = jax.vmap(jax.grad(jax.grad(lambda t: _ref(t, p))))(ts)
        N = ts.shape[0]
        traj = jaxctc.Trajectory(t=ts, q=x[:, None], qd=v[:, None], u=M * a[:, None], lam=jnp.zeros((N, 0)),
                                 status=jnp.zeros(N, jnp.int32))
        return traj, {}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PD(jaxctc.Controller):
    """Toy controller: u = m (p'' - kd e' - kp e), e = x - p (stateless)."""

    servo: jaxctc.ServoConstraint
    kp: float = 25.0
    kd: float = 10.0

    def init(self, q0, qd0, t0):
        return ()

    def step(self, state, q, qd, t, dt):
        p = self.servo.params
        e = q[0] - _ref(t, p)
        ed = qd[0] - jax.grad(lambda s: _ref(s, p))(t)
        u = M * (jax.grad(jax.grad(lambda s: _ref(s, p)))(t) - self.kd * ed - self.kp * e)
        return jaxctc.ControlOutput(u=jnp.reshape(u, (1,)), state=state, status=jnp.zeros((), jnp.int32))


def test_toy_method_through_inverse_dynamics():
    model, servo = point_mass()
    ts = jnp.linspace(0.0, 1.0, 101)
    q0, qd0 = jnp.array([0.0]), jnp.array([0.1 * 3.0])
    mine = jaxctc.inverse_dynamics(model, servo, ts, q0, qd0, method=FlatPointMass())
    assert isinstance(mine, jaxctc.Trajectory)
    exact = -M * 0.1 * 9.0 * np.sin(3.0 * np.asarray(ts))  # m p'' by hand
    np.testing.assert_allclose(np.asarray(mine.u[:, 0]), exact, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(mine.servo_error), 0.0, atol=1e-15)  # filled in by inverse_dynamics
    # the shipped acceleration-level method integrates the stabilised loop by RK4 at h = 10 ms:
    # it agrees to its O(h^4) error (6e-6 of a 1.8 N peak here)
    shipped = jaxctc.inverse_dynamics(model, servo, ts, q0, qd0, method=jaxctc.Multipliers())
    np.testing.assert_allclose(np.asarray(shipped.u), np.asarray(mine.u), rtol=0, atol=2e-5)


def test_toy_controller_through_closed_loop_and_evaluate():
    model, servo = point_mass()
    ts = jnp.linspace(0.0, 1.0, 201)
    q0, qd0 = jnp.array([0.02]), jnp.array([0.0])
    mine = jaxctc.closed_loop(model, PD(servo), q0, qd0, ts)
    ref = jaxctc.closed_loop(model, jaxctc.LagrangeCTC(model, servo, k_alpha=10.0, k_beta=25.0), q0, qd0, ts)
    np.testing.assert_allclose(np.asarray(mine.q), np.asarray(ref.q), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(mine.u), np.asarray(ref.u), rtol=0, atol=1e-10)
    tasks = jaxctc.TaskSet(q0=jnp.stack([q0, q0 + 0.01]), qd0=jnp.zeros((2, 1)))
    res = jaxctc.evaluate(model, PD(servo), tasks, ts, progress=False)
    assert np.all(np.asarray(res.metrics["status"]) == 0)
