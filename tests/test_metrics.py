"""The per-task metrics of `jaxctc.evaluate` (jaxctc/_evaluate.py, METRICS) on hand-made Trajectories.

Each Trajectory below is built by hand with a servo error whose norm is known in closed form at
every sample, so the expected metric values are written down directly (no simulation, no jit:
the metric functions run eagerly on a few samples).
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import jaxctc
import jaxctc.models
from jaxctc._batch.evaluate import DEFAULT_SETTLE_TOL, METRICS, motion_end
from jaxctc import Trajectory

DT = 0.1
N = 11  # t = 0, 0.1, ..., 1.0


def rollout(servo_error, *, u=None, status=None, constraint_error=None):
    """A Trajectory on t = k DT with the given (N, l) servo error (the other fields: zeros)."""
    e = jnp.asarray(servo_error, jnp.float64)
    n = e.shape[0]
    t = jnp.arange(n, dtype=jnp.float64) * DT
    z = jnp.zeros((n, 2), jnp.float64)
    return Trajectory(t=t, q=z, qd=z, u=z if u is None else jnp.asarray(u, jnp.float64),
                      lam=jnp.zeros((n, 1), jnp.float64), servo_error=e,
                      constraint_error=(jnp.zeros((n, 1), jnp.float64) if constraint_error is None
                                        else jnp.asarray(constraint_error, jnp.float64)),
                      status=jnp.zeros((n,), jnp.int32) if status is None else jnp.asarray(status, jnp.int32))


def metric(name, r, tol=DEFAULT_SETTLE_TOL, t_end=None):
    fn = METRICS[name][0]
    return np.asarray(fn(r, tol, t_end) if getattr(fn, "motion_end", False) else fn(r, tol))


def test_default_threshold_is_shared():
    """One default threshold: evaluate's, the command line's --settle-tol and jaxctc.DEFAULT_SETTLE_TOL."""
    import inspect

    from jaxctc._cli import build_parser

    assert jaxctc.DEFAULT_SETTLE_TOL == DEFAULT_SETTLE_TOL == 0.01
    assert inspect.signature(jaxctc.evaluate).parameters["settle_tol"].default == DEFAULT_SETTLE_TOL
    for cmd in ("demo", "evaluate"):
        args = build_parser().parse_args([cmd] + (["--model", "crane"] if cmd == "evaluate" else []))
        assert args.settle_tol == DEFAULT_SETTLE_TOL


def test_settling_time_from_the_end_of_the_motion():
    """|sigma|(t) = 0.05 exp(-(t - 0.3) / 0.1) for t >= 0.3 (0 before, motion ends at T = 0.3):
    below tol = 0.01 from the first sample with exp(-(t - 0.3) / 0.1) < 0.2, i.e.
    t - 0.3 > 0.1 ln 5 = 0.161: the sample t = 0.5, so the settling time is 0.5 - 0.3 = 0.2."""
    t = np.arange(N) * DT
    norm = np.where(t >= 0.3 - 1e-12, 0.05 * np.exp(-(t - 0.3) / 0.1), 0.0)
    r = rollout(np.stack([0.6 * norm, 0.8 * norm], axis=1))  # 2-norm of (0.6, 0.8) x norm = norm
    assert 0.1 * math.log(5) == pytest.approx(0.1609, abs=1e-4)
    assert metric("settling_time", r, 0.01, 0.3) == pytest.approx(0.5 - 0.3, abs=1e-15)
    # measured from the end of the motion, not from t = 0: the same error with T = 0.2 (motion ended
    # earlier) settles 0.3 s after it; with T = 0.7 it is inside the band from T on: 0
    assert metric("settling_time", r, 0.01, 0.2) == pytest.approx(0.3, abs=1e-15)
    assert metric("settling_time", r, 0.01, 0.7) == 0.0
    # never inside the band at the last sample: inf; a NaN sample counts as outside
    assert metric("settling_time", r, 1e-9, 0.3) == np.inf
    e_nan = np.stack([0.6 * norm, 0.8 * norm], axis=1)
    e_nan[-1, 0] = np.nan
    r_nan = rollout(e_nan)
    assert metric("settling_time", r_nan, 0.01, 0.3) == np.inf


def test_motion_end_reads_the_reference_duration():
    """The end of a rest-to-rest motion is its servo params' T (the models' tasks start at t = 0)."""
    assert float(motion_end({"start": jnp.zeros(2), "target": jnp.ones(2), "T": jnp.asarray(2.5)}, 0.0)) == 2.5
    assert float(motion_end({"T": jnp.asarray([1.5])}, 0.0)) == 1.5
    assert motion_end(None, 0.25) == 0.25


def test_error_norm_metrics_closed_form():
    """sigma_k = (k, 0) / 10 for k = 0..10 (norm t): RMS = sqrt(mean t^2) = sqrt(sum k^2 / 11) / 10
    = sqrt(385 / 11) / 10; max = final = 1; per component RMS (that value, 0)."""
    t = np.arange(N) * DT
    r = rollout(np.stack([t, np.zeros(N)], axis=1), u=np.stack([np.sin(t) * 3, -2 * t], axis=1),
                constraint_error=-1e-9 * t[:, None])
    rms = math.sqrt(385 / 11) / 10
    assert metric("servo_rms", r) == pytest.approx(rms, rel=1e-15)
    np.testing.assert_allclose(metric("servo_rms_components", r), [rms, 0.0], rtol=1e-15)
    assert metric("servo_max", r) == pytest.approx(1.0, rel=1e-15)
    assert metric("servo_final", r) == pytest.approx(1.0, rel=1e-15)
    assert metric("constraint_max", r) == pytest.approx(1e-9, rel=1e-12)
    np.testing.assert_allclose(metric("u_peak", r), [3 * math.sin(1.0), 2.0], rtol=1e-15)


def test_status_metric_keeps_the_structural_cause():
    """A run whose first failing step is TANGENTIAL reports TANGENTIAL (the NaN input after it makes
    later steps NONFINITE); otherwise the worst code (DIVERGED over NONFINITE); first_failure is the
    index of the first nonzero step."""
    S = jaxctc.Status
    z = np.zeros((N, 1))
    tang = [0, S.TANGENTIAL] + [S.NONFINITE] * (N - 2)
    assert metric("status", rollout(z, status=tang)) == S.TANGENTIAL
    assert metric("first_failure", rollout(z, status=tang)) == 1
    worst = [0, 0, S.NOT_CONVERGED, S.DIVERGED] + [S.NONFINITE] * (N - 4)
    assert metric("status", rollout(z, status=worst)) == S.DIVERGED
    assert metric("first_failure", rollout(z, status=worst)) == 2
    assert metric("status", rollout(z)) == S.SUCCESS and metric("first_failure", rollout(z)) == -1


def test_evaluate_reports_tangential_as_tangential():
    """LagrangeCTC on the cart-pole's tip task (relative degree 4: sigma_q N H = 0, docs/theory.md
    section 4A): the batch status is TANGENTIAL at step 0 for every task, not the NONFINITE that the
    NaN input causes afterwards."""
    ex = jaxctc.models.get("cartpole")
    servo = ex.tasks["noncollocated"]
    tasks = jaxctc.TaskSet(q0=jnp.stack([ex.q0, ex.q0]), qd0=jnp.stack([ex.qd0, ex.qd0]))
    res = jaxctc.evaluate(jaxctc.Plant(ex.model), jaxctc.LagrangeCTC(ex.model, servo), tasks,
                          jnp.arange(4, dtype=jnp.float64) * 0.01, metrics=["servo_max"], progress=False)
    assert res["status"].tolist() == [jaxctc.Status.TANGENTIAL] * 2
    assert res["first_failure"].tolist() == [0, 0]
