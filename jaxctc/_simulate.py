"""Plant simulation: consistent initial conditions and fixed-step integration inside `lax.scan`.

The plant is the Baumgarte-stabilised index-1 form (3.28) of the DAE (3.1)-(3.2), integrated with
classical RK4 (fixed step, `substeps` stages per grid interval).  Everything is a pure function
of arrays: `simulate` jits, vmaps over initial states and `model.params`, and differentiates.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple, Union

import jax
import jax.numpy as jnp
import numpy as np

from ._dynamics import METHODS, dynamics_terms, forward_dynamics, mass_inverse
from ._kinematics import constraint_levels
from ._model import Model
from ._status import Status, raise_on_failure
from . import _small, _checks as checks

__all__ = [
    "Trajectory",
    "ProjectedState",
    "consistent_initial_conditions",
    "simulate",
    "rk4",
    "rk4_step",
    "DEFAULT_ALPHA",
    "DEFAULT_BETA",
    "Plant",
    "Rollout",
    "closed_loop",
]

Array = jax.Array

#: Default Baumgarte gains of the plant integrator: s^2 + 2 alpha s + beta^2 with alpha = beta is
#: critically damped with time constant 1/beta = 0.1 s.
DEFAULT_ALPHA = 10.0
DEFAULT_BETA = 10.0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A time history on the grid t (N,).

    Fields:
        t: (N,) times.
        q, qd: (N, n) coordinates and velocities at t[k].
        u: (N, l) input acting at t[k] (for zero-order hold: on [t[k], t[k+1])).
        lam: (N, m) Lagrange multipliers at t[k].
        status: (N,) int `jaxctc.Status` codes per step (0 = success).
    """

    t: Array
    q: Array
    qd: Array
    u: Array
    lam: Array
    status: Array

    @property
    def ok(self) -> Array:
        """True where every step so far succeeded."""
        return jnp.all(self.status == 0, axis=-1)


class ProjectedState(NamedTuple):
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
    t0 = jnp.asarray(t0, q0.dtype)
    if model.constraints is None:
        return ProjectedState(q0, qd0, jnp.zeros(2, q0.dtype), jnp.asarray(0, jnp.int32))

    def body(carry):
        q, k, _ = carry
        phi = model.phi(q, t0)
        A = jax.jacfwd(model.phi)(q, t0)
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
    if throw and not isinstance(status, jax.core.Tracer) and int(status) != 0:
        raise ValueError(
            f"consistent_initial_conditions: could not project q0 onto the constraints in "
            f"{max_iter} Newton iterations: max |phi| = {float(residual[0]):.3e}, max |phi'| = "
            f"{float(residual[1]):.3e} (tol {tol:.1e}). Is q0 near a configuration the "
            f"constraints allow (lengths reachable, no singular Jacobian)?"
        )
    return ProjectedState(q, qd, residual, status)


def rk4_step(
    model: Model,
    q: Array,
    qd: Array,
    t,
    dt,
    u: Union[Array, Callable],
    *,
    alpha=DEFAULT_ALPHA,
    beta=DEFAULT_BETA,
    method: str = "hypermatrix",
    force: Callable | None = None,
) -> tuple[Array, Array]:
    """One classical RK4 step of the stabilised plant (3.28) over [t, t + dt].

    Arguments:
        u: (l,) input held constant over the step, or a callable u(t) -> (l,).
        force: optional extra generalised force f(t) -> (n,) added to the right-hand side
            (a disturbance), i.e. M q'' + C + phi_q^T lam = H u + f.
    """
    u_of = u if callable(u) else (lambda _t: u)
    qn, qdn, _ = _rk4(model, _plant_minv(model, q, method), q, qd, t, dt, u_of, alpha, beta, method, force)
    return qn, qdn


def _plant_minv(model: Model, q: Array, method: str):
    """M^-1 for the Schur-complement plant path (constant M, small m), else None (DESIGN 6)."""
    if method not in ("hypermatrix", "multipliers") or not model.constant_mass:
        return None
    m = jax.eval_shape(lambda q_: model.phi(q_, jnp.zeros((), q_.dtype)), q).shape[0]
    if m == 0 or m > _small.UNROLL_MAX:
        return None
    return mass_inverse(model.M(q))


