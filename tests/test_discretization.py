"""Direct discretization (docs/theory.md, section 4B): BE and BDF2 convergence against the trolley
crane's closed-form (flat) inputs, the accuracy monitor, and DiscretizationCTC's sample time.

Expected values: `jaxctc.models.trolley_crane.exact_inputs`, derived by hand from differential
flatness (the load position is a flat output), independent of any discretisation.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxctc
from jaxctc import models

from models_for_tests import record_transformed_bodies

HORIZON = 1.2  # the reference moves on [0, 1] s (T = 1) and rests after


@pytest.fixture(scope="module")
def trolley():
    return models.get("trolley_crane", T=1.0, t_final=HORIZON)


@pytest.fixture(scope="module")
def runs(trolley):
    """Inverse dynamics by BE and BDF2 at steps 16 ms ... 0.25 ms: (h, ts, u, exact u, status) on
    [0, HORIZON].

    Every step runs on a grid of the same length (that of 0.25 ms over HORIZON; at 16 ms it
    reaches 77 s, the load at rest after t = 1 s), so each scheme compiles once instead of once
    per step; the samples on [0, HORIZON] are kept.  The methods are causal, so their inputs
    there are those of the short grid (measured: bitwise equal); the accuracy monitor sees the
    longer grid's samples around the cut and its peak over the longer grid, so a few statuses
    differ from a run on [0, HORIZON] alone: each is still the monitor's verdict on that sample."""
    exact = jax.jit(jax.vmap(lambda t: trolley.extras["exact_inputs"](t, trolley.model.params, trolley.servo.params)))
    n_grid = int(round(HORIZON / 2.5e-4)) + 1
    out = {}
    for scheme in ("be", "bdf2"):
        f = jax.jit(lambda ts, m=jaxctc.Discretization(scheme=scheme): jaxctc.inverse_dynamics(
            trolley.model, trolley.servo, ts, trolley.q0, trolley.qd0, method=m, throw=False))
        for h in (16e-3, 8e-3, 4e-3, 2e-3, 1e-3, 5e-4, 2.5e-4):
            n = int(round(HORIZON / h)) + 1
            grid = jnp.arange(n_grid, dtype=float) * h
            tr = f(grid)
            # the exact inputs on the same long grid, cut likewise (pointwise in t: one compile; measured
            # equal to those of the short grid to 1e-16 of the peak)
            out[scheme, h] = (np.asarray(grid)[:n], np.asarray(tr.u)[:n], np.asarray(exact(grid))[:n],
                              np.asarray(tr.status)[:n])
    return out


def _rel_error(u, ue):
    return np.abs(u - ue) / np.max(np.abs(ue), axis=0)


def _far_from_kinks(ts, width=0.05):
    """Samples more than `width` from the reference's kinks at t = 0 and t = T = 1 s, where the
    C^4 smoothstep's 5th derivative jumps (the input's derivative jumps there, and any scheme of
    order > 1 is locally first order)."""
    return (ts > width) & (np.abs(ts - 1.0) > width) & (ts < HORIZON - width)


def test_be_first_order(runs):
    """Aligned backward Euler: max input error over the whole grid falls like h (order >= 0.9)
    from 16 ms to 2 ms, where round-off does not yet matter."""
    errs = [np.max(_rel_error(*runs["be", h][1:3]), axis=0) for h in (16e-3, 8e-3, 4e-3, 2e-3)]
    orders = np.log2(np.asarray(errs[:-1]) / np.asarray(errs[1:]))
    print("BE errors (F, T):", errs, "orders:", orders)
    assert np.all(orders >= 0.9)


def test_bdf2_second_order(runs):
    """BDF2: input error away from the reference's kinks falls like h^2 (order >= 1.8) from 16 ms
    to 2 ms; near the kinks it is first order (measured, printed)."""
    errs, near = [], []
    for h in (16e-3, 8e-3, 4e-3, 2e-3):
        ts, u, ue, _ = runs["bdf2", h]
        e = _rel_error(u, ue)
        errs.append(np.max(e[_far_from_kinks(ts)], axis=0))
        near.append(np.max(e, axis=0))
    orders = np.log2(np.asarray(errs[:-1]) / np.asarray(errs[1:]))
    print("BDF2 errors away from kinks (F, T):", errs, "orders:", orders, "max incl. kinks:", near)
    assert np.all(orders >= 1.8)


def test_round_off_floor_and_monitor(runs):
    """Below ~1 ms the sampled task's round-off is amplified ~2^r/h^r: the error grows as h
    shrinks (measured here for BE from 0.5 to 0.25 ms), and the monitor says so."""
    e_05 = np.max(_rel_error(*runs["be", 5e-4][1:3]))
    e_025 = np.max(_rel_error(*runs["be", 2.5e-4][1:3]))
    assert e_025 > 3 * e_05  # the floor: smaller step, larger error
    for scheme in ("be", "bdf2"):
        st = runs[scheme, 2.5e-4][3]
        assert np.mean(st == jaxctc.Status.ACCURACY_LOST) > 0.2


