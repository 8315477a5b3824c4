"""Issue 36, item 2 for the higher-order law: `DerivativeArrayCTC(..., bounds=, priority=)`.
Expected values: a hand-written relative-degree-4 law (two cars joined by a spring, the input
on the first, the task on the second), and on the shipped crane (relative degree 2 everywhere)
the bounded `LagrangeCTC`, which tests/test_bounds.py checks against hand-derived closed forms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxctc
from jaxctc import InputBounds, models

M1, M2, K, BW, T, UMAX = 1.0, 1.0, 4.0, 4.0, 2.0, 1.5


def _cars():
    """m1 x1'' + k (x1 - x2) = u, m2 x2'' - k (x1 - x2) = 0 (M q'' + C = H u)."""
    forces = lambda q, qd, t, p: K * jnp.array([q[0] - q[1], q[1] - q[0]])  # noqa: E731
    return jaxctc.Model(mass=jnp.diag(jnp.array([M1, M2])), forces=forces, inputs=jnp.array([[1.0], [0.0]]))


def _servo():
    """x2 follows a rest-to-rest move 0 -> 1 in T seconds (9th-order smoothstep)."""
    return jaxctc.ServoConstraint.output(lambda q, p: q[1:], lambda t, p: jnp.atleast_1d(models.smoothstep9(t / T)))


def _u_star(q, qd, ts):
    """The unbounded law by hand, per sample: with e = x2 - p, x2'' = (k/m2)(x1 - x2),
    x2''' = (k/m2)(x1' - x2'), x2'''' = (k/m2)(x1'' - x2'') and x1'' = (u - k (x1 - x2)) / m1, the law
    e'''' + 4 b e''' + 6 b^2 e'' + 4 b^3 e' + b^4 e = 0 ((s + b)^4, the default gains) solved for u.
    p and its derivatives: the reference's smoothstep differentiated by jax.grad (the task's own
    definition, not the controller's array)."""
    d = [lambda tt: models.smoothstep9(tt / T)]
    for _ in range(4):
        d.append(jax.grad(d[-1]))
    p = [np.asarray(jax.vmap(f)(jnp.asarray(ts))) for f in d]
    q, qd = np.asarray(q), np.asarray(qd)
    x1, x2, v1, v2 = q[:, 0], q[:, 1], qd[:, 0], qd[:, 1]
    w = K / M2
    x2dd, x2ddd = w * (x1 - x2), w * (v1 - v2)
    e = [x2 - p[0], v2 - p[1], x2dd - p[2], x2ddd - p[3]]
    e4 = -(4 * BW * e[3] + 6 * BW**2 * e[2] + 4 * BW**3 * e[1] + BW**4 * e[0])
    x1dd = (e4 + p[4]) / w + x2dd  # x2'''' = w (x1'' - x2'')
    return M1 * x1dd + K * (x1 - x2)


def test_relative_degree_4_bounded_law_by_hand():
    """closed_loop with DerivativeArrayCTC(bounds=InputBounds(-UMAX, UMAX)): at every sample of
    the rollout the applied force is the hand-written unbounded law clipped to the box (one input:
    the box least squares of an affine scalar law is the clip), saturated exactly where the law
    leaves the box, and the limit binds for a while (the same move unbounded needs |u| > UMAX)."""
    model, servo = _cars(), _servo()
    ts = jnp.arange(0.0, 3.0, 0.01)
    q0 = qd0 = jnp.zeros(2)
    ctl = jaxctc.DerivativeArrayCTC(model, servo, bandwidth=BW, relative_degree=(4,), bounds=InputBounds(-UMAX, UMAX))
    tr = jaxctc.closed_loop(model, ctl, q0, qd0, ts)
    assert np.all(np.asarray(tr.status) == 0)
    u_star = _u_star(tr.q, tr.qd, ts)
    np.testing.assert_allclose(np.asarray(tr.u[:, 0]), np.clip(u_star, -UMAX, UMAX), rtol=0, atol=1e-7)
    sat = np.asarray(tr.saturated[:, 0])
    np.testing.assert_array_equal(sat, np.abs(u_star) > UMAX)
    assert sat.any() and not sat.all()
    free = jaxctc.closed_loop(model, jaxctc.DerivativeArrayCTC(model, servo, bandwidth=BW, relative_degree=(4,)),
                              q0, qd0, ts)
    assert float(jnp.max(jnp.abs(free.u))) > UMAX and not np.asarray(free.saturated).any()


