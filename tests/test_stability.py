"""Task structure, zero dynamics and sampled stability (docs/theory.md, section 8).

Expected values come from closed forms derived by hand, never from the code under test:
- mass-spring chains: transmission zeros from the cofactors of (M s^2 + K) (written out below);
- the cart-pole tip with a massive pole: lambda^2 = 6 S g / (m_bar L) (the model's docstring);
- the sampled PD double integrator: characteristic polynomials of the ZOH one-sample map;
- closed_loop(delay=1): the controller's outputs at the recorded states, shifted one sample,
  simulated open loop.
"""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxctc
from jaxctc import models

from models_for_tests import pendulum

M1, M2, M3 = 1.0, 2.0, 1.5
K1, K2 = 40.0, 60.0


_K = jnp.array([[K1, -K1, 0.0], [-K1, K1 + K2, -K2], [0.0, -K2, K2]])


def _chain_forces(q, qd, t, p):
    return _K @ q


def _output(q, t, p):
    return jnp.stack([p["c"] @ q])


_CHAIN = jaxctc.Model(mass=jnp.diag(jnp.array([M1, M2, M3])), forces=_chain_forces, inputs=jnp.array([[1.0], [0.0], [0.0]]))


def chain_with_output(c):
    """Three masses M1, M2, M3, springs K1 (1-2), K2 (2-3), force on mass 1; output c . x (the
    weights are servo params, so the three tests share their compilations)."""
    return _CHAIN, jaxctc.ServoConstraint(_output, {"c": jnp.asarray(c, jnp.float64)})


def zeros_from_quadratic_in_s2(a2, a1, a0):
    """Roots s of a2 S^2 + a1 S + a0 = 0 with S = s^2 (numpy, sorted by decreasing real part)."""
    S = np.roots([a2, a1, a0]).astype(complex)
    s = np.concatenate([np.sqrt(S), -np.sqrt(S)])
    return s[np.lexsort((-s.imag, -s.real))]


def assert_same_set(got, want, rtol):
    """Each wanted eigenvalue has its own computed one within rtol x max |want| (nearest match)."""
    got, want = list(np.asarray(got, complex)), np.asarray(want, complex)
    assert len(got) == want.size, (got, want)
    tol = rtol * np.abs(want).max()
    for w in want:
        i = int(np.argmin([abs(g - w) for g in got]))
        assert abs(got[i] - w) <= tol, (w, got)
        got.pop(i)


ZERO = jnp.zeros(3)


def test_chain_output_on_the_forced_mass():
    """y = x1, force on mass 1: relative degree 2, and the zeros are the natural frequencies of the
    sub-chain (2, 3) with mass 1 held: det [[M2 S + K1 + K2, -K2], [-K2, M3 S + K2]] = 0, i.e.
    M2 M3 S^2 + (M2 K2 + M3 (K1 + K2)) S + K1 K2 = 0 (S = s^2): two undamped pairs, marginal (on the
    imaginary axis: not minimum phase, which needs asymptotically stable zero dynamics; it said
    "minimum phase" before `TaskStructure.phase`)."""
    model, servo = chain_with_output([1.0, 0.0, 0.0])
    ts = jaxctc.task_structure(model, servo, ZERO, ZERO)
    assert ts.relative_degree == (2,) and ts.internal_dimension == 2 * 3 - 2 and ts.regular
    want = zeros_from_quadratic_in_s2(M2 * M3, M2 * K2 + M3 * (K1 + K2), K1 * K2)
    assert np.all(np.abs(want.real) == 0)  # the closed form: purely imaginary
    assert_same_set(ts.zero_dynamics_eigenvalues, want, 1e-9)
    assert ts.phase == "marginal" and ts.minimum_phase is False and ts.unstable_eigenvalues.size == 0
    assert "MARGINAL" in str(ts) and "minimum phase" not in str(ts) and "internal dimension 4" in str(ts)


def test_chain_output_two_springs_away():
    """y = x2, force on mass 1: the numerator of x2/u is the cofactor K1 (M3 s^2 + K2), so relative
    degree 4 and zeros +-i sqrt(K2 / M3)."""
    model, servo = chain_with_output([0.0, 1.0, 0.0])
    ts = jaxctc.task_structure(model, servo, ZERO, ZERO)
    assert ts.relative_degree == (4,) and ts.internal_dimension == 2
    w = np.sqrt(K2 / M3)
    assert_same_set(ts.zero_dynamics_eigenvalues, [1j * w, -1j * w], 1e-9)
    assert ts.phase == "marginal" and ts.minimum_phase is False  # undamped: marginal (was minimum_phase True)


