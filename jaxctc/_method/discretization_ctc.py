"""`DiscretizationCTC`: computed torque control by one implicit step of the direct discretization
per sample (docs/theory.md, section 4B, "Feedback"), sharing the residual and the Newton step of
`Discretization`."""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks as checks, _config
from .._controller import ControlOutput, Controller
from .._kinematics import servo_levels
from .._model import Model, ServoConstraint
from .._status import Status
from .._numerics.monitor import MONITOR_WINDOW
from .._numerics.newton import equilibrate
from .discretization import implicit_step, input_relative_degree, static_inputs

__all__ = ["DiscretizationCTC", "MAX_RELATIVE_DEGREE"]

#: the largest relative degree of an input (`input_relative_degree`) that `DiscretizationCTC` takes:
#: its one-step inversion is calibrated up to 4 (docs/calibration.md) and diverges at 6
MAX_RELATIVE_DEGREE = 4

#: the 4th-difference stencil of the accuracy monitor
_D4 = np.array([1.0, -4.0, 6.0, -4.0, 1.0])

Array = jax.Array


class _CTCState(NamedTuple):
    """DiscretizationCTC state: Newton warm start z = (v, lam, u); for the accuracy monitor the
    last four inputs and two 4th differences of u, the running input peak, the number of samples so
    far and the samples since the monitor's last excess."""

    z: Array
    u_hist: Array
    d4_hist: Array
    peak: Array
    count: Array
    since: Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DiscretizationCTC(Controller):
    """Direct-discretization computed torque control with PD-modified servo-constraints
    (docs/theory.md, section 4B).

    At each sample, from the measured state (q, q') at t, one step over the sample time h = dt is
    solved by Newton for (v1, lam, u) such that the servo-constraints at t + h equal the servo
    error prescribed by the PD law  e'' + K_D e' + K_P e = 0  from the measured e = sigma,
    e' = sigma', i.e. q_c'' = q_c^d'' + K_D (q_c^d' - q_c') + K_P (q_c^d - q_c) for the coordinate
    form.  The step predicts what the plant does under the input held over [t, t + h) (the
    zero-order hold of `closed_loop`): constant acceleration a = (v1 - q') / h, so the plant is at
    q1 = q + h q' + h^2/2 a = q + h/2 (q' + v1) at t + h, where phi and the task are imposed (the
    dynamics rows are backward Euler's, at q + h v1); the PD law is discretised with the same
    held motion (`target_error`).  The servo error then vanishes with h (first order; it did not
    with the backward-Euler position q + h v1 = q + h q' + h^2 a, which moves twice as far and
    left a bias of about q_c^d''/(2 K_P) at every h: issue 33; docs/theory.md, section 4B,
    "Feedback").  Works for tangential problems, where `LagrangeCTC` cannot, but differentiates
    the task numerically: below a few ms the input is dominated by amplified round-off; the
    accuracy monitor then reports `Status.ACCURACY_LOST` (`DerivativeArrayCTC` has no such floor).

    Arguments:
        model, servo: the controller's model and the task.
        dt: discretisation step; None (default) uses the sample time that `closed_loop` passes.
            When given, `check` raises if it differs from the sample time.
        kp, kd: PD gains (scalars or (l,) vectors).
        tol, max_iter: Newton settings.
        rtol: accuracy monitor: ACCURACY_LOST when the high-frequency content of the input
            (|D4 u| / 16 over the last five samples) exceeds rtol times its running peak (None: off);
            that content counts in full where it alternates in sign from sample to sample (a
            growing sampled mode), elsewhere only up to the bound on the round-off of the step's
            solve (`roundoff_bound`): the smooth start of an input from rest is no noise.
    """

    model: Model
    servo: ServoConstraint
    dt: Any = None
    kp: Any = 100.0
    kd: Any = 20.0
    tol: float = dataclasses.field(default=1e-10, metadata=dict(static=True))
    max_iter: int = dataclasses.field(default=20, metadata=dict(static=True))
    rtol: Any = 0.01

    def init(self, q0: Array, qd0: Array, t0) -> _CTCState:
        """Warm start (v, lam, u) from the least-squares static solve; empty monitor history."""
        lam0, u0 = static_inputs(self.model, q0, qd0, t0)
        l = u0.shape[0]
        return _CTCState(
            jnp.concatenate([qd0, lam0, u0]), jnp.zeros((4, l), q0.dtype), jnp.zeros((2, l), q0.dtype),
            jnp.zeros((l,), q0.dtype), jnp.asarray(0),
            jnp.asarray(2 * MONITOR_WINDOW + 1),
        )

    def target_error(self, q, qd, t, dt):
        """Servo error at t + dt prescribed by e'' + K_D e' + K_P e = 0 over one held-input sample:
        a constant error acceleration a_e over [t, t + dt] (the zero-order hold, as the plant's
        input), e1 = e + h e' + h^2/2 a_e, e1' = e' + h a_e, with a_e = -K_P e1 - K_D e1' (implicit,
        at t + dt), i.e.  e1 = ((1 + h K_D) e + h (1 + h K_D / 2) e') / (1 + h K_D + h^2 K_P / 2)."""
        lv = servo_levels(self.servo, q, qd, t)
        h, kp, kd = dt, jnp.asarray(self.kp, q.dtype), jnp.asarray(self.kd, q.dtype)
        # [1 + h^2 kp/2, h^2 kd/2; h kp, 1 + h kd] [e1; ed1] = [e + h ed; ed]
        det = (1 + h * kd) + 0.5 * h * h * kp
        return ((1 + h * kd) * lv.value + h * (1 + 0.5 * h * kd) * lv.vel) / det

    def step(self, state: _CTCState, q: Array, qd: Array, t, dt) -> ControlOutput:
        """Input for the coming sample from the measured state (q, qd) at time t."""
        h = dt if self.dt is None else jnp.asarray(self.dt, q.dtype)
        dims = self.model.dims(q)
        e1 = self.target_error(q, qd, t, h)
        servo = self.servo

        def servo_fn(q1, t1):
            return servo(q1, t1) - e1

        # the held-input (zero-order-hold) step: constant acceleration a = (v1 - qd) / h over the
        # sample, so the plant is at q1 = q + h qd + h^2/2 a = (q + h/2 qd) + h/2 v1 at t + h, where
        # phi and the task are imposed; the dynamics rows are backward Euler's, at q + h v1
        held = (q + 0.5 * h * qd, 0.5 * h)
        _, sol = implicit_step(self.model, servo_fn, q, qd, state.z, t + h, h, dims, self.tol, self.max_iter,
                               held=held)
        u = sol.z[dims.n + dims.m :]
        hist = jnp.concatenate([state.u_hist[1:], u[None]], axis=0)
        peak = jnp.maximum(state.peak, jnp.abs(u))
        status = sol.status
        d4 = state.u_hist.T @ _D4[:4] + u * _D4[4]  # this sample's 4th difference (signed), (l,)
        since = state.since
        if self.rtol is not None:
            # |D4 u| / 16 measures noise, but also the smooth input's own h^4 d4u/dt4: large next
            # to the running peak where u starts from rest like a power of t, or where a coarse
            # sample time resolves a swing in a few samples.  It counts in full where it has the
            # signature of a sampled mode of the loop: alternating in sign over three samples (a
            # mode near z = -1, where accumulated round-off lives) or more than doubling (an
            # unstable one); elsewhere only up to the round-off this step's solve can put into u
            # (`roundoff_bound`), which a smooth input cannot reach.  A sample within
            # MONITOR_WINDOW samples after one over rtol is flagged too (the error of a noisy
            # input spreads over a few samples, as in `input_error_estimate`).
            # the rounding of the task's own evaluation: its 4th difference over five times h/1024
            # apart at the measured q (the q-dependent part cancels, the smooth time-dependent part
            # is (h/1024)^4 d4p/dt4, negligible: what is left is the rounding of the reference)
            times = t + (h / 1024.0) * jnp.arange(5, dtype=q.dtype)
            task_noise = jnp.abs(jax.vmap(lambda tk: servo(q, tk))(times).T @ _D4) / 16.0
            bound = roundoff_bound(sol, qd, held, dims, task_noise)
            d1, d2 = state.d4_hist[1], state.d4_hist[0]  # the previous sample's, the one before
            alternating = (d4 * d1 < 0) & (d1 * d2 < 0)
            growing = jnp.abs(d4) > 2.0 * jnp.maximum(jnp.abs(d1), jnp.abs(d2))
            noise = jnp.where(alternating | growing, jnp.abs(d4), jnp.minimum(jnp.abs(d4), 4.0 * bound)) / 4.0
            over = (state.count >= 6) & jnp.any((noise > 0.5 * self.rtol * peak) & (peak > 0))
            since = jnp.where(over, 0, state.since + 1)
            lost = since <= 2 * MONITOR_WINDOW
            status = jnp.where((status == Status.SUCCESS) & lost, Status.ACCURACY_LOST, status).astype(jnp.int32)
        d4_hist = jnp.stack([state.d4_hist[1], d4])
        return ControlOutput(u, _CTCState(sol.z, hist, d4_hist, peak, state.count + 1, since), status)

    def check(self, q0, qd0=None, t0=0.0, dt=None) -> None:
        """Raise on a bad model, task or gain at q0 (the checks every controller shares), a bad option
        (dt, tol, max_iter, rtol), a given `dt` that differs from the sample time or an input of
        relative degree above `MAX_RELATIVE_DEGREE`; warn on float32."""
        checks.controller_task(self, q0, t0, "DiscretizationCTC")  # model, servo (l,), gains, start
        checks.positive_int(self.max_iter, "max_iter", "DiscretizationCTC")
        checks.positive_tol(self.tol, "tol", "DiscretizationCTC")
        if self.rtol is not None:
            checks.positive_tol(self.rtol, "rtol", "DiscretizationCTC")
        if self.dt is not None and dt is not None and checks.is_concrete(dt) and checks.is_concrete(self.dt):
            if not np.isclose(float(self.dt), float(dt), rtol=1e-9, atol=0.0):
                raise ValueError(
                    f"DiscretizationCTC: 'dt' = {float(self.dt):g} s differs from the sample time "
                    f"{float(dt):g} s of the time grid; leave dt=None to use the sample time"
                )
        self._check_relative_degree(q0, qd0, t0)
        checks.warn_float32((q0,), "DiscretizationCTC")

    def _check_relative_degree(self, q0, qd0, t0) -> None:
        """Refuse a task with an input of relative degree above `MAX_RELATIVE_DEGREE` (at a
        concrete start): the one-step inversion is unstable there."""
        q0 = jnp.asarray(q0)
        qd0 = jnp.zeros_like(q0) if qd0 is None else jnp.asarray(qd0)
        if _config.staging() or not all(checks.is_concrete(x) for x in jax.tree_util.tree_leaves((q0, qd0, t0))):
            return
        rdeg = np.asarray(input_relative_degree(self.model, self.servo, q0, qd0, jnp.asarray(t0, q0.dtype)))
        if rdeg.max() > MAX_RELATIVE_DEGREE:
            j = int(np.argmax(rdeg))
            name = self.model.name_of("u", rdeg.shape[0])[j]
            raise ValueError(
                f"DiscretizationCTC: input {name!r} reaches the task only through derivative {int(rdeg[j])} of "
                f"sigma (relative degree {int(rdeg[j])} > {MAX_RELATIVE_DEGREE}): the one-step inversion is "
                "unstable there (on a chain of three cars its inputs are off by 15-440 % from the first "
                "samples and the loop diverges, after 0.4 s at a 16 ms sample time, 0.02 s at 0.25 ms; "
                "docs/calibration.md); use DerivativeArrayCTC"
            )