def test_gradient_through_saturation_matches_central_differences():
    """d/d(bandwidth, bound) of the integrated squared servo error of the saturating cars run:
    finite and equal to central differences (step 1e-5) to 1e-6 relative (this grid's samples stay
    away from the switching points: no sample has |u*| within the step's effect of the bound)."""
    model, servo = _cars(), _servo()
    ts = jnp.arange(0.0, 3.0, 0.01)

    def loss(bw, umax):
        c = jaxctc.DerivativeArrayCTC(model, servo, bandwidth=bw, relative_degree=(4,), bounds=InputBounds(-umax, umax))
        tr = jaxctc.closed_loop(model, c, jnp.zeros(2), jnp.zeros(2), ts, throw=False)
        return jnp.sum(tr.servo_error**2) * 0.01

    g = jax.grad(loss, argnums=(0, 1))(jnp.asarray(BW), jnp.asarray(UMAX))
    e = 1e-5
    fd = ((loss(BW + e, UMAX) - loss(BW - e, UMAX)) / (2 * e), (loss(BW, UMAX + e) - loss(BW, UMAX - e)) / (2 * e))
    assert all(np.isfinite(float(x)) for x in g) and float(g[1]) != 0.0  # the bound matters
    np.testing.assert_allclose(np.asarray(g), np.asarray(fd), rtol=1e-6)


@pytest.fixture(scope="module")
def crane_fast():
    crane = models.get("crane")
    p = dict(crane.servo.params)
    fast = crane.servo.replace(params={**p, "target": jnp.array([0.0, -2.3, 0.5, 0.0]), "T": jnp.asarray(0.6)})
    return crane, fast


@pytest.mark.parametrize("priority", [None, (1, 0, 2, 3)])
def test_crane_relative_degree_2_equals_bounded_lagrange(crane_fast, priority):
    """The crane's laws are of relative degree 2: the bounded derivative-array step is the bounded
    LagrangeCTC step (same gains: (s + 10)^2 = s^2 + 20 s + 100 is K_alpha = 20, K_beta = 100;
    Baumgarte alpha = beta = 10 both), on the fast drop that holds cables at 0, with and without a
    priority; the unbounded rollouts agree too (to the Gauss-Newton tolerance)."""
    crane, fast = crane_fast
    ts = jnp.arange(0.0, 1.0, 0.01)
    lag = jaxctc.LagrangeCTC(crane.model, fast, bounds="model", priority=priority)
    da = jaxctc.DerivativeArrayCTC(crane.model, fast, bandwidth=10.0, relative_degree=(2, 2, 2, 2), bounds="model",
                                   priority=priority)
    a = jaxctc.closed_loop(crane.model, lag, crane.q0, crane.qd0, ts, throw=False)
    b = jaxctc.closed_loop(crane.model, da, crane.q0, crane.qd0, ts, throw=False)
    assert np.asarray(a.saturated).any()
    np.testing.assert_array_equal(np.asarray(b.saturated), np.asarray(a.saturated))
    np.testing.assert_allclose(np.asarray(b.u), np.asarray(a.u), rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(b.q), np.asarray(a.q), rtol=0, atol=1e-8)
    assert float(jnp.min(b.u[:, :3])) >= -1e-12 and np.all(np.asarray(b.status) == 0)


