"""Plant simulation: consistent initial conditions and fixed-step integration inside `lax.scan`.

The plant is the Baumgarte-stabilised index-1 form (3.28) of the DAE (3.1)-(3.2), integrated with
classical RK4 (fixed step, `substeps` stages per grid interval).  Everything is a pure function
of arrays: `simulate` jits, vmaps over initial states and `model.params`, and differentiates.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Union

import jax
import jax.numpy as jnp

from . import _config
from ._controller import Controller
from ._dynamics import Formulation, HyperMatrix, dynamics_terms, forward_dynamics, formulation_object, mass_inverse
from ._kinematics import constraint_levels
from ._model import Model, ServoConstraint, validate_servo
from ._numerics.newton import _value_and_jacfwd
from ._status import Status, raise_on_failure
from ._structure import warn_if_non_minimum_phase
from ._trajectory import Trajectory
from ._options import LoopOptions
from ._stepping import DEFAULT_DIVERGENCE, Divergence, Sample, amax_over, divergence_test, time_loop
from ._numerics import small as _small
from . import _checks as checks

__all__ = [
    "Trajectory",
    "ProjectedState",
    "consistent_initial_conditions",
    "simulate",
    "DEFAULT_ALPHA",
    "DEFAULT_BETA",
    "Plant",
    "closed_loop",
]

Array = jax.Array

#: Default Baumgarte gains of the plant integrator: s^2 + 2 alpha s + beta^2 with alpha = beta is
#: critically damped with time constant 1/beta = 0.1 s.
DEFAULT_ALPHA = 10.0
DEFAULT_BETA = 10.0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ProjectedState:
    """Result of `consistent_initial_conditions`: projected (q, qd), residual norms, status."""

    q: Array
    qd: Array
    residual: Array  # (2,): max |phi|, max |phi'| after projection
    status: Array


def consistent_initial_conditions(
    model: Model,
    q0: Array,
    qd0: Array,
    t0=0.0,
    *,
    tol: float = 1e-10,
    max_iter: int = 50,
    throw: bool = True,
) -> ProjectedState:
    """Project (q0, qd0) onto phi(q, t0) = 0 and phi'(q, qd, t0) = 0.

    Position: Gauss-Newton with the minimum-norm step dq = -A^T (A A^T)^-1 phi (A = phi_q), i.e. the
    nearest consistent configuration to first order; velocity: the orthogonal projection
    qd = qd0 - A^T (A A^T)^-1 (A qd0 + phi_t), which makes (3.25) hold exactly.

    Arguments:
        model: the `Model`.
        q0, qd0: (n,) guesses.
        t0: the time at which the constraints must hold.
        tol: tolerance on max |phi| and max |phi'| (absolute, in the model's units).
        max_iter: Newton iteration bound.
        throw: raise ValueError (with the residual) when the projection fails.

    Returns:
        `ProjectedState(q, qd, residual, status)`.
    """
    q0, qd0 = checks.state(model, q0, qd0, "consistent_initial_conditions")
    checks.positive_tol(tol, "tol", "consistent_initial_conditions")
    max_iter = checks.positive_int(max_iter, "max_iter", "consistent_initial_conditions")
    t0 = jnp.asarray(t0, q0.dtype)
    if model.constraints is None:
        return ProjectedState(q0, qd0, jnp.zeros(2, q0.dtype), jnp.asarray(0, jnp.int32))
    q, qd, residual, status = _project(model, q0, qd0, t0, tol, max_iter)
    if throw and not isinstance(status, jax.core.Tracer) and int(status) != 0:
        raise ValueError(
            f"consistent_initial_conditions: could not project q0 onto the constraints in "
            f"{max_iter} Newton iterations: max |phi| = {float(residual[0]):.3e}, max |phi'| = "
            f"{float(residual[1]):.3e} (tol {tol:.1e}). Is q0 near a configuration the "
            f"constraints allow (lengths reachable, no singular Jacobian)?"
        )
    return ProjectedState(q, qd, residual, status)


@_config.jit
def _project(model: Model, q0, qd0, t0, tol, max_iter):
    """The Gauss-Newton position projection and the velocity projection of
    `consistent_initial_conditions`, as one program (not one small program per operation when
    called eagerly)."""

    def body(carry):
        q, k, _ = carry
        phi, A = _value_and_jacfwd(model.phi)(q, t0)  # one trace of phi
        dq = A.T @ jnp.linalg.solve(A @ A.T, phi)
        return q - dq, k + 1, jnp.max(jnp.abs(phi))

    def cond(carry):
        _, k, res = carry
        return (k < max_iter) & ~(res <= tol)  # NaN stops at max_iter and is caught below

    res0 = jnp.max(jnp.abs(model.phi(q0, t0))) + 2 * tol  # force at least one iteration
    q, _, _ = jax.lax.while_loop(cond, body, (q0, jnp.asarray(0), res0))
    lv = constraint_levels(model, q, qd0, t0)
    A = lv.jac
    qd = qd0 - A.T @ jnp.linalg.solve(A @ A.T, lv.vel)
    lv = constraint_levels(model, q, qd, t0)
    residual = jnp.stack([jnp.max(jnp.abs(lv.value)), jnp.max(jnp.abs(lv.vel))])
    ok = jnp.all(residual <= 10 * tol) & jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(qd))
    status = jnp.where(ok, Status.SUCCESS, Status.INCONSISTENT).astype(jnp.int32)
    return q, qd, residual, status


def plant_field(model: Model, q0: Array, alpha, beta, method) -> Callable:
    """The plant's vector field ``accel(q, qd, t, u, f_ext=None) -> (q'', lam)`` of the stabilised
    index-1 form (3.28), for `time_loop`; f_ext is an optional generalised force added to the
    right-hand side of (3.1) (a disturbance).

    With a constant M and a Schur-capable formulation (`Formulation.schur`), M^-1 is computed once
    here (outside the loop) and each evaluation solves the Schur complement P = A M^-1 A^T,
    lam = P^-1 (A M^-1 f - b), q'' = M^-1 (f - A^T lam), unrolled for small m and differentiated
    implicitly (`_small.schur_solve`; docs/theory.md, section 6); otherwise `forward_dynamics`.
    """
    form = formulation_object(method)
    Minv = None
    if form.schur and model.constant_mass:
        m = jax.eval_shape(lambda q_: model.phi(q_, jnp.zeros((), q_.dtype)), q0).shape[0]
        if 0 < m <= _small.UNROLL_MAX:
            Minv = mass_inverse(model.M(q0))

    def accel(q, qd, t, u, f_ext=None):
        if Minv is None:
            return forward_dynamics(model, q, qd, t, u, alpha=alpha, beta=beta, method=form, f_ext=f_ext)
        terms = dynamics_terms(model, q, qd, t, alpha, beta)
        f = _small.matmul(terms.H, jnp.asarray(u, q.dtype)) - terms.C  # unrolled: fuses across a batch
        if f_ext is not None:
            f = f + f_ext
        return _small.schur_solve(Minv, terms.phi.jac, f, terms.b)

    return accel


def simulate(
    model: Model,
    q0: Array,
    qd0: Array,
    ts: Array,
    u: Union[Array, Callable],
    *,
    alpha=DEFAULT_ALPHA,
    beta=DEFAULT_BETA,
    method: Formulation = HyperMatrix(),
    substeps: int = 1,
    divergence: Divergence | None = DEFAULT_DIVERGENCE,
    servo: ServoConstraint | None = None,
    throw: bool = True,
) -> Trajectory:
    """Integrate the plant (3.28) with RK4 inside `lax.scan` for a given input history.

    Arguments:
        model: the `Model`.
        q0, qd0: (n,) initial state (make it consistent with `consistent_initial_conditions`).
        ts: (N,) strictly increasing time grid (need not be uniform).
        u: inputs: an (N, l) array (u[k] held on [ts[k], ts[k+1]), zero-order hold), an (l,)
            constant, or a callable u(t) -> (l,) evaluated at every RK stage.
        alpha, beta: Baumgarte gains (3.27); alpha = beta = 0 integrates the unstabilised
            index-1 form, whose constraint drift grows with time.
        method: forward-dynamics formulation, a `Formulation` object, see `forward_dynamics`.
        substeps: RK4 steps per grid interval.
        divergence: the `Divergence` bounds on the state and the constraint drift (default: derived
            from q0, see `Divergence`); a step beyond them is DIVERGED.  None: no test.
        servo: optional task (`ServoConstraint`) whose sigma(q[k], t[k]) along the simulated
            states is recorded as `Trajectory.servo_error` (e.g. to see how well an open-loop
            input from `inverse_dynamics` realises it); None: servo_error has shape (N, 0).
        throw: raise `SolverError` if a state diverged or became non-finite (under a `jax.jit` of
            yours the message arrives in JAX's runtime error).

    Returns:
        `Trajectory` with q, qd, u, lam on the grid, servo_error (see `servo`), constraint_error
        phi(q[k], t[k]), a per-step status (DIVERGED beyond the divergence bounds, NONFINITE once
        the state stops being finite) and empty stats.
    """
    method = formulation_object(method, "simulate")
    q0, qd0 = checks.state(model, q0, qd0, "simulate")
    ts = checks.time_grid(ts, "simulate", dtype=q0.dtype)
    dims = model.dims(q0)
    if servo is not None:
        validate_servo(servo, q0, dims, "simulate")
    N = ts.shape[0]
    if callable(u):
        u_of, us = u, None
    else:
        u = jnp.asarray(u, q0.dtype)
        if u.shape == (dims.l,):
            us = jnp.broadcast_to(u, (N, dims.l))
        elif u.shape == (N, dims.l):
            us = u
        else:
            raise ValueError(
                f"simulate: argument 'u' must have shape ({N}, {dims.l}) (one input per grid point) "
                f"or ({dims.l},) (constant), got {u.shape}"
            )
    substeps = checks.positive_int(substeps, "substeps", "simulate")
    checks.gain(alpha, "alpha", "simulate", allow_zero=True)
    checks.gain(beta, "beta", "simulate", allow_zero=True)
    test = divergence_test(Divergence.of(divergence, "simulate"), q0, phi0=model.phi(q0, ts[0]))
    plant = plant_field(model, q0, alpha, beta, method)
    ok = jnp.asarray(Status.SUCCESS, jnp.int32)

    def sample(k, t, dt, q, qd, carry):
        uk = u_of(t) if us is None else us[k]
        sigma = jnp.zeros((0,), q.dtype) if servo is None else servo(q, t)
        return Sample(q, qd, uk if us is not None else (), carry, ok, (uk, sigma, model.phi(q, t)))

    def accel(q, qd, t, hold):
        return plant(q, qd, t, u_of(t) if us is None else hold)

    diverged = None if test is None else (lambda t, dt, q, qd, rec: test(dt, q, qd, phi=rec[2]))
    q, qd, (uu, se, ce), lam, st = time_loop(ts, q0, qd0, (), sample, accel, substeps=substeps, diverged=diverged)
    traj = Trajectory(t=ts, q=q, qd=qd, u=uu, lam=lam, status=st, servo_error=se, constraint_error=ce)
    if throw:
        raise_on_failure(st, "simulate", note=checks.failure_note((("", model),), q))
    return traj


# ------------------------------------------------------------------------------------------------
# Closed loop (docs/theory.md, section 5)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Plant:
    """The simulated plant of a closed loop: its own model (parameters may differ from the
    controller's) and the Baumgarte gains of its integrator (3.27).

    Arguments:
        model: the plant `Model` (e.g. ``controller_model.replace(params=mismatched)``).
        alpha, beta: Baumgarte gains of the plant's stabilised index-1 form (3.28).
        method: forward-dynamics formulation, a `Formulation` object (static; a name: TypeError).
    """

    model: Model
    alpha: Any = DEFAULT_ALPHA
    beta: Any = DEFAULT_BETA
    method: Formulation = dataclasses.field(default=HyperMatrix(), metadata=dict(static=True))

    def __post_init__(self):
        formulation_object(self.method, "Plant")

    @classmethod
    def of(cls, plant: Union["Plant", Model], where: str) -> "Plant":
        """`plant` itself, or a `Model` wrapped with the default gains; TypeError otherwise."""
        if isinstance(plant, Model):
            return cls(plant)
        if not isinstance(plant, cls):
            raise TypeError(f"{where}: argument 'plant' must be a jaxctc.Plant or Model, got {type(plant).__name__}")
        return plant


def closed_loop(
    plant: Union[Plant, Model],
    controller: Controller,
    q0: Array,
    qd0: Array,
    ts: Array,
    *,
    substeps: int = 1,
    options: LoopOptions | None = None,
    key: Array | None = None,
    throw: bool = True,
) -> Trajectory:
    """Run a controller against a plant as one `lax.scan` (jit-, vmap- and grad-able).

    At each control time t[k] the controller sees the (optionally noisy) plant state and returns
    u[k], held constant (zero-order hold) while the plant integrates `substeps` RK4 steps to t[k+1]
    (`time_loop`; docs/theory.md, section 5).

    Arguments:
        plant: a `Plant` or a `Model` (then default Baumgarte gains).
        controller: a `jaxctc.Controller` (`LagrangeCTC`, `DiscretizationCTC`,
            `DerivativeArrayCTC`, or your own subclass).
        q0, qd0: (n,) initial plant state (consistent with the plant's constraints).
        ts: (N,) increasing control sample times.
        substeps: plant RK4 steps per control interval.
        options: the `LoopOptions` (disturbance, noise, divergence bounds, computational delay,
            unroll, rematerialisation, save="final"); default `LoopOptions()`.
        key: `jax.random` key for the random disturbance and noise (required if either is nonzero).
        throw: raise `SolverError` if any step failed (eagerly; under a `jax.jit` of yours the
            message arrives in JAX's runtime error when the result is read).  Batch paths such as
            `evaluate` and `tune` pass False and read the status.

    The input u[k] is the one applied on [t[k], t[k+1]); status[k] is that of the controller's
    step at t[k].  With ``options.save == "final"`` the history holds only the last sample
    (arrays with a leading axis of length 1) and its status is the worst of all steps.

    A start that violates phi = 0, phi' = 0 by more than the consistency tolerance (1e-6) raises
    ValueError when q0, qd0 are concrete; traced (under `evaluate` / `tune`'s vmap) it makes
    step 0 INCONSISTENT instead, so a batch runs on and only that task is flagged.

    Returns:
        `Trajectory` on the control grid: q, qd the true plant state at t[k], u the input applied
        on [t[k], t[k+1]), lam the plant's multipliers, servo_error sigma(q[k], t[k]) of the
        controller's task at the true state, constraint_error phi(q[k], t[k]) of the plant,
        status[k] the controller's or the plant's `Status`, saturated[k] the inputs the
        controller held at a bound (`ControlOutput.saturated`; all False without), stats empty.
    """
    plant = Plant.of(plant, "closed_loop")
    if not isinstance(controller, Controller):
        raise TypeError(
            "closed_loop: argument 'controller' must be a jaxctc.Controller (init, step, servo, check; "
            f"e.g. jaxctc.LagrangeCTC), got {type(controller).__name__}"
        )
    model = plant.model
    q0, qd0 = checks.state(model, q0, qd0, "closed_loop")
    ts = checks.time_grid(ts, "closed_loop", dtype=q0.dtype)
    checks.consistent(model, q0, qd0, ts[0], "closed_loop")
    substeps = checks.positive_int(substeps, "substeps", "closed_loop")
    checks.controller_gains(plant, "closed_loop: plant", model.dims(q0))
    opts = LoopOptions.of(options, "closed_loop")
    disturbance, disturbance_std, noise_std = opts.disturbance, opts.disturbance_std, opts.noise_std
    save, random = opts.save, opts.random
    if random and key is None:
        raise ValueError("closed_loop: a nonzero 'disturbance_std' or 'noise_std' needs a jax.random 'key'")
    dt0 = ts[1] - ts[0]
    controller.check(q0, qd0, ts[0], dt0)
    if hasattr(controller, "model"):  # once, eagerly (docs/theory.md, section 8)
        warn_if_non_minimum_phase(controller.model, controller.servo, q0, qd0, ts[0], type(controller).__name__)
    keys = jax.random.split(key, ts.shape[0]) if random else jnp.zeros((ts.shape[0], 2), jnp.uint32)
    c0 = controller.init(q0, qd0, ts[0])  # outside the jit: an init may read the concrete start
    roll = _closed_loop(plant, controller, c0, q0, qd0, ts, keys, disturbance_std, noise_std, substeps=substeps,
                        disturbance=None if disturbance is None else _Same(disturbance), divergence=opts.divergence,
                        checkpoint=opts.remat, unroll=opts.unroll, delay=opts.delay, random=random,
                        final_only=save == "final")
    if throw:
        if save == "final":
            raise_on_failure(roll.status, "closed_loop (save='final': the worst status of the run)", ("row",))
        else:
            cmodel = getattr(controller, "model", None)
            note = checks.failure_note((("", model),) if cmodel is model else
                                       ((" (plant model)", model), (" (controller model)", cmodel)), roll.q)
            raise_on_failure(roll.status, "closed_loop", note=note)
    return roll


class _Same:
    """A static argument compared by identity (a user's disturbance function need not be hashable)."""

    def __init__(self, fn):
        self.fn = fn

    def __call__(self, *args):
        return self.fn(*args)

    def __eq__(self, other):
        return isinstance(other, _Same) and other.fn is self.fn

    def __hash__(self):
        return id(self.fn)


@_config.jit(static_argnames=("substeps", "disturbance", "divergence", "checkpoint", "unroll", "delay",
                                             "random", "final_only"))
def _closed_loop(plant: Plant, controller: Controller, c0, q0, qd0, ts, keys, disturbance_std, noise_std, *, substeps,
                 disturbance, divergence, checkpoint, unroll, delay, random, final_only) -> Trajectory:
    """The loop of `closed_loop` after its eager checks, one `jax.jit` per configuration (the
    static arguments, the model's and the controller's callables and static fields, the
    shapes, the controller state's structure): a second call with other gains, states, grid
    values or seeds reuses the compiled program, and under an outer jit / vmap / grad it is
    inlined.  c0: the controller's `init` state; final_only: `closed_loop`'s save="final"."""
    model = plant.model
    n = q0.shape[0]
    dt0 = ts[1] - ts[0]
    servo = controller.servo
    use_force = disturbance is not None or random

    def force(t, f_rand):
        f = jnp.zeros((n,), q0.dtype) if disturbance is None else disturbance(t)
        return f if f_rand is None else f + f_rand

    plant_accel = plant_field(model, q0, plant.alpha, plant.beta, plant.method)

    def sample(k, t, dt, q, qd, cstate):
        if delay:
            cstate, u_held = cstate  # the input computed one sample earlier
        if random:
            kn, kd = jax.random.split(keys[k])
            # the three draws (position noise, velocity noise, force) as one normal over the
            # stacked keys: the values of three separate draws, one random-number kernel to
            # compile instead of three (about 1 s less per configuration under vmap)
            ks = jnp.stack([kn, jax.random.fold_in(kn, 1), kd])
            z = jax.vmap(lambda kk: jax.random.normal(kk, (n,), q.dtype))(ks)
            qm, qdm, f_rand = q + noise_std * z[0], qd + noise_std * z[1], disturbance_std * z[2]
        else:
            qm, qdm, f_rand = q, qd, None
        out = controller.step(cstate, qm, qdm, t, dt)
        sat = jnp.zeros(out.u.shape, bool) if out.saturated is None else out.saturated  # held at a bound
        if delay:
            u_held, sat_held = u_held
        u_now, sat_now, carry = (u_held, sat_held, (out.state, (out.u, sat))) if delay else (out.u, sat, out.state)
        record = (u_now, servo(q, t), model.phi(q, t), sat_now)
        return Sample(q, qd, (u_now, f_rand), carry, out.status, record)

    def accel(q, qd, t, hold):
        u, f_rand = hold
        return plant_accel(q, qd, t, u, force(t, f_rand) if use_force else None)

    test = divergence_test(divergence, q0, phi0=model.phi(q0, ts[0]),
                           sigma_ref=amax_over(lambda t: servo(q0, t), ts) if divergence is not None else None)
    diverged = None if test is None else (lambda t, dt, q, qd, rec: test(dt, q, qd, sigma=rec[1], phi=rec[2]))
    if delay:
        out0 = controller.step(c0, q0, qd0, ts[0], dt0)
        c0 = (c0, (out0.u, jnp.zeros(out0.u.shape, bool) if out0.saturated is None else out0.saturated))
    q, qd, (u, se, ce, sat), lam, st = time_loop(
        ts, q0, qd0, c0, sample, accel, substeps=substeps, diverged=diverged, checkpoint=checkpoint, unroll=unroll,
        final_only=final_only,
    )
    # a traced start is not checked above (no Python branch on values): its step 0 (with
    # final_only, the run's worst status) says so
    st = st.at[0].max(checks.consistency_status(model, q0, qd0, ts[0]))
    return Trajectory(t=ts[-1:] if final_only else ts, q=q, qd=qd, u=u, lam=lam, status=st, servo_error=se,
                      constraint_error=ce, saturated=sat)