def test_chain_non_minimum_phase_output():
    """y = x3 - c x1 (c = 0.5), force on mass 1: numerator K1 K2 - c [(M2 S + K1 + K2)(M3 S + K2) - K2^2]
    (cofactors of (0, 2) and (0, 0)); for 0 < c < 1 its S-roots have a negative product, so one
    pair of zeros is real, +-sqrt(S+): non-minimum phase."""
    c = 0.5
    model, servo = chain_with_output([-c, 0.0, 1.0])
    ts = jaxctc.task_structure(model, servo, ZERO, ZERO)
    assert ts.relative_degree == (2,) and ts.internal_dimension == 4
    want = zeros_from_quadratic_in_s2(-c * M2 * M3, -c * (M2 * K2 + M3 * (K1 + K2)), K1 * K2 * (1 - c))
    assert want.real.max() > 1.0  # the closed form has a right-half-plane zero
    assert_same_set(ts.zero_dynamics_eigenvalues, want, 1e-9)
    assert ts.minimum_phase is False
    np.testing.assert_allclose(ts.unstable_eigenvalues, [want.real.max()], rtol=1e-9)
    assert "NON-MINIMUM PHASE" in str(ts)


def test_zero_dynamics_linearise_the_model_once_for_its_tasks(monkeypatch):
    """The plant's linearisation is a program per model, shared by its tasks: the zero dynamics of
    two outputs of one (new) model trace the model's vector field once; the eigenvalues are the
    closed forms of the two tests above."""
    from jaxctc import _structure

    traced = []
    guess = _structure._static_guess  # called once per trace of the linearisation
    monkeypatch.setattr(_structure, "_static_guess", lambda *a: traced.append(1) or guess(*a))

    def forces(q, qd, t, p):  # a new function: a new model for the jit caches
        return _K @ q

    model = jaxctc.Model(mass=jnp.diag(jnp.array([M1, M2, M3])), forces=forces, inputs=jnp.array([[1.0], [0.0], [0.0]]))
    ev1, _ = _structure.zero_dynamics(model, chain_with_output([1.0, 0.0, 0.0])[1], ZERO, ZERO)
    ev2, _ = _structure.zero_dynamics(model, jaxctc.ServoConstraint(lambda q, t, p: q[1:2]), ZERO, ZERO)
    assert len(traced) == 1
    assert_same_set(ev1, zeros_from_quadratic_in_s2(M2 * M3, M2 * K2 + M3 * (K1 + K2), K1 * K2), 1e-9)
    assert_same_set(ev2, [1j * np.sqrt(K2 / M3), -1j * np.sqrt(K2 / M3)], 1e-9)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Rest(jaxctc.InverseDynamicsMethod):
    """A toy method: the state held, zero inputs (no compilation); the warning comes from
    `inverse_dynamics` itself, before any method solves."""

    def solve(self, model, servo, ts, q0, qd0):
        N, l = ts.shape[0], servo(q0, ts[0]).shape[0]
        rep = lambda x: jnp.broadcast_to(x, (N,) + x.shape)  # noqa: E731
        m = model.phi(q0, ts[0]).shape[0]
        return jaxctc.Trajectory(t=ts, q=rep(q0), qd=rep(qd0), u=jnp.zeros((N, l)), lam=jnp.zeros((N, m)),
                                 status=jnp.zeros(N, jnp.int32)), {}


@pytest.fixture(scope="module")
def massive_cartpole():
    return models.get("cartpole", m_bar=0.2)


def test_cartpole_tip_with_massive_pole_is_non_minimum_phase(massive_cartpole):
    """Zero dynamics of the tip task at th = 0 (model docstring): -m_bar L^2 / 6 th'' + S g th = 0,
    S = (m_bar / 2 + m_tip) L, so lambda = +-sqrt(6 S g / (m_bar L^2)); inverse_dynamics warns with
    the unstable eigenvalue before it runs."""
    ex, m_bar, m_tip, L, g = massive_cartpole, 0.2, 0.3, 0.5, 9.81
    servo = ex.tasks["noncollocated"]
    ts = jaxctc.task_structure(ex.model, servo, ex.q0, ex.qd0)
    lam = np.sqrt(6 * (m_bar / 2 + m_tip) * L * g / (m_bar * L**2))
    assert ts.internal_dimension == 2 and ts.minimum_phase is False
    assert_same_set(ts.zero_dynamics_eigenvalues, [lam, -lam], 1e-9)
    with pytest.warns(jaxctc.NonMinimumPhaseWarning, match=f"unstable eigenvalue\\(s\\) \\[{lam:.4g}\\]"):
        jaxctc.inverse_dynamics(ex.model, servo, jnp.linspace(0.0, 0.01, 2), ex.q0, ex.qd0, method=Rest())