def _plant_accel(model, Minv, q, qd, t, u, alpha, beta, method, f_ext):
    """(q'', lam) of the stabilised plant (3.28).  With Minv (constant M): the Schur complement
    P = A M^-1 A^T, lam = P^-1 (A M^-1 f - b), q'' = M^-1 (f - A^T lam), unrolled for small m and
    differentiated implicitly (`_small.schur_solve`); otherwise `forward_dynamics`."""
    if Minv is None:
        return forward_dynamics(model, q, qd, t, u, alpha=alpha, beta=beta, method=method, f_ext=f_ext)
    u = jnp.asarray(u, q.dtype)
    terms = dynamics_terms(model, q, qd, t, alpha, beta)
    f = _small.matmul(terms.H, u) - terms.C  # unrolled: fuses across the batch (DESIGN 6)
    if f_ext is not None:
        f = f + f_ext
    return _small.schur_solve(Minv, terms.phi.jac, f, terms.b)


def rk4(accel: Callable, q: Array, qd: Array, t, dt) -> tuple[Array, Array, Any]:
    """One classical RK4 step of q'' = a(q, q', t) over [t, t + dt].

    Arguments:
        accel: ``accel(q, qd, t) -> (qdd, aux)``; aux of the first stage (at (q, qd, t)) is returned.

    Returns:
        (q_next, qd_next, aux_of_first_stage).
    """
    k1v, aux = accel(q, qd, t)
    k1q = qd
    k2q, k2v = qd + 0.5 * dt * k1v, accel(q + 0.5 * dt * k1q, qd + 0.5 * dt * k1v, t + 0.5 * dt)[0]
    k3q, k3v = qd + 0.5 * dt * k2v, accel(q + 0.5 * dt * k2q, qd + 0.5 * dt * k2v, t + 0.5 * dt)[0]
    k4q, k4v = qd + dt * k3v, accel(q + dt * k3q, qd + dt * k3v, t + dt)[0]
    qn = q + dt / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
    qdn = qd + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return qn, qdn, aux


def _rk4(model, Minv, q, qd, t, dt, u_of, alpha, beta, method, force):
    """RK4 of `rk4_step`; also returns the multipliers of the first stage (at (q, qd, t))."""

    def deriv(q_, qd_, t_):
        f = None if force is None else force(t_)
        return _plant_accel(model, Minv, q_, qd_, t_, u_of(t_), alpha, beta, method, f)

    return rk4(deriv, q, qd, t, dt)


