"""`Trajectory.summary` and `BatchResult.summary`: every number they print against numpy on the
arrays the test builds; shapes-only and traced histories give the shape lines without crashing."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxctc
from jaxctc import BatchResult, Status, Trajectory

N, n, m, l = 7, 3, 1, 2


def history(rng, status, batch=()):
    """A Trajectory of random arrays (batch axes first) with the given status array."""
    r = lambda *s: jnp.asarray(rng.standard_normal(batch + s))  # noqa: E731
    t = jnp.broadcast_to(jnp.linspace(0.0, 0.6, N), batch + (N,))
    return Trajectory(t=t, q=r(N, n), qd=r(N, n), u=r(N, l), lam=r(N, m), status=jnp.asarray(status, jnp.int32),
                      servo_error=r(N, l) * 1e-3, constraint_error=r(N, m) * 1e-9)


def value_of(text, label):
    """(value, t, step, task or None, component) of a 'worst |label|: ...' line."""
    line = next(x for x in text.splitlines() if x.startswith(f"worst |{label}|"))
    v, t, rest = re.match(r".*?: (\S+) at t = (\S+) s \((.*)\)$", line).groups()
    kv = dict(part.split(" ", 1) for part in rest.split(", "))
    return float(v), float(t), int(kv["step"]), (int(kv["task"]) if "task" in kv else None), int(kv["component"])


def test_single_history_against_numpy():
    rng = np.random.default_rng(0)
    status = [0, 0, int(Status.NOT_CONVERGED), 0, int(Status.SINGULAR), int(Status.SINGULAR), 0]
    tr = history(rng, status)
    text = tr.summary()
    lines = text.splitlines()
    assert lines[0] == f"Trajectory: N={N} steps, n={n}, m={m}, l={l}; t = 0 .. 0.6 s"
    assert lines[1] == "status: SUCCESS 4, NOT_CONVERGED 1, SINGULAR 2"
    assert lines[2] == "first failure: NOT_CONVERGED at t = 0.2 s (step 2)"
    for label, field in (("servo residual", "servo_error"), ("constraint residual", "constraint_error")):
        x = np.abs(np.asarray(getattr(tr, field)))
        k, j = np.unravel_index(np.argmax(x), x.shape)
        v, t, step, task, comp = value_of(text, label)
        assert (step, comp, task) == (k, j, None)
        assert v == pytest.approx(x[k, j], rel=1e-3) and t == pytest.approx(float(tr.t[k]), rel=1e-5)
    assert "method" not in text and lines[-1] == "stats: -"
    assert repr(tr).startswith("Trajectory(N=7, n=3, m=1, l=2, status: SUCCESS 4")  # the compact repr stays


def test_nan_is_worst_and_located():
    rng = np.random.default_rng(1)
    tr = history(rng, np.zeros(N, int))
    se = np.asarray(tr.servo_error).copy()
    se[5, 1] = se[3, 0] = np.nan
    tr = Trajectory(**{**{k: getattr(tr, k) for k in Trajectory.ARRAYS}, "servo_error": jnp.asarray(se)})
    line = next(x for x in tr.summary().splitlines() if x.startswith("worst |servo residual|"))
    assert line == "worst |servo residual|: nan (2 entries), first at t = 0.3 s (step 3, component 0)"
    assert "first failure: none" in tr.summary()


def test_batch_against_numpy():
    rng = np.random.default_rng(2)
    status = np.zeros((3, N), int)
    status[2, 4:] = int(Status.DIVERGED)
    status[1, 5] = int(Status.NONFINITE)
    tr = history(rng, status, batch=(3,))
    text = tr.summary()
    lines = text.splitlines()
    assert lines[0].startswith(f"Trajectory: N={N} steps, n={n}, m={m}, l={l}, batch=(3,) (3 histories)")
    codes, counts = np.unique(status, return_counts=True)
    assert lines[1] == "status: " + ", ".join(f"{Status(int(c)).name} {k}" for c, k in zip(codes, counts))
    assert lines[2] == "first failure: DIVERGED at t = 0.4 s (task 2, step 4); 2 of 3 histories failed"
    x = np.abs(np.asarray(tr.servo_error))
    b, k, j = np.unravel_index(np.argmax(x), x.shape)
    v, _, step, task, comp = value_of(text, "servo residual")
    assert (task, step, comp) == (b, k, j) and v == pytest.approx(x[b, k, j], rel=1e-3)
    shared = Trajectory(**{**{f: getattr(tr, f) for f in Trajectory.ARRAYS}, "t": tr.t[0]})  # one (N,) grid
    assert shared.summary().splitlines()[2] == lines[2]


def test_method_lines_from_inverse_dynamics():
    """A hand-written fully actuated Model: inverse_dynamics records the method and its reason."""
    model = jaxctc.Model(mass=jnp.eye(1), forces=lambda q, qd, t, p: jnp.zeros(1), inputs=jnp.eye(1))
    servo = jaxctc.ServoConstraint(lambda q, t, p: q - 0.1 * t**2)
    tr = jaxctc.inverse_dynamics(model, servo, jnp.linspace(0.0, 1.0, 11), jnp.zeros(1), jnp.zeros(1))
    lines = tr.summary().splitlines()
    assert f"method: {tr.stats['method']} ({tr.stats['method_reason']})" in lines
    assert lines[1] == "status: SUCCESS 11"
    x = np.abs(np.asarray(tr.servo_error))
    assert value_of(tr.summary(), "servo residual")[0] == pytest.approx(x.max(), rel=1e-3, abs=1e-300)
    assert "constraint residual|: - (no components)" in tr.summary()  # an unconstrained model: m = 0


def test_shapes_only_and_traced():
    rng = np.random.default_rng(3)
    tr = history(rng, np.zeros(N, int))
    shapes = jax.eval_shape(lambda x: x, tr)
    assert shapes.summary().splitlines()[:2] == [f"Trajectory: N={N} steps, n={n}, m={m}, l={l}",
                                                 "values: none (shapes only)"]
    seen = []

    @jax.jit
    def f(x):
        seen.append(x.summary())
        return x.t.sum()

    f(tr)
    assert seen[0].splitlines()[1].startswith("values: traced")
    seen.clear()

    def g(x):
        seen.append(x.summary())
        return x.t.sum()

    jax.vmap(g)(jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), tr))  # per-history shapes under vmap
    assert seen[0].splitlines()[:2] == [f"Trajectory: N={N} steps, n={n}, m={m}, l={l}",
                                        "values: traced (summary() outside jit gives statuses and residuals)"]


def test_batch_result_summary_against_numpy():
    rng = np.random.default_rng(4)
    B, ts = 6, np.linspace(0.0, 1.0, 11)
    status = np.array([0, 0, int(Status.DIVERGED), 0, int(Status.SINGULAR), 0], np.int32)
    first = np.array([-1, -1, 7, -1, 3, -1], np.int32)
    servo_max = rng.uniform(1e-4, 1e-2, B)
    servo_max[2] = np.nan  # a diverged task: NaN counts as worst
    constraint_max = rng.uniform(1e-10, 1e-8, B)
    res = BatchResult(metrics={"status": status, "first_failure": first, "servo_max": servo_max,
                               "constraint_max": constraint_max}, ts=ts, meta={"model": "mine"})
    lines = res.summary().splitlines()
    assert lines[0] == f"{B} tasks x 11 steps, t = 0 .. 1 s, mine / ?"
    assert lines[1] == "status: SUCCESS 4, SINGULAR 1, DIVERGED 1"
    assert lines[2] == "first failure: task 4 at step 3 (t = 0.3 s) (task status SINGULAR); 2 of 6 tasks failed"
    assert lines[3] == "worst servo residual |sigma|: nan (task 2, all tasks)"
    j = int(np.argmax(constraint_max))
    assert lines[4] == f"worst constraint residual |phi|: {constraint_max[j]:.3e} (task {j}, all tasks)"
    ok = status == 0
    row = next(x for x in lines if x.startswith("servo_max"))
    assert [float(v) for v in row.split()[1:]] == pytest.approx(
        np.quantile(servo_max[ok], (0, 0.5, 0.9, 0.99, 1), method="nearest"), rel=1e-3)