# ------------------------------------------------------------------------------------------------
# the sampled PD double integrator


@pytest.fixture(scope="module")
def unit_mass():
    model = jaxctc.Model(mass=jnp.eye(1), forces=lambda q, qd, t, p: jnp.zeros(1), inputs=jnp.eye(1))
    return model, jaxctc.ServoConstraint(lambda q, t, p: q)


def di_radius(a, b, delay):
    """Spectral radius of the ZOH double integrator x'' = u, u = -k_alpha x' - k_beta x sampled at
    dt, in a = k_alpha dt, b = k_beta dt^2.  One sample: x+ = x + dt v + dt^2/2 u, v+ = v + dt u.
    delay 0: det(zI - Phi) = z^2 - (2 - a - b/2) z + (1 - a + b/2);
    delay 1 (held w = u of the previous sample, state (x, v, w)):
    z^3 - 2 z^2 + (1 + a + b/2) z + (b/2 - a)."""
    p = [1.0, -(2 - a - b / 2), 1 - a + b / 2] if delay == 0 else [1.0, -2.0, 1 + a + b / 2, b / 2 - a]
    return float(np.max(np.abs(np.roots(p))))


GAINS = [(10.0, 25.0), (5.0, 6.0), (30.0, 300.0), (19.0, 100.0), (1.0, 1.0), (12.0, 50.0)]


@pytest.mark.parametrize("delay", [0, 1])
def test_double_integrator_multipliers(unit_mass, delay):
    """A unit mass under LagrangeCTC is u = -k_alpha x' - k_beta x at each sample (sigma = x); RK4
    is exact for x'' = const, so the multipliers are the roots of the polynomials of `di_radius`:
    spectral radii to 1e-10, stable flags exact (the gains include unstable points)."""
    model, servo = unit_mass
    dt = 0.1
    flags = []
    for ka, kb in GAINS:
        s = jaxctc.sampled_stability(model, jaxctc.LagrangeCTC(model, servo, k_alpha=ka, k_beta=kb),
                                     jnp.zeros(1), jnp.zeros(1), 0.0, dt, options=jaxctc.LoopOptions(delay=delay))
        want = di_radius(ka * dt, kb * dt**2, delay)
        assert abs(s.spectral_radius - want) < 1e-10, (ka, kb, s.spectral_radius, want)
        assert s.stable == (want < 1.0)
        assert s.multipliers.shape == (2 + delay,)
        flags.append(s.stable)
    assert any(flags) and not all(flags)  # the grid has stable and unstable points


def test_double_integrator_chart(unit_mass):
    """The 2-D chart (one compiled call) equals the hand polynomials on every grid point, with the
    rows the first grid name; with "dt" as a grid axis too."""
    model, servo = unit_mass

    def make(k_alpha, k_beta):
        return jaxctc.LagrangeCTC(model, servo, k_alpha=k_alpha, k_beta=k_beta)

    ka, kb = np.linspace(1.0, 40.0, 7), np.linspace(1.0, 600.0, 5)
    for delay in (0, 1):
        ch = jaxctc.stability_chart(model, make, jnp.zeros(1), jnp.zeros(1), 0.0, 0.1,
                                    {"k_alpha": ka, "k_beta": kb}, batch_size=8, options=jaxctc.LoopOptions(delay=delay))
        want = np.array([[di_radius(a * 0.1, b * 0.01, delay) for b in kb] for a in ka])
        assert ch.spectral_radius.shape == (7, 5) and ch.names == ("k_alpha", "k_beta")
        np.testing.assert_allclose(ch.spectral_radius, want, rtol=0, atol=1e-10)
        np.testing.assert_array_equal(ch.stable, want < 1.0)
        assert ch.stable.any() and not ch.stable.all()
    dts = np.array([0.01, 0.05, 0.1, 0.2])
    ch = jaxctc.stability_chart(model, lambda k_alpha: make(k_alpha, 100.0), jnp.zeros(1), jnp.zeros(1), 0.0,
                                None, {"k_alpha": ka, "dt": dts})
    want = np.array([[di_radius(a * h, 100.0 * h * h, 0) for h in dts] for a in ka])
    np.testing.assert_allclose(ch.spectral_radius, want, rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match="'grid' must be a dict of two names"):
        jaxctc.stability_chart(model, make, jnp.zeros(1), jnp.zeros(1), 0.0, 0.1, {"k_alpha": ka})
    with pytest.raises(ValueError, match="LoopOptions: 'delay' must be 0 or 1"):
        jaxctc.sampled_stability(model, make(1.0, 1.0), jnp.zeros(1), jnp.zeros(1), 0.0, 0.1, options=jaxctc.LoopOptions(delay=2))