def simulate(
    model: Model,
    q0: Array,
    qd0: Array,
    ts: Array,
    u: Union[Array, Callable],
    *,
    alpha=DEFAULT_ALPHA,
    beta=DEFAULT_BETA,
    method: str = "hypermatrix",
    substeps: int = 1,
    throw: bool = False,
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
        method: forward-dynamics formulation, see `forward_dynamics`.
        substeps: RK4 steps per grid interval.
        throw: raise `SolverError` if a state became non-finite.

    Returns:
        `Trajectory` with q, qd, u, lam on the grid and a per-step status (NONFINITE once the state
        stops being finite).
    """
    if method not in METHODS:
        raise ValueError(f"simulate: method must be one of {METHODS}, got {method!r}")
    q0, qd0 = checks.state(model, q0, qd0, "simulate")
    ts = checks.time_grid(ts, "simulate", dtype=q0.dtype)
    dims = model.dims(q0)
    N = ts.shape[0]
    if callable(u):
        u_of = u
        us = None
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

    def u_at(k, t):
        return u_of(t) if us is None else us[k]

    def step(carry, k):
        q, qd = carry
        t = ts[k]
        uk = u_at(k, t)
        _, lam = forward_dynamics(model, q, qd, t, uk, alpha=alpha, beta=beta, method=method)
        t_next = ts[jnp.minimum(k + 1, N - 1)]
        h = (t_next - t) / substeps
        uin = u_of if us is None else uk

        def sub(c, j):
            qq, vv = c
            return rk4_step(model, qq, vv, t + j * h, h, uin, alpha=alpha, beta=beta, method=method), None

        (qn, qdn), _ = jax.lax.scan(sub, (q, qd), jnp.arange(substeps, dtype=q0.dtype))
        finite = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(qd))
        st = jnp.where(finite, Status.SUCCESS, Status.NONFINITE).astype(jnp.int32)
        return (qn, qdn), (q, qd, uk, lam, st)

    _, (q, qd, uu, lam, st) = jax.lax.scan(step, (q0, qd0), jnp.arange(N))
    traj = Trajectory(ts, q, qd, uu, lam, st)
    if throw:
        raise_on_failure(st, "simulate")
    return traj


# ------------------------------------------------------------------------------------------------
# Closed loop (DESIGN section 5)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Plant:
    """The simulated plant of a closed loop: its own model (parameters may differ from the
    controller's) and the Baumgarte gains of its integrator (3.27).

    Arguments:
        model: the plant `Model` (e.g. ``controller_model.replace(params=mismatched)``).
        alpha, beta: Baumgarte gains of the plant's stabilised index-1 form (3.28).
        method: forward-dynamics formulation (static).
    """

    model: Model
    alpha: Any = DEFAULT_ALPHA
    beta: Any = DEFAULT_BETA
    method: str = dataclasses.field(default="hypermatrix", metadata=dict(static=True))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Rollout:
    """A closed-loop time history on the control grid t (N,).

    Fields:
        t: (N,); q, qd: (N, n) true plant state at t[k]; u: (N, l) input applied on
        [t[k], t[k+1]) (zero-order hold); lam: (N, m) plant multipliers at t[k];
        servo_error: (N, l) sigma(q[k], t[k]) of the controller's task at the true state;
        constraint_error: (N, m) phi(q[k], t[k]) of the plant; status: (N,) controller or plant
        `Status` per step.
    """

    t: Array
    q: Array
    qd: Array
    u: Array
    lam: Array
    servo_error: Array
    constraint_error: Array
    status: Array


def closed_loop(
    plant: Union[Plant, Model],
    controller: Any,
    q0: Array,
    qd0: Array,
    ts: Array,
    *,
    substeps: int = 1,
    disturbance: Callable | None = None,
    disturbance_std=0.0,
    noise_std=0.0,
    key: Array | None = None,
    throw: bool = False,
    checkpoint: bool = False,
    unroll: int = 1,
) -> Rollout:
    """Run a controller against a plant as one `lax.scan` (jit-, vmap- and grad-able).

    At each control time t[k] the controller sees the (optionally noisy) plant state and returns
    u[k], held constant (zero-order hold) while the plant integrates `substeps` RK4 steps to t[k+1].

    Arguments:
        plant: a `Plant` or a `Model` (then default Baumgarte gains).
        controller: an object with ``init(q0, qd0, t0) -> state`` and
            ``step(state, q, qd, t, dt) -> (u, state, status)``: `LagrangeCTC`, `DiscretizationCTC`.
        q0, qd0: (n,) initial plant state (consistent with the plant's constraints).
        ts: (N,) increasing control sample times.
        substeps: plant RK4 steps per control interval.
        disturbance: optional deterministic generalised force d(t) -> (n,) on the plant.
        disturbance_std: standard deviation of a random generalised force, drawn per sample and
            held (seeded by `key`); scalar or (n,).
        noise_std: standard deviation of measurement noise on q and qd (seeded by `key`).
        key: `jax.random` key for the random disturbance and noise (required if either is nonzero).
        throw: raise `SolverError` if any step failed (concrete results only).
        checkpoint: wrap the scan body in `jax.checkpoint` (rematerialisation): reverse-mode
            gradients then store only the carry (q, qd, controller state) per step and recompute
            each step's internals, so gradient memory grows with the horizon by the carry size
            only.  Results are identical; forward cost is unchanged, the backward pass recomputes.
        unroll: control steps per iteration of the scan's loop (`jax.lax.scan(unroll=...)`):
            2 lets XLA fuse across two steps (W1 bench: ~10 % more throughput on a CPU) at about
            twice the compile time; same results.

    Returns:
        `Rollout`.
    """
    if isinstance(plant, Model):
        plant = Plant(plant)
    if not isinstance(plant, Plant):
        raise TypeError(f"closed_loop: argument 'plant' must be a jaxctc.Plant or Model, got {type(plant).__name__}")
    if not (hasattr(controller, "init") and hasattr(controller, "step")):
        raise TypeError(
            "closed_loop: argument 'controller' must have init(q0, qd0, t0) and step(state, q, qd, t, dt) "
            f"(e.g. jaxctc.LagrangeCTC), got {type(controller).__name__}"
        )
    model = plant.model
    q0, qd0 = checks.state(model, q0, qd0, "closed_loop")
    ts = checks.time_grid(ts, "closed_loop", dtype=q0.dtype)
    checks.consistent(model, q0, qd0, ts[0], "closed_loop")
    substeps = checks.positive_int(substeps, "substeps", "closed_loop")
    unroll = checks.positive_int(unroll, "unroll", "closed_loop")
    random = not (_is_zero(disturbance_std) and _is_zero(noise_std))
    if random and key is None:
        raise ValueError("closed_loop: a nonzero 'disturbance_std' or 'noise_std' needs a jax.random 'key'")
    if hasattr(controller, "check"):
        controller.check(q0)
    N, n = ts.shape[0], q0.shape[0]
    keys = jax.random.split(key, N) if random else jnp.zeros((N, 2), jnp.uint32)
    servo = controller.servo
    Minv = _plant_minv(model, q0, plant.method)  # constant M: factored once per rollout

    def step(carry, k):
        q, qd, cstate = carry
        t = ts[k]
        t_next = ts[jnp.minimum(k + 1, N - 1)]
        dt = t_next - t
        if random:
            kn, kd = jax.random.split(keys[k])
            qm = q + noise_std * jax.random.normal(kn, (n,), q.dtype)
            qdm = qd + noise_std * jax.random.normal(jax.random.fold_in(kn, 1), (n,), q.dtype)
            f_rand = disturbance_std * jax.random.normal(kd, (n,), q.dtype)
        else:
            qm, qdm, f_rand = q, qd, None
        u, cstate, cstatus = controller.step(cstate, qm, qdm, t, dt)

        def force(tt):
            f = jnp.zeros((n,), q.dtype) if disturbance is None else disturbance(tt)
            return f if f_rand is None else f + f_rand

        use_force = disturbance is not None or f_rand is not None
        h = dt / substeps
        fc = force if use_force else None
        u_of = lambda _t: u  # noqa: E731  zero-order hold
        # the first substep's first RK4 stage is at (q, qd, t, u): its multipliers are the output
        qn, qdn, lam = _rk4(model, Minv, q, qd, t, h, u_of, plant.alpha, plant.beta, plant.method, fc)
        if substeps > 1:

            def sub(c, j):
                qq, vv = c
                qq, vv, _ = _rk4(model, Minv, qq, vv, t + j * h, h, u_of, plant.alpha, plant.beta, plant.method, fc)
                return (qq, vv), None

            (qn, qdn), _ = jax.lax.scan(sub, (qn, qdn), jnp.arange(1, substeps, dtype=q0.dtype))
        finite = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(qd)) & jnp.all(jnp.isfinite(u))
        st = jnp.where(finite, cstatus, Status.NONFINITE).astype(jnp.int32)
        out = (q, qd, u, lam, servo(q, t), model.phi(q, t), st)
        return (qn, qdn, cstate), out

    c0 = controller.init(q0, qd0, ts[0])
    body = jax.checkpoint(step, prevent_cse=False) if checkpoint else step
    _, (q, qd, u, lam, se, ce, st) = jax.lax.scan(body, (q0, qd0, c0), jnp.arange(N), unroll=unroll)
    roll = Rollout(ts, q, qd, u, lam, se, ce, st)
    if throw:
        raise_on_failure(st, "closed_loop")
    return roll


def _is_zero(x) -> bool:
    return checks.is_concrete(x) and bool(np.all(np.asarray(x) == 0))