@pytest.mark.parametrize("scheme", ["be", "bdf2"])
def test_no_success_with_error_above_rtol(runs, scheme):
    """At every step from 16 ms to 0.25 ms, no sample reports SUCCESS with an input error above
    rtol = 1 % of the input's peak (the monitor's default)."""
    for h in (16e-3, 8e-3, 4e-3, 2e-3, 1e-3, 5e-4, 2.5e-4):
        ts, u, ue, st = runs[scheme, h]
        bad = (np.max(_rel_error(u, ue), axis=1) > 0.01) & (st == jaxctc.Status.SUCCESS)
        assert not np.any(bad), (scheme, h, ts[bad][:5])
        assert np.all((st == 0) | (st == jaxctc.Status.ACCURACY_LOST))  # Newton itself never failed


def test_no_success_with_error_above_rtol_on_a_wild_task():
    """Two-spring chain (relative degree 6, `models_for_tests.mass_chain`: exact input by hand from
    the chain equations) whose monomial task is used on [0, 5] s, beyond its move on [1, 4] s, where
    the degree-13 polynomial grows like t^13 and some Newton solves fail: no sample claims SUCCESS
    with an error above 1 % of the exact input's peak.  (Before the monitor's peak was a lower
    bound and a step next to a failed solve lost its SUCCESS, samples with errors 1e6 x the peak
    were SUCCESS at 4 ms.)  Also: the input's relative degree by autodiff is 6 (BE lags it 3
    samples)."""
    import sys, os

    sys.path.insert(0, os.path.dirname(__file__))
    from models_for_tests import mass_chain

    from jaxctc._method.discretization import input_relative_degree, input_shifts

    model, servo, exact = mass_chain()
    e0 = exact(0.0)
    q0, qd0 = jnp.asarray(e0["q"]), jnp.asarray(e0["qd"])
    assert input_relative_degree(model, servo, q0, qd0, 0.0).tolist() == [6]
    assert np.asarray(input_shifts(model, servo, q0, qd0, 0.0)).tolist() == [3]
    f = jax.jit(lambda ts: jaxctc.inverse_dynamics(model, servo, ts, q0, qd0, method=jaxctc.Discretization(), throw=False))
    for h in (16e-3, 4e-3):
        ts = jnp.arange(int(round(5.0 / h)) + 1, dtype=float) * h
        tr = f(ts)
        ue = np.array([exact(float(t))["u"] for t in np.asarray(ts)])
        err = np.max(_rel_error(np.asarray(tr.u), ue), axis=1)
        assert not np.any((err > 0.01) & (np.asarray(tr.status) == jaxctc.Status.SUCCESS)), h


def test_trolley_input_relative_degrees(trolley):
    """Per input, by autodiff (hand derivation in test_derivative_array.test_relative_degree_trolley):
    the trolley force reaches the load at order 4, the winch (tension) at order 2."""
    from jaxctc._method.discretization import input_relative_degree

    assert input_relative_degree(trolley.model, trolley.servo, trolley.q0, trolley.qd0, 0.0).tolist() == [4, 2]


def test_monitor_off_and_success_band(runs):
    """Where the error is well below rtol (BDF2 at 2 ms away from the kinks) most samples succeed."""
    ts, u, ue, st = runs["bdf2", 2e-3]
    assert np.mean(st[_far_from_kinks(ts)] == 0) > 0.9


def test_throw_names_accuracy_lost(trolley):
    ts = jnp.arange(4801, dtype=float) * 2.5e-4
    with pytest.raises(jaxctc.SolverError, match=r"ACCURACY_LOST.*method=jaxctc\.DerivativeArray\(\)"):
        jaxctc.inverse_dynamics(trolley.model, trolley.servo, ts, trolley.q0, trolley.qd0, method=jaxctc.Discretization())


def test_bad_scheme_and_tol(trolley):
    ts = jnp.linspace(0, 0.01, 3)
    with pytest.raises(ValueError, match="'scheme' must be one of"):
        jaxctc.inverse_dynamics(trolley.model, trolley.servo, ts, trolley.q0, trolley.qd0, method=jaxctc.Discretization(scheme="rk4"))
    with pytest.raises(ValueError, match="'tol' must be a positive finite number, got nan"):
        jaxctc.inverse_dynamics(trolley.model, trolley.servo, ts, trolley.q0, trolley.qd0, method=jaxctc.Discretization(tol=float("nan")))
    with pytest.raises(ValueError, match="'max_iter' must be a positive integer, got 0"):
        jaxctc.inverse_dynamics(trolley.model, trolley.servo, ts, trolley.q0, trolley.qd0, method=jaxctc.Discretization(max_iter=0))