# ------------------------------------------------------------------------------------------------
# the crane against the double integrator


def test_crane_chart_matches_double_integrator_in_scaled_gains():
    """With an exact model LagrangeCTC makes each of the crane's 4 servo-constraints obey
    sigma'' = -k_alpha sigma' - k_beta sigma at the sample instants, so in (a, b) = (k_alpha dt,
    k_beta dt^2) its servo multipliers are near the double integrator's, which depend on (a, b)
    only.  Not exactly: the input is held over the sample while the state, and with it the coupling
    sigma_q N H and the drift terms, moves (the payload swings at the zero-dynamics frequency
    11.3 rad/s), so the match degrades with dt.  The two multipliers of the internal swing sit at
    |z| ~ 1 (undamped zero dynamics, pushed slightly out or in by the sampled feedback), so the
    chart is max(double integrator, ~1).  Measured on this grid: where the double integrator's
    radius is >= 1.02 the crane's is within 0.04 % of it at dt = 5 ms and 0.6 % at 20 ms (the gap
    grows ~ dt^2); elsewhere the crane's radius is within 0.2 % of max(that radius, 1)."""
    cr = models.get("crane")

    def make(k_alpha, k_beta):
        return jaxctc.LagrangeCTC(cr.model, cr.servo, k_alpha=k_alpha, k_beta=k_beta)

    a = np.array([0.1, 1.0, 2.2, 3.0])
    b = np.array([0.3, 2.5, 5.0])
    want = np.array([[di_radius(x, y, 0) for y in b] for x in a])
    for dt, tol in ((0.005, 1e-3), (0.02, 1e-2)):
        r = jaxctc.stability_chart(cr.model, make, cr.q0, cr.qd0, 0.0, dt,
                                   {"k_alpha": a / dt, "k_beta": b / dt**2}).spectral_radius
        hi = want >= 1.02
        assert hi.any() and (~hi).any()
        np.testing.assert_allclose(r[hi], want[hi], rtol=tol)
        np.testing.assert_allclose(r[~hi], np.maximum(want[~hi], 1.0), rtol=2.5e-3)


# ------------------------------------------------------------------------------------------------
# computational delay in closed_loop


@pytest.fixture(scope="module")
def pendulum_loop():
    model = pendulum()
    servo = jaxctc.ServoConstraint(lambda q, t, p: jnp.stack([q[0] - 0.3 * jnp.sin(2.0 * t)]))
    ctrl = jaxctc.LagrangeCTC(model, servo, k_alpha=8.0, k_beta=16.0)
    ts = jnp.linspace(0.0, 0.6, 31)
    q0, qd0 = jnp.array([0.0, -1.0]), jnp.zeros(2)
    return model, ctrl, ts, q0, qd0


@pytest.fixture(scope="module")
def pendulum_rollouts(pendulum_loop):
    """closed_loop with one sample of delay (each eager call compiles its loop once)."""
    model, ctrl, ts, q0, qd0 = pendulum_loop
    with warnings.catch_warnings():  # no zero dynamics here (internal dimension 0): no warning
        warnings.simplefilter("error", jaxctc.NonMinimumPhaseWarning)
        return {1: jaxctc.closed_loop(model, ctrl, q0, qd0, ts, options=jaxctc.LoopOptions(delay=1))}


