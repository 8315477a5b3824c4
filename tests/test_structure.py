"""The shape of the API (docs/theory.md, sections 4 and 5): method objects and controllers plug in
without editing `inverse_dynamics` or `closed_loop`; `throw=True` raises `SolverError` eagerly and
from a jitted call; old method strings stay shorthands for the default objects."""

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxctc
from jaxctc import models

from models_for_tests import pendulum


@pytest.fixture(scope="module")
def crane():
    return models.get("crane")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class HoldStill(jaxctc.InverseDynamicsMethod):
    """A toy method defined here: the static inputs of the model at q0, held along the grid."""

    scale: float = 1.0
    needs_consistent_start: ClassVar[bool] = False

    def solve(self, model, servo, ts, q0, qd0):
        A = jax.jacfwd(model.phi)(q0, ts[0])
        K = jnp.concatenate([A.T, -model.H(q0)], axis=1)
        y = jnp.linalg.lstsq(K, -model.C(q0, qd0, ts[0]))[0]
        N, m = ts.shape[0], A.shape[0]
        rep = lambda x: jnp.broadcast_to(x, (N,) + x.shape)  # noqa: E731
        traj = jaxctc.Trajectory(t=ts, q=rep(q0), qd=rep(qd0), u=self.scale * rep(y[m:]), lam=rep(y[:m]),
                                 status=jnp.zeros(N, jnp.int32))
        return traj, {"calls": jnp.ones(N)}


def test_toy_method_plugs_in(crane):
    """A method object defined in the test runs through inverse_dynamics (validation, stats, throw)."""
    ts = jnp.linspace(0.0, 0.1, 5)
    tr = jaxctc.inverse_dynamics(crane.model, crane.servo, ts, crane.q0, crane.qd0, method=HoldStill(scale=2.0))
    # independent check: static equilibrium of (3.1) with q'' = 0: A^T lam - H u = -C
    A = jax.jacfwd(crane.model.phi)(crane.q0, 0.0)
    resid = A.T @ tr.lam[0] - crane.model.H(crane.q0) @ (tr.u[0] / 2.0) + crane.model.C(crane.q0, crane.qd0, 0.0)
    assert float(jnp.max(jnp.abs(resid))) < 1e-9
    assert tr.stats["calls"].shape == (5,)
    with pytest.raises(TypeError, match="unexpected keyword argument 'tol'"):  # options live on the object
        jaxctc.inverse_dynamics(crane.model, crane.servo, ts, crane.q0, crane.qd0, method=HoldStill(), tol=1.0)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CountedHoldStill(HoldStill):
    """HoldStill that counts how often its `solve` runs in Python (once per trace when jitted)."""

    calls: ClassVar[list] = []

    def solve(self, model, servo, ts, q0, qd0):
        CountedHoldStill.calls.append(1)
        return super().solve(model, servo, ts, q0, qd0)


def test_inverse_dynamics_compiles_once_per_configuration(crane):
    """A second eager inverse_dynamics with another grid, start and scale (same shapes) reuses the
    compiled solve: one jit per configuration (the method's static fields, the model, the task),
    so `solve` is traced once; a method that is no registered pytree runs eagerly every time."""
    runs = [jaxctc.inverse_dynamics(crane.model, crane.servo, jnp.linspace(t0, t0 + 0.1, 5), crane.q0 + dq, crane.qd0,
                                    method=CountedHoldStill(scale=scale))
            for t0, dq, scale in ((0.0, 0.0, 1.0), (0.5, 1e-3, 2.0))]
    assert len(CountedHoldStill.calls) == 1
    assert not np.allclose(runs[0].u, runs[1].u)  # the second call used its own start and scale
    # a method whose only leaf is an array (not mistaken for a non-pytree method)
    per_input = jaxctc.inverse_dynamics(crane.model, crane.servo, jnp.linspace(0.5, 0.6, 5), crane.q0 + 1e-3,
                                        crane.qd0, method=CountedHoldStill(scale=np.full(4, 2.0)))
    np.testing.assert_array_equal(np.asarray(per_input.u), np.asarray(runs[1].u))
    assert len(CountedHoldStill.calls) == 2

    class Plain(jaxctc.InverseDynamicsMethod):  # not a registered pytree: solved eagerly
        needs_consistent_start: ClassVar[bool] = False

        def solve(self, model, servo, ts, q0, qd0):
            return CountedHoldStill(scale=2.0).solve(model, servo, ts, q0, qd0)

    for _ in range(2):
        tr = jaxctc.inverse_dynamics(crane.model, crane.servo, jnp.linspace(0.5, 0.6, 5), crane.q0 + 1e-3, crane.qd0,
                                     method=Plain())
    np.testing.assert_allclose(np.asarray(tr.u), np.asarray(runs[1].u), rtol=1e-12)
    assert len(CountedHoldStill.calls) == 4