def test_ctc_uses_the_sample_time(trolley):
    """DiscretizationCTC with dt=None discretises over the sample time closed_loop passes; a fixed
    dt that differs from it is refused (it used to blow up silently: 1 ms model step at 10 ms
    sampling)."""
    ts = jnp.arange(31, dtype=float) * 1e-2
    ctrl = jaxctc.DiscretizationCTC(trolley.model, trolley.servo, rtol=None)
    r = jaxctc.closed_loop(trolley.model, ctrl, trolley.q0, trolley.qd0, ts, substeps=4, throw=False)
    assert np.all(np.asarray(r.status) == 0)
    assert float(jnp.max(jnp.abs(r.servo_error))) < 0.05  # PD gains 100, 20 at 10 ms on a 1 s move
    with pytest.raises(ValueError, match="'dt' = 0.001 s differs from the sample time 0.01 s"):
        jaxctc.closed_loop(trolley.model, ctrl.__class__(trolley.model, trolley.servo, dt=1e-3), trolley.q0, trolley.qd0, ts)


def _count_primitive(jaxpr, name: str) -> int:
    """Occurrences of primitive `name` in a jaxpr and all its sub-jaxprs."""
    from jax.extend.core import jaxprs_in_params

    return sum((e.primitive.name == name) + sum(_count_primitive(sub, name) for sub in jaxprs_in_params(e.params))
               for e in jaxpr.eqns)


@pytest.mark.parametrize("method, solves", [
    (jaxctc.Discretization(input_degrees=(2, 2)), 2),              # BE + embedded BDF2 monitor
    (jaxctc.Discretization(scheme="bdf2", input_degrees=(2, 2)), 2),
    (jaxctc.Discretization(rtol=None, input_degrees=(2, 2)), 1),   # BE alone
])
def test_newton_solves_in_the_program(trolley, method, solves):
    """The size of the compiled program, which its compile time follows: each Newton solve is one
    while loop (`_newton`).  BDF2's three starting solves are one scan, its one-step solve is also
    BE's first step, and the BE and BDF2 time loops are one scan with the two schemes' steps
    vmapped, so the default method holds 2 Newton solves.
    Traced only (input_degrees given, so nothing needs concrete values; they do not change the
    loops)."""
    ts = jnp.linspace(0.0, 0.05, 6)
    jaxpr = jax.make_jaxpr(lambda q0: jaxctc.inverse_dynamics(
        trolley.model, trolley.servo, ts, q0, trolley.qd0, method=method, throw=False).u)(trolley.q0)
    assert _count_primitive(jaxpr.jaxpr, "while") == solves


def test_entangle_keeps_values_and_takes_batching_and_tangents():
    """`_loops.entangle`: the same bits (signed zeros, NaN, integers), batched under vmap and with
    a tangent under jvp wherever a reference is (numerically zero: derivatives do not change)."""
    from jaxctc._numerics.loops import entangle

    init = (jnp.asarray([-0.0, 0.0, jnp.nan, 1.5]), jnp.asarray(3), jnp.asarray(True))
    out = jax.jit(lambda r: entangle(init, r))(jnp.asarray([jnp.inf, 2.0]))  # a non-finite reference too
    assert np.array_equal(np.signbit(out[0]), np.signbit(init[0]))
    np.testing.assert_array_equal(out[0], init[0])
    assert out[1].dtype == init[1].dtype and int(out[1]) == 3 and bool(out[2])
    batched = jax.vmap(lambda r: entangle(init, r))(jnp.arange(3.0))
    assert batched[0].shape == (3, 4) and batched[1].shape == (3,) and batched[2].shape == (3,)
    _, tangent = jax.jvp(lambda r: entangle(init[0], r), (2.0,), (1.0,))
    np.testing.assert_array_equal(tangent, np.zeros(4))
    assert entangle(init, jnp.arange(3)) is init  # no floating reference: nothing to take


def test_vmapped_loops_batch_each_body_once(trolley, monkeypatch):
    """Under vmap JAX finds which loop carries are batched by a fixpoint: it batches a loop body
    again while a carry that entered unbatched (zeros, a counter, a velocity not vmapped) comes out
    batched.  The loops' carries enter batched as they end up (`_loops.entangle`; the RK4 stage
    sums start from the state), so no body of a vmapped closed loop (the controller's Newton solve,
    the plant's RK4 stages, the time loop) is batched twice.  Counted on JAX's batching of jaxprs
    while tracing, vmapped over q0 alone; without entangle the time loop, the RK4 stages and the
    Newton loop are each batched twice."""
    from jax._src.interpreters import batching

    seen = record_transformed_bodies(monkeypatch, batching, "batch_jaxpr")
    ts = jnp.linspace(0.0, 0.01, 6)
    ctrl = jaxctc.DiscretizationCTC(trolley.model, trolley.servo)
    jax.jit(jax.vmap(lambda q0: jaxctc.closed_loop(trolley.model, ctrl, q0, trolley.qd0, ts, substeps=2,
                                                   throw=False).u)).trace(jnp.stack([trolley.q0] * 2))
    assert seen and max(seen.count(i) for i in set(seen)) == 1