def test_closed_loop_delay_is_a_one_sample_shift(pendulum_loop, pendulum_rollouts):
    """closed_loop(delay=1) applies on [t_k, t_k+1) the controller's output computed at t_k-1 (at
    t_0: its output at the start): recompute the controller at the recorded states, shift by one
    sample, and the open-loop `simulate` with those inputs reproduces the rollout."""
    model, ctrl, ts, q0, qd0 = pendulum_loop
    roll = pendulum_rollouts[1]
    dt = float(ts[1] - ts[0])
    step = jax.jit(jax.vmap(lambda q, qd, t: ctrl.step((), q, qd, t, dt).u))  # one compile, every sample
    computed = np.asarray(step(roll.q, roll.qd, ts))
    shifted = np.concatenate([computed[:1], computed[:-1]])
    np.testing.assert_allclose(np.asarray(roll.u), shifted, rtol=0, atol=1e-12)
    sim = jaxctc.simulate(model, q0, qd0, ts, jnp.asarray(shifted))
    np.testing.assert_allclose(np.asarray(sim.q), np.asarray(roll.q), rtol=0, atol=1e-12)
    # the shift is not vacuous: the input changes from sample to sample (time-varying task)
    assert np.min(np.abs(np.diff(computed[:, 0]))) > 1e-6
    with pytest.raises(ValueError, match="LoopOptions: 'delay' must be 0 or 1"):
        jaxctc.closed_loop(model, ctrl, q0, qd0, ts, options=jaxctc.LoopOptions(delay=2))


def test_evaluate_passes_delay_through(pendulum_loop, pendulum_rollouts):
    """evaluate(delay=1) runs closed_loop(delay=1) per task (same inputs as the single run)."""
    model, ctrl, ts, q0, qd0 = pendulum_loop
    tasks = jaxctc.TaskSet(q0=jnp.stack([q0, q0]), qd0=jnp.stack([qd0, qd0]))
    res = jaxctc.evaluate(model, ctrl, tasks, ts, keep=[0], progress=False, options=jaxctc.LoopOptions(delay=1))
    single = pendulum_rollouts[1]
    np.testing.assert_allclose(np.asarray(res.trajectory(0).u), np.asarray(single.u), rtol=0, atol=1e-12)


def test_tune_passes_delay_through(pendulum_loop, pendulum_rollouts):
    """tune's objective (`tuning_objective`, the loss `tune` descends) with delay=1 is the tracking
    loss of closed_loop(delay=1) (the undelayed loop's differs: its trajectory is another one, see
    the shift test)."""
    from jaxctc._batch.tune import tuning_objective

    model, ctrl, ts, q0, qd0 = pendulum_loop
    tasks = jaxctc.TaskSet(q0=q0[None], qd0=qd0[None])
    want = float(jaxctc.tracking_loss(pendulum_rollouts[1]))
    _, theta0, _, batch_loss, data = tuning_objective(jaxctc.Plant(model), ctrl, tasks, ts,
                                                      params_to_tune=["controller.k_beta"], options=jaxctc.LoopOptions(delay=1))
    got = float(batch_loss(theta0, data)[0])
    assert abs(got - want) <= 1e-12 * want


# ------------------------------------------------------------------------------------------------
# command line


def test_cli_stability(tmp_path, capsys):
    """`jaxctc stability` writes the chart (PNG + npz, the radius array on the grid); mistakes
    exit 2 with one line."""
    from jaxctc._cli import main

    out = tmp_path / "chart"
    rc = main(["stability", "--model", "cartpole", "--grid", "k_alpha=2:40:3", "k_beta=4:400:2", "--dt", "0.02",
               "--delay", "1", "--out", str(out)])
    assert rc == 0
    with np.load(out / "stability_chart.npz") as z:
        assert z["spectral_radius"].shape == (3, 2)
        np.testing.assert_array_equal(z["axis_k_alpha"], np.linspace(2, 40, 3))
        assert int(z["delay"]) == 1
    assert (out / "stability_chart.png").stat().st_size > 1000
    capsys.readouterr()
    for argv, needle in [(["--model", "nope"], "unknown model 'nope'"),
                         (["--grid", "k_alpha=1:2:3", "k_zeta=1:2:3"], "--grid needs two different names")]:
        assert main(["stability", *argv, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert needle in err and err.count("\n") == 1, (argv, err)
    with pytest.raises(SystemExit) as exc:  # argparse's own check of NAME=a:b:n, also one line, code 2
        main(["stability", "--grid", "k_alpha=1:2", "k_beta=1:2:3", "--out", str(out)])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "expected NAME=a:b:n" in err and err.count("\n") == 1