def test_discretization_prepare_finds_input_degrees(crane):
    """`Discretization.prepare` fills `input_degrees` from the concrete start (acceleration level
    for the crane's four inputs: its coupling matrix is regular); given ones are kept; a wrong
    shape is an error naming the option."""
    m = jaxctc.Discretization().prepare(crane.model, crane.servo, jnp.zeros(3), crane.q0, crane.qd0)
    assert np.asarray(m.input_degrees).tolist() == [2, 2, 2, 2]
    assert jaxctc.Discretization(input_degrees=(4, 2, 2, 2)).prepare(
        crane.model, crane.servo, jnp.zeros(3), crane.q0, crane.qd0).input_degrees == (4, 2, 2, 2)
    with pytest.raises(ValueError, match=r"'input_degrees' must have shape \(4,\).*got \(2,\)"):
        jaxctc.inverse_dynamics(crane.model, crane.servo, jnp.linspace(0.0, 0.1, 5), crane.q0, crane.qd0,
                                method=jaxctc.Discretization(input_degrees=(2, 2)))


def test_method_strings_refused(crane):
    """inverse_dynamics takes only method objects: a name, the class or a keyword option is a
    TypeError naming the argument and the four method classes; without a method the shared rule
    chooses (Multipliers() for the crane's orthogonal, underactuated task; it was Discretization()
    before the rule: tests/test_auto.py)."""
    ts = jnp.linspace(0.0, 0.05, 6)
    args = (crane.model, crane.servo, ts, crane.q0, crane.qd0)
    classes = r"\(jaxctc\.Multipliers\(\), jaxctc\.Discretization\(\), jaxctc\.DerivativeArray\(\), jaxctc\.FullyActuated\(\)\)"
    with pytest.raises(TypeError, match=r"inverse_dynamics: argument 'method' must be an InverseDynamicsMethod object "
                                        + classes + r", got the string 'multipliers'"):
        jaxctc.inverse_dynamics(*args, method="multipliers")
    with pytest.raises(TypeError, match=r"got the class Multipliers \(call it: Multipliers\(\)\)"):
        jaxctc.inverse_dynamics(*args, method=jaxctc.Multipliers)
    with pytest.raises(TypeError, match="k_alpha"):  # no **options any more
        jaxctc.inverse_dynamics(*args, method=jaxctc.Multipliers(), k_alpha=5.0)
    a = jaxctc.inverse_dynamics(*args, throw=False)
    b = jaxctc.inverse_dynamics(*args, jaxctc.Multipliers(), throw=False)  # method may be positional
    np.testing.assert_array_equal(np.asarray(a.u), np.asarray(b.u))
    assert a.stats["method"] == b.stats["method"] == "Multipliers" and "orthogonal" in a.stats["method_reason"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PD(jaxctc.Controller):
    """A toy controller defined here: u = -kp x - kd x' on the pendulum's horizontal coordinate
    (the task sigma = x), with an integer sample counter as its state."""

    servo: jaxctc.ServoConstraint
    kp: float = 50.0
    kd: float = 10.0

    def init(self, q0, qd0, t0):
        return jnp.asarray(0)

    def step(self, state, q, qd, t, dt):
        u = jnp.stack([-self.kp * q[0] - self.kd * qd[0]])
        return jaxctc.ControlOutput(u, state + 1, jnp.asarray(0, jnp.int32))


def test_toy_controller_plugs_in():
    """A controller defined in the test runs in closed_loop; with u = -kp x - kd x' the pendulum
    released at 0.1 rad settles (checked against the same law applied by hand through simulate)."""
    model = pendulum(m=1.0, L=1.0)
    q0 = jnp.array([jnp.sin(0.1), -jnp.cos(0.1)])
    ctrl = PD(jaxctc.ServoConstraint(lambda q, t, p: q[:1]))
    ts = jnp.linspace(0.0, 2.0, 201)
    r = jaxctc.closed_loop(model, ctrl, q0, jnp.zeros(2), ts, substeps=2)
    # the same zero-order-hold input sequence through simulate gives the same states
    tr = jaxctc.simulate(model, q0, jnp.zeros(2), ts, r.u, substeps=2)
    np.testing.assert_allclose(np.asarray(tr.q), np.asarray(r.q), atol=1e-12)
    assert abs(float(r.q[-1, 0])) < 0.1 * float(q0[0])
    with pytest.raises(TypeError, match="must be a jaxctc.Controller"):
        jaxctc.closed_loop(model, object(), q0, jnp.zeros(2), ts)


def test_solver_error_from_jit(crane):
    """throw=True: the eager call raises SolverError; under a plain `jax.jit` of the caller's the
    same message (status, first failing step) arrives inside JAX's runtime error."""
    trolley = models.get("trolley_crane")
    ts = jnp.linspace(0.0, 0.05, 6)

    def run(q0):
        return jaxctc.inverse_dynamics(trolley.model, trolley.servo, ts, q0, trolley.qd0, method=jaxctc.Multipliers()).u

    with pytest.raises(jaxctc.SolverError) as eager:
        run(trolley.q0)
    assert eager.value.status == jaxctc.Status.TANGENTIAL and eager.value.index == (0,)
    with pytest.raises(jax.errors.JaxRuntimeError, match=r"failed at step 0: TANGENTIAL"):
        jax.jit(run)(trolley.q0).block_until_ready()


def test_formulation_objects(crane):
    """Forward-dynamics formulations are objects (the four give the same q''); a name, the class or
    anything else is a TypeError naming the argument and the classes, in forward_dynamics, simulate
    and Plant."""
    q, qd = crane.q0, crane.qd0 + 0.1
    u = jnp.ones(4)
    ref = jaxctc.forward_dynamics(crane.model, q, qd, 0.0, u)[0]  # default HyperMatrix()
    for obj in (jaxctc.HyperMatrix(), jaxctc.Projection(), jaxctc.WeightedProjection(), jaxctc.ClosedFormMultipliers()):
        a = jaxctc.forward_dynamics(crane.model, q, qd, 0.0, u, method=obj)[0]
        np.testing.assert_allclose(np.asarray(a), np.asarray(ref), rtol=1e-9, atol=1e-9)
    assert jaxctc.Plant(crane.model).method == jaxctc.HyperMatrix()
    classes = (r"\(jaxctc\.HyperMatrix\(\), jaxctc\.ClosedFormMultipliers\(\), jaxctc\.Projection\(\), "
               r"jaxctc\.WeightedProjection\(\)\)")
    for where, call in [
        ("forward_dynamics", lambda m: jaxctc.forward_dynamics(crane.model, q, qd, 0.0, u, method=m)),
        ("simulate", lambda m: jaxctc.simulate(crane.model, crane.q0, crane.qd0, jnp.linspace(0.0, 0.01, 3), u, method=m)),
        ("Plant", lambda m: jaxctc.Plant(crane.model, method=m)),
    ]:
        with pytest.raises(TypeError, match=rf"{where}: argument 'method' must be a Formulation object {classes}, "
                                            r"got the string 'hypermatrix'"):
            call("hypermatrix")
        with pytest.raises(TypeError, match=r"got the class Projection \(call it: Projection\(\)\)"):
            call(jaxctc.Projection)


def test_public_modules_not_shadowed():
    """Implementation modules are private; the public names are functions, the public submodules
    are models, natural and plot."""
    import importlib
    import types

    assert callable(jaxctc.tune) and callable(jaxctc.evaluate) and callable(jaxctc.simulate)
    for name in ("models", "natural", "plot"):
        assert isinstance(getattr(jaxctc, name), types.ModuleType)
    for name in jaxctc.__all__:
        assert not name.startswith("_")
        obj = getattr(jaxctc, name)
        if isinstance(obj, types.ModuleType):
            assert name in ("models", "natural", "plot")
    assert importlib.import_module("jaxctc._batch.tune").tune is jaxctc.tune


def test_compiler_options_top_level_only(monkeypatch):
    """jaxctc's programs compile with `jaxctc.COMPILER_OPTIONS` at top level (checked on the traced
    jit's parameters), not when nested in a caller's trace (JAX refuses options there: the call
    under `jax.jit` below would raise); an option the user sets in XLA_FLAGS wins, an option XLA
    does not know is dropped, and JAXCTC_XLA_DEFAULTS=1 turns them off."""
    from jaxctc import _config

    def options_of(f, *args):
        return dict(f.trace(*args)._params["compiler_options_kvs"])

    def fresh(env, flags, known=jaxctc.COMPILER_OPTIONS):
        _config._options_in_force.cache_clear()
        monkeypatch.setattr(_config, "COMPILER_OPTIONS", dict(known))
        monkeypatch.setenv("XLA_FLAGS", flags)
        monkeypatch.setenv(_config.XLA_DEFAULTS_ENV_VAR, env)
        return _config.compiler_options()

    try:
        assert fresh("", "") == {"xla_cpu_use_fusion_emitters": False} == jaxctc.COMPILER_OPTIONS
        f = _config.jit(lambda x: 2.0 * x)
        assert options_of(f, 1.0) == jaxctc.COMPILER_OPTIONS
        assert float(jax.jit(lambda x: f(x) + 1.0)(1.0)) == 3.0  # nested: the caller's options
        assert float(jax.jit(lambda: f(1.0))()) == 2.0  # nested with concrete arguments
        assert float(jax.grad(lambda x: f(x))(1.0)) == 2.0
        assert fresh("", "--xla_cpu_use_fusion_emitters=true") == {}
        assert fresh("1", "") == {}
        assert fresh("", "", known={"xla_cpu_no_such_option": True, **jaxctc.COMPILER_OPTIONS}) == jaxctc.COMPILER_OPTIONS
        assert options_of(_config.jit(lambda x: 3.0 * x), 1.0) == jaxctc.COMPILER_OPTIONS
    finally:
        _config._options_in_force.cache_clear()  # found again at the next compile, outside this test


_BUILD_LEVEL_PROGRAMS = '''
import json
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
import jaxctc
from jaxctc import models
out = {}
crane, tc = models.get("crane"), models.get("trolley_crane")
ts = jnp.linspace(0.0, 0.3, 31)
plant = crane.model.replace(params={**crane.model.params, "m_P2": 1.1})
def loss(kb):  # a closed loop (LagrangeCTC, RK4 plant) and its derivative in a gain: one program
    c = jaxctc.LagrangeCTC(crane.model, crane.servo, k_alpha=10.0, k_beta=kb)
    roll = jaxctc.closed_loop(plant, c, crane.q0, crane.qd0, ts, substeps=2, throw=False)
    return jaxctc.tracking_loss(roll), roll.u
(_, out["closed_loop_u"]), out["gradient"] = jax.jit(jax.value_and_grad(loss, has_aux=True))(25.0)
out["discretization_u"] = jaxctc.inverse_dynamics(tc.model, tc.servo, jnp.arange(21.0) * 0.004, tc.q0, tc.qd0,
                                                  throw=False).u  # Newton solves, the accuracy monitor
result = {k: np.asarray(v).tolist() for k, v in out.items()}
'''


@pytest.mark.slow
def test_test_session_build_level_changes_no_result():
    """The test session builds its programs at XLA's lowest backend optimisation level
    (tests/conftest.py, for build time); users get XLA's default.  The same programs (a closed
    loop and its gradient in a gain, the default inverse dynamics) built at the
    default level in a fresh process give the same numbers to 1e-12 relative (XLA applies no
    fast-math at any level: only the order of a few floating-point operations may differ; measured
    1e-15 to 1e-13)."""
    import json
    import os
    import subprocess
    import sys

    from conftest import TEST_SESSION_XLA_FLAGS

    flags = os.environ["XLA_FLAGS"].split()
    assert all(any(f.startswith(f"--{k}=") for f in flags) for k in TEST_SESSION_XLA_FLAGS)
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "JAXCTC_CACHE_DIR")}
    env["XLA_FLAGS"] = " ".join(f for f in flags if not any(f.startswith(f"--{k}=") for k in TEST_SESSION_XLA_FLAGS))
    code = _BUILD_LEVEL_PROGRAMS + "\nprint(json.dumps(result))\n"
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    default_level = json.loads(p.stdout.strip().splitlines()[-1])
    scope = {}
    exec(_BUILD_LEVEL_PROGRAMS, scope)  # here: the test session's level
    session_level = scope["result"]
    assert set(default_level) == set(session_level)
    for name in session_level:
        a, b = np.asarray(session_level[name]), np.asarray(default_level[name])
        assert a.shape == b.shape and np.all(np.isfinite(a)), name
        assert np.max(np.abs(a - b)) <= 1e-12 * max(np.max(np.abs(b)), 1e-300), (name, np.max(np.abs(a - b)))