def test_no_active_bound_agrees_in_session(crane_fast):
    """With bounds that never bind, each compiled bounded step at the unbounded rollout's states
    returns the unbounded u^(0) (to 1e-12 here: this session builds at LLVM's lowest level, which
    may order a few operations of a changed program differently; bit for bit in a fresh process:
    the next test) and marks nothing."""
    crane, _ = crane_fast
    ts = jnp.arange(0.0, 0.2, 0.01)
    free = jaxctc.DerivativeArrayCTC(crane.model, crane.servo, bandwidth=10.0, relative_degree=(2, 2, 2, 2))
    wide = jaxctc.DerivativeArrayCTC(crane.model, crane.servo, bandwidth=10.0, relative_degree=(2, 2, 2, 2),
                                     bounds=InputBounds(-1e6, 1e6))
    tr = jaxctc.closed_loop(crane.model, free, crane.q0, crane.qd0, ts)
    f = jax.jit(lambda s, q, qd, t: free.step(s, q, qd, t, 0.01))
    g = jax.jit(lambda s, q, qd, t: wide.step(s, q, qd, t, 0.01))
    s_f = s_g = free.init(crane.q0, crane.qd0, 0.0)
    for k in range(len(ts)):
        o_f, o_g = f(s_f, tr.q[k], tr.qd[k], ts[k]), g(s_g, tr.q[k], tr.qd[k], ts[k])
        np.testing.assert_allclose(np.asarray(o_g.u), np.asarray(o_f.u), rtol=1e-12, atol=1e-12)
        assert not bool(jnp.any(o_g.saturated))
        s_f, s_g = o_f.state, o_g.state


_BITWISE_PROGRAM = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jaxctc
sys.path.insert(0, "tests")
from test_bounds_derivative_array import _cars, _servo, BW
model, servo = _cars(), _servo()
ts = jnp.arange(0.0, 3.0, 0.01)
run = lambda b: jaxctc.closed_loop(model, jaxctc.DerivativeArrayCTC(model, servo, bandwidth=BW, relative_degree=(4,),
                                   bounds=b), jnp.zeros(2), jnp.zeros(2), ts)
a, b = run(None), run(jaxctc.InputBounds(-1e3, 1e3))
print(json.dumps({f: bool(jnp.array_equal(getattr(a, f), getattr(b, f))) for f in ("q", "qd", "u", "status", "servo_error")}
                 | {"none_held": not bool(b.saturated.any())}))
"""


def test_no_active_bound_is_bitwise_unbounded_rollout():
    """No bound active: the closed-loop rollout of the relative-degree-4 cars with the bounded
    DerivativeArrayCTC equals the unbounded one bit for bit (q, qd, u, status, servo_error), at the
    build level users get (a fresh process without the test session's lowest-LLVM-level flag, as
    tests/test_bounds.py does for LagrangeCTC)."""
    import json
    import os
    import pathlib
    import subprocess
    import sys

    from conftest import TEST_SESSION_XLA_FLAGS

    flags = os.environ["XLA_FLAGS"].split()
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "JAXCTC_CACHE_DIR")}
    env["XLA_FLAGS"] = " ".join(f for f in flags if not any(f.startswith(f"--{k}=") for k in TEST_SESSION_XLA_FLAGS))
    root = pathlib.Path(__file__).resolve().parents[1]
    p = subprocess.run([sys.executable, "-c", _BITWISE_PROGRAM], env=env, capture_output=True, text=True, timeout=300,
                       cwd=root)
    assert p.returncode == 0, p.stderr[-3000:]
    result = json.loads(p.stdout.strip().splitlines()[-1])
    assert len(result) == 6 and all(result.values()), result


def test_bounds_arguments_checked():
    model, servo = _cars(), _servo()
    ctl = jaxctc.DerivativeArrayCTC(model, servo, relative_degree=(4,), bounds=InputBounds([0.0, 0.0], 1.0))
    with pytest.raises(ValueError, match=r"DerivativeArrayCTC: argument 'bounds' \('lower'\) must have l = 1"):
        ctl.check(jnp.zeros(2), jnp.zeros(2))
    with pytest.raises(TypeError, match="'bounds' must be None"):
        jaxctc.DerivativeArrayCTC(model, servo, bounds=(0.0, 1.0))