def roundoff_bound(sol, va: Array, held, dims, task_noise: Array) -> Array:
    """Bound (l,) on the round-off that the held-input step's solution z = (v1, lam, u) (a
    `NewtonSolution`) can carry in u: |J^-1|_u (eps |terms| + |F(z)|), with F(z) and J = dF/dz at
    z as the Newton's last iteration evaluated them, where
    eps |terms| bounds the rounding of each residual row (dynamics: |J_v| (|v1| + |va|) +
    |J_(lam,u)| |(lam, u)|; phi and the task at qs = qb + cb v1: |F_q| |qs| = |J_v| |qs| / cb)
    and |F(z)| is what the Newton left; the task rows add twice `task_noise` (l,), the rounding of
    the task's own evaluation (|D4| / 16 of sigma(q, t) over five times h/1024 apart at the
    measured q, e.g. of a high-degree reference polynomial, which no Jacobian shows; it enters
    both the task row and its PD target).  On the equilibrated system (`equilibrate`),
    J^-1 = C Js^-1 R."""
    n, m = dims.n, dims.m
    z, F, J = sol.z, sol.value, sol.jacobian
    eps = jnp.finfo(z.dtype).eps
    qb, cb = held
    av = jnp.abs(J[:, :n])
    v1 = z[:n]
    position = av[n:] @ jnp.abs(qb + cb * v1) / cb
    dyn = av[:n] @ (jnp.abs(v1) + jnp.abs(va)) + jnp.abs(J[:n, n:]) @ jnp.abs(z[n:])
    terms = jnp.concatenate([dyn, position])
    measured = jnp.concatenate([jnp.zeros(n + m, z.dtype), 2.0 * task_noise])
    r, c = equilibrate(J)
    Js = r[:, None] * J * c[None, :]
    E = jnp.eye(z.shape[0], dtype=z.dtype)[:, n + m :]
    Y = jnp.linalg.solve(Js.T, E)  # (k, l): the u rows of Js^-1, transposed
    return c[n + m :] * (jnp.abs(Y).T @ (r * (eps * terms + jnp.abs(F) + measured)))
