"""`DiscretizationCTC`: computed torque control by one implicit step of the direct discretization
per sample (docs/theory.md, section 4B, "Feedback"), sharing the residual and the Newton step of
`Discretization`."""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks as checks
from .._controller import ControlOutput, Controller
from .._kinematics import servo_levels
from .._model import Model, ServoConstraint
from .._status import Status
from .discretization import implicit_step, static_inputs

__all__ = ["DiscretizationCTC"]

Array = jax.Array


class _CTCState(NamedTuple):
    """DiscretizationCTC state: Newton warm start z = (v, lam, u), the last four inputs, the
    running input peak and the number of samples so far (for the accuracy monitor)."""

    z: Array
    u_hist: Array
    peak: Array
    count: Array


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
            (|D4 u| / 16 over the last five samples) exceeds rtol times its running peak (None: off).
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
            jnp.concatenate([qd0, lam0, u0]), jnp.zeros((4, l), q0.dtype), jnp.zeros((l,), q0.dtype), jnp.asarray(0)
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
        _, sol = implicit_step(self.model, servo_fn, q, qd, state.z, t + h, h, dims, self.tol, self.max_iter,
                               held=(q + 0.5 * h * qd, 0.5 * h))
        u = sol.z[dims.n + dims.m :]
        hist = jnp.concatenate([state.u_hist[1:], u[None]], axis=0)
        peak = jnp.maximum(state.peak, jnp.abs(u))
        status = sol.status
        if self.rtol is not None:
            window = jnp.concatenate([state.u_hist, u[None]], axis=0)
            noise = jnp.abs(window[0] - 4 * window[1] + 6 * window[2] - 4 * window[3] + window[4]) / 16.0
            lost = (state.count >= 4) & jnp.any((noise > self.rtol * peak) & (peak > 0))
            status = jnp.where((status == Status.SUCCESS) & lost, Status.ACCURACY_LOST, status).astype(jnp.int32)
        return ControlOutput(u, _CTCState(sol.z, hist, peak, state.count + 1), status)

    def check(self, q0, qd0=None, t0=0.0, dt=None) -> None:
        """Raise on a bad model, task or gain at q0 (`jaxctc._checks.controller_task`), a bad option
        (dt, tol, max_iter, rtol) or a given `dt` that differs from the sample time; warn on float32."""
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
        checks.warn_float32((q0,), "DiscretizationCTC")