def test_jet_nan_falls_back_to_jvp():
    """A task through arctan2 at x = 0 (a pendulum hanging straight down): JAX's jet rule for
    arctan2 gives NaN there although the function is smooth, which made the default mode="jet"
    report "see no input"; task_structure then takes nested jvp.  Expected by hand: the angle of a
    pendulum pushed horizontally is a relative-degree-2 output (its input reaches theta'')."""
    import jax.numpy as jnp
    import numpy as np
    from jax.experimental import jet

    import jaxctc

    L = 0.4
    q0 = jnp.array([0.0, -L])
    _, (series,) = jet.jet(lambda x: jnp.arctan2(x[1], x[0]), (q0,), ((jnp.array([1.0, 0.0]),),))
    assert not np.all(np.isfinite(np.asarray(series)))  # the cause: still NaN in JAX's rule?
    model = jaxctc.Model(jnp.eye(2), lambda q, qd, t, p: jnp.array([0.0, 9.81]), jnp.array([[1.0], [0.0]]),
                         lambda q, t, p: jnp.array([q @ q - L * L]))
    servo = jaxctc.ServoConstraint(lambda q, t, p: jnp.array([jnp.arctan2(q[1], q[0]) + jnp.pi / 2 - 0.1 * t]))
    ts = jaxctc.task_structure(model, servo, q0, jnp.zeros(2), 0.0)
    assert tuple(ts.relative_degree) == (2,)
