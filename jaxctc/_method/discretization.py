"""Direct discretization of the DAE with the servo-constraints (docs/theory.md, section 4B).

At every new time t_{k+1} the discretised dynamics (3.1), the geometric constraints (3.2) and the
servo-constraints (3.3) (or their PD-modified form) are solved by the scaled Newton of `newton`
for (v_{k+1}, lam_{k+1}, u_{k+1}), warm-started from the previous step, the first guess of
(lam, u) from a least-squares static solve.  Schemes: backward Euler (order 1) and BDF2 in
position form (order 2; its first step is backward Euler).

Imposing sigma = 0 on sampled values differentiates the task numerically r times (r the relative
degree): round-off in sigma is amplified about 2^r / h^r, so below some step the inputs get worse
as h shrinks.  An accuracy monitor estimates the input error (truncation, from the differences of
u, plus the round-off noise, from the high-frequency content of u) and reports
`Status.ACCURACY_LOST` where it exceeds `rtol` times the input's peak.  `DerivativeArray`
(section 4D) has no such floor.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks as checks
from .._controller import ControlOutput, Controller
from .base import InverseDynamicsMethod
from .._kinematics import constraint_jacobian, servo_levels
from .._numerics.monitor import MONITOR_WINDOW, _stencil, _window_max, input_error_estimate
from .._numerics.loops import entangle
from .._model import Model, ServoConstraint
from .._numerics.newton import _newton
from .._simulate import Trajectory
from .._status import Status

__all__ = ["Discretization", "DiscretizationCTC", "static_inputs", "implicit_step", "SCHEMES"]

Array = jax.Array

#: The implicit schemes of `Discretization`.
SCHEMES = ("be", "bdf2")


def static_inputs(model: Model, q: Array, qd: Array, t) -> tuple[Array, Array]:
    """Least-squares static guess for (lam, u): [A^T, -H] [lam; u] = -C (q'' = 0).

    The first Newton solve of direct discretization needs consistent multipliers and inputs:
    with lam = 0, u = 0 the Jacobian can be exactly singular (docs/theory.md, section 4B).
    """
    A = constraint_jacobian(model, q, t)
    K = jnp.concatenate([A.T, -model.H(q)], axis=1)
    y = jnp.linalg.lstsq(K, -model.C(q, qd, t))[0]
    m = A.shape[0]
    return y[:m], y[m:]


def _residual_parts(model: Model, servo_fn, qa, va, t_next, c, dims, held=None):
    """z -> (F(z), A(q1), H(q1)): the residual of `_residual` with the constraint Jacobian and
    the input matrix it used (each traced once).  held: None (the implicit schemes of
    `Discretization`), or (qb, cb): phi and servo_fn are then imposed at qb + cb v_{k+1} instead
    of at q_{k+1} (the held-input step of `DiscretizationCTC`); the dynamics rows stay at q_{k+1}."""
    n, m = dims.n, dims.m

    def parts(z):
        v1, lam, u = z[:n], z[n : n + m], z[n + m :]
        q1 = qa + c * v1
        qs = q1 if held is None else held[0] + held[1] * v1
        A, H = constraint_jacobian(model, q1, t_next), model.H(q1)
        dyn = model.M(q1) @ (v1 - va) + c * (model.C(q1, v1, t_next) + A.T @ lam - H @ u)
        return jnp.concatenate([dyn, model.phi(qs, t_next), servo_fn(qs, t_next)]), A, H

    return parts


def _residual(model: Model, servo_fn, qa, va, t_next, c, dims):
    """Residual of the implicit one-step discretisation of (3.1), (3.2), (3.3) at t_{k+1} for
    z = (v_{k+1}, lam, u):  q_{k+1} = qa + c v_{k+1},  M (v_{k+1} - va) + c (C + A^T lam - H u) = 0,
    phi(q_{k+1}) = 0, servo_fn(q_{k+1}) = 0.  Backward Euler: qa = q_k, va = v_k, c = h; BDF2:
    qa = (4 q_k - q_{k-1}) / 3, va = (4 v_k - v_{k-1}) / 3, c = 2 h / 3 (docs/theory.md, 4B)."""
    parts = _residual_parts(model, servo_fn, qa, va, t_next, c, dims)
    return lambda z: parts(z)[0]


def _value_and_jac(model: Model, servo_fn, qa, va, t_next, c, dims, held=None):
    """z -> (F(z), dF/dz) for the residual F of `_residual`, using its structure: (lam, u) enter
    only the dynamics rows, linearly, through c (A(q1)^T lam - H(q1) u), so their Jacobian columns
    are [c A(q1)^T; 0; 0] and [-c H(q1); 0; 0] (q1 does not depend on them); only the n columns of
    v1 take a forward-mode pass (`jax.jacfwd`), which also returns F(z), A(q1) and H(q1).  Same
    residual and Jacobian as ``jax.jacfwd(F)`` (to round-off), with n instead of n + m + l
    tangent directions.  held: as in `_residual_parts` (phi and servo_fn depend on v1 alone there
    too)."""
    n, m = dims.n, dims.m
    parts = _residual_parts(model, servo_fn, qa, va, t_next, c, dims, held)

    def fj(z):
        lam, u = z[n : n + m], z[n + m :]

        def of_v(v1):
            y, A, H = parts(jnp.concatenate([v1, lam, u]))
            return y, (y, A, H)

        J_v, (y, A, H) = jax.jacfwd(of_v, has_aux=True)(z[:n])
        rest = jnp.zeros((y.shape[0] - n, m + H.shape[1]), y.dtype)
        J_lu = jnp.concatenate([jnp.concatenate([c * A.T, -c * H], axis=1), rest], axis=0)
        return y, jnp.concatenate([J_v, J_lu], axis=1)

    return lambda z: parts(z)[0], fj


def implicit_step(model, servo_fn, qa, va, z_guess, t_next, c, dims, tol, max_iter, held=None):
    """One implicit step (`_residual`) by the scaled Newton of `newton` (Jacobian by
    `_value_and_jac`); returns (q_{k+1}, NewtonSolution).  held: None, or (qb, cb) of
    `_residual_parts`; q_{k+1} is then qb + cb v_{k+1}, where phi and the task were imposed."""
    F, fj = _value_and_jac(model, servo_fn, qa, va, t_next, c, dims, held)
    sol = _newton(F, fj, z_guess, tol=tol, max_iter=max_iter)
    v1 = sol.z[: dims.n]
    return (qa + c * v1 if held is None else held[0] + held[1] * v1), sol


def _history(bdf2, q, v, qp, vp, h):
    """(qa, va, c) of `_residual` for the step from (q, v) (previous: (qp, vp)) of size h: BDF2
    where the bool `bdf2` is set (from the second step on), else backward Euler (exactly q, v, h)."""
    qa = jnp.where(bdf2, (4.0 * q - qp) / 3.0, q)
    va = jnp.where(bdf2, (4.0 * v - vp) / 3.0, v)
    return qa, va, jnp.where(bdf2, 2.0 * h / 3.0, h)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Discretization(InverseDynamicsMethod):
    """Inverse dynamics by direct discretization (docs/theory.md, section 4B): one scaled Newton
    solve of the discretised DAE with phi = 0 and sigma = 0 at every new time.

    Arguments:
        scheme: "be" (backward Euler, order 1) or "bdf2" (BDF2 in position form, order 2).
        tol, max_iter: Newton tolerance on the scaled residual and iteration bound.
        align: report each input at the time it acts.  Backward Euler lags a quantity that
            reaches sigma through r time derivatives by r/2 samples, so the forces (lam) are
            shifted by one sample and each input u_j by r_j / 2 samples, r_j its relative degree
            (the lowest derivative of sigma in which u_j appears, `input_relative_degree`: 2
            when it acts at acceleration level, 4 for a force through a cable, 2k at the end of a
            chain of k springs).  BDF2 has no lag: nothing is shifted.
        rtol: the accuracy monitor's tolerance: a step whose estimated input error (truncation +
            round-off noise, `input_error_estimate`) exceeds rtol times the input's peak over the
            grid (a lower bound of it: max |u| - estimated error) gets `Status.ACCURACY_LOST`; a
            step whose estimate is unavailable (within two samples of a failed solve) takes that
            failure's status; None: no monitor.
        input_degrees: (l,) relative degree of each input (`input_relative_degree`), used by
            `align` (BE) and by BDF2's start; None (default): found at the start of the grid,
            eagerly by `inverse_dynamics` (`prepare`), or by the level-2 test under an outer jit.

    Needs a uniform grid.  The stats hold the Newton iterations, the scaled pivot ratio and the
    estimated input errors per step (`error_truncation`, `error_noise`, (N, l)).
    """

    uniform_grid: ClassVar[bool] = True
    float64_required: ClassVar[bool] = True

    scheme: str = dataclasses.field(default="be", metadata=dict(static=True))
    tol: float = dataclasses.field(default=1e-10, metadata=dict(static=True))
    max_iter: int = dataclasses.field(default=20, metadata=dict(static=True))
    align: bool = dataclasses.field(default=True, metadata=dict(static=True))
    rtol: Any = 0.01
    input_degrees: Any = None

    def check(self, model, servo, ts, q0, qd0, dims) -> None:
        if self.scheme not in SCHEMES:
            raise ValueError(f"Discretization: 'scheme' must be one of {SCHEMES}, got {self.scheme!r}")
        checks.positive_int(self.max_iter, "max_iter", "Discretization")
        checks.positive_tol(self.tol, "tol", "Discretization")
        if self.rtol is not None:
            checks.positive_tol(self.rtol, "rtol", "Discretization")
        if self.input_degrees is not None and np.shape(self.input_degrees) != (dims.l,):
            raise ValueError(f"Discretization: 'input_degrees' must have shape ({dims.l},) (one per input), "
                             f"got {np.shape(self.input_degrees)}")

    def prepare(self, model, servo, ts, q0, qd0) -> "Discretization":
        """The method with `input_degrees` found at the (concrete) start: the Taylor test of
        `input_relative_degree` runs here, once, not inside the compiled march."""
        if self.input_degrees is not None or not (self.align or self.scheme == "bdf2"):
            return self
        return dataclasses.replace(self, input_degrees=input_relative_degree(model, servo, q0, qd0, ts[0]))

    def solve(self, model, servo, ts, q0, qd0):
        # backward Euler's error mixes lags of terms of different order, which the differences
        # of u underestimate: with the monitor, take it from the BDF2 solution of the same
        # equations (second order, so u_BE - u_BDF2 is BE's error to leading order; an embedded
        # estimate), marched beside it
        embedded = self.scheme == "be" and self.rtol is not None
        marches = _march(self, ("be", "bdf2") if embedded else (self.scheme,), model, servo, ts, q0, qd0)
        q, qd, u, lam, status, iters, rcond = marches[0]
        trunc, noise = input_error_estimate(u, self.scheme)
        if embedded:
            trunc = _window_max(jnp.maximum(trunc, jnp.abs(u - marches[1][2])), MONITOR_WINDOW)
        stats = dict(iterations=iters, rcond=rcond, error_truncation=trunc, error_noise=noise)
        if self.rtol is not None:
            # the estimates are meaningful only where every solve in their stencil succeeded
            solved = _stencil((status == Status.SUCCESS).astype(u.dtype)[:, None], (1.0,) * 5)[:, 0] == 5.0
            # the peak of the exact input is at least |u| - (estimated error) at every sample: a
            # lower bound, so a noise-dominated u cannot inflate the reference of rtol
            peak = jnp.max(jnp.where(solved[:, None], jnp.maximum(jnp.abs(u) - trunc - noise, 0.0), 0.0), axis=0)
            used = jnp.max(jnp.abs(u), axis=0) > 0
            lost = jnp.any((trunc + noise > self.rtol * peak[None, :]) & used[None, :], axis=1) & solved
            # a sample next to a failed solve has no estimate (and its input, aligned or
            # extrapolated, may come from that solve): never SUCCESS; it takes the failure's status
            unknown = ~solved & (status == Status.SUCCESS)
            cause = _window_max(status[:, None], 2)[:, 0]
            status = jnp.where(unknown, cause, jnp.where(lost, Status.ACCURACY_LOST, status)).astype(jnp.int32)
        return Trajectory(t=ts, q=q, qd=qd, u=u, lam=lam, status=status), stats




def _march(opts: Discretization, schemes: tuple, model, servo, ts, q0, qd0) -> list:
    """Run each scheme of `schemes` ("be", "bdf2" or both) over the grid: per scheme (q, qd, u,
    lam, status, iterations, rcond) on the grid, u and lam reported at the time they act (BE
    aligned if opts.align; BDF2's first r + 1 inputs extrapolated).  Two schemes share one
    time loop (their steps vmapped): one Newton solve to compile for both."""
    dims = model.dims(q0)
    n, m = dims.n, dims.m
    h_all = jnp.diff(ts)
    lam0, u0 = static_inputs(model, q0, qd0, ts[0])
    z0 = jnp.concatenate([qd0, lam0, u0])

    def solve_step(qa, va, z, t_next, c):
        return implicit_step(model, servo, qa, va, z, t_next, c, dims, opts.tol, opts.max_iter)

    def step(bdf2, carry, k):  # bdf2: the scheme, as data (False: backward Euler)
        q, v, qp, vp, z = carry
        qa, va, c = _history(bdf2, q, v, qp, vp, h_all[k])
        q1, sol = solve_step(qa, va, z, ts[k + 1], c)
        return (q1, sol.z[:n], q, v, sol.z), (q1, sol.z, sol.status, sol.iterations, sol.rcond)

    if "bdf2" not in schemes:
        init = entangle((q0, qd0, q0, qd0, z0), q0, qd0)  # batched as the steps will be (`_loops`)
        _, out = jax.lax.scan(functools.partial(step, False), init, jnp.arange(ts.shape[0] - 1))
        runs = [out]
    else:
        # BDF2's second-order start: the first interval by backward Euler with steps h and h/2,
        # Richardson-extrapolated (2 x fine - coarse), so BDF2's history is O(h^3) accurate (one
        # scan over the three solves: one Newton solve to compile, not three).  The one-step
        # solve is also backward Euler's first step.
        t1, h = ts[1], h_all[0]
        t_s, c_s = jnp.stack([ts[0] + 0.5 * h, t1, t1]), jnp.stack([0.5 * h, 0.5 * h, h])

        def start(carry, i):  # i = 0: to t0 + h/2 from the start; 1: on to t1; 2: to t1 in one step
            qa, za = (jnp.where(i == 1, a, b) for a, b in zip(carry, (q0, z0)))
            q1, sol = solve_step(qa, za[:n], za, t_s[i], c_s[i])
            return (q1, sol.z), (q1, sol)

        _, (qs3, s3) = jax.lax.scan(start, entangle((q0, z0), q0, qd0), jnp.arange(3))
        q1, z1 = 2.0 * qs3[1] - qs3[2], 2.0 * s3.z[1] - s3.z[2]
        first = {"bdf2": (q1, z1, jnp.max(s3.status), jnp.sum(s3.iterations), jnp.minimum(s3.rcond[2], s3.rcond[1])),
                 "be": (qs3[2], s3.z[2], s3.status[2], s3.iterations[2], s3.rcond[2])}
        firsts = [first[sc] for sc in schemes]
        carry = entangle([(f[0], f[1][:n], q0, qd0, f[1]) for f in firsts], q0, qd0)  # as the steps (`_loops`)
        flags = jnp.asarray([sc == "bdf2" for sc in schemes])
        ks = jnp.arange(1, ts.shape[0] - 1)
        if len(schemes) == 1:
            _, rest = jax.lax.scan(functools.partial(step, flags[0]), carry[0], ks)
            rest = [rest]
        else:
            stack = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *carry)
            _, rest = jax.lax.scan(lambda c, k: jax.vmap(step, (0, 0, None))(flags, c, k), stack, ks)
            rest = [jax.tree_util.tree_map(lambda x, i=i: x[:, i], rest) for i in range(len(schemes))]
        runs = [tuple(jnp.concatenate([a[None], b]) for a, b in zip(f, r)) for f, r in zip(firsts, rest)]
    if "bdf2" in schemes or opts.align:
        rdeg = (input_relative_degree(model, servo, q0, qd0, ts[0]) if opts.input_degrees is None
                else jnp.asarray(opts.input_degrees))
    results = []
    for scheme, (qs, zs, st, iters, rcond) in zip(schemes, runs):
        q = jnp.concatenate([q0[None], qs])
        qd = jnp.concatenate([qd0[None], zs[:, :n]])
        lam = jnp.concatenate([lam0[None], zs[:, n : n + m]])
        u = jnp.concatenate([u0[None], zs[:, n + m :]])
        status = jnp.concatenate([jnp.zeros((1,), jnp.int32), st])
        if scheme == "bdf2":
            # an input of relative degree r depends on r derivatives of the task, which the BDF2
            # recursion resolves only from its (r + 1)-th sample on: the inputs (and forces) at
            # the first r + 1 samples are quadratic extrapolations of the next three
            u, lam = (_extrapolate_start(x, jnp.max(rdeg) + 1) for x in (u, lam))
        if opts.align and scheme == "be":
            lam = _shift(lam, 1)
            u = _shift(u, _shifts(rdeg))
        iters = jnp.concatenate([jnp.zeros((1,), iters.dtype), iters])
        rcond = jnp.concatenate([jnp.ones((1,), rcond.dtype), rcond])
        results.append((q, qd, u, lam, status, iters, rcond))
    return results


def _extrapolate_start(x: Array, s) -> Array:
    """x[k] for k < s replaced by the quadratic through x[s], x[s+1], x[s+2] (s may be traced;
    nothing happens when the grid is too short)."""
    N = x.shape[0]
    s = jnp.minimum(s, N - 3)
    d = (jnp.arange(N) - s).astype(x.dtype)[:, None]
    x0, x1, x2 = (jax.lax.dynamic_index_in_dim(x, s + i, keepdims=False)[None] for i in range(3))
    ext = 0.5 * (d - 1) * (d - 2) * x0 - d * (d - 2) * x1 + 0.5 * d * (d - 1) * x2
    return jnp.where((d < 0) & (s >= 0), ext, x)


def input_relative_degree(model: Model, servo: ServoConstraint, q0, qd0, t0, *, max_order: int = 8):
    """(l,) relative degree of each INPUT: the lowest derivative of sigma in which u_j appears
    (in any output; docs/theory.md, section 4D).

    Level 2 from the coupling matrix sigma_q N H (`coupling`: a column that is nonzero); the
    inputs it leaves out are found by autodiff at concrete values (`_taylor._sensitivities`,
    d sigma^(k) / du0 along the constrained motion under the static inputs, the test of
    `relative_degree` taken per column, `_taylor._input_appearance`, truncation orders 2, 4, ...
    up to `max_order`; an input
    that reaches no output by then gets `max_order`).  Under jit (traced q0) only the level-2 test
    is possible (the Taylor sensitivities would be compiled into every trace): inputs it leaves
    out are taken as relative degree 4, the mechanical case (a force acting through a cable or a
    spring).
    """
    from .multipliers import coupling
    from .._numerics.taylor import _concrete, _input_appearance, _sensitivities

    col = coupling(model, servo, q0, t0).column_coupled
    if not _concrete(q0, qd0, t0, model, servo):
        return jnp.where(col, 2, 4)
    col = np.asarray(col)
    if col.all():
        return np.full(col.shape, 2)
    first = _input_appearance(*_sensitivities(model, servo, q0, qd0, t0, max_order, None, "jet", per_input=True))
    return np.where(col, 2, np.where(first >= 0, first, max_order))


def input_shifts(model: Model, servo: ServoConstraint, q0, qd0, t0) -> Array:
    """(l,) samples by which backward Euler lags each input: r_j / 2 for an input of relative
    degree r_j (`input_relative_degree`: the lowest derivative of sigma in which u_j appears),
    at least one.  Traceable (an int array)."""
    return _shifts(input_relative_degree(model, servo, q0, qd0, t0))


def _shifts(rdeg) -> Array:
    """r_j / 2, at least one: the lag of backward Euler for inputs of relative degrees rdeg."""
    return jnp.maximum(1, jnp.asarray(rdeg) // 2)


def _shift(x: Array, s) -> Array:
    """x[k] <- x[k + s] along axis 0, holding the last value at the end; s >= 0 an int or, for
    x of shape (N, l), an (l,) int array (one shift per column; may be traced)."""
    N = x.shape[0]
    k = jnp.arange(N)
    if x.ndim == 1:
        return x[jnp.minimum(k + s, N - 1)]
    idx = jnp.minimum(k[:, None] + jnp.broadcast_to(jnp.asarray(s), x.shape[1:2])[None, :], N - 1)
    return jnp.take_along_axis(x, idx, axis=0)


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
