"""Direct discretization of the DAE with the servo-constraints (docs/theory.md, section 4B).

At every new time t_{k+1} the discretised dynamics (3.1), the geometric constraints (3.2) and the
servo-constraints (3.3) (or their PD-modified form) are solved by the scaled Newton of `newton`
for (v_{k+1}, lam_{k+1}, u_{k+1}), warm-started from the previous step, the first guess of
(lam, u) from a least-squares static solve.  Schemes: backward Euler (order 1) and BDF2 in
position form (order 2; its first step is backward Euler).

Imposing sigma = 0 on sampled values differentiates the task numerically r times (r the relative
degree): round-off in sigma is amplified about 2^r / h^r, so below some step the inputs get worse
as h shrinks.  An accuracy monitor compares the inputs with the exact ones of the derivative array
on the same grid and reports `Status.ACCURACY_LOST` where they differ by more than `rtol` times the
input's peak; where that check is unavailable it estimates the error (truncation, from the
differences of u, plus the round-off noise, from the high-frequency content of u).  `DerivativeArray`
(section 4D) has no such floor.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, ClassVar, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks as checks
from .base import InverseDynamicsMethod
from .._kinematics import constraint_jacobian
from .._numerics.monitor import MONITOR_WINDOW, _stencil, _window_max, input_error_estimate
from .._numerics.loops import entangle
from .._model import Model, ServoConstraint
from .._numerics.newton import _newton
from .._simulate import Trajectory
from .derivative_array import derivative_array_inverse_dynamics
from .._status import Status

__all__ = ["Discretization", "static_inputs", "implicit_step", "SCHEMES"]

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
        rtol: the accuracy monitor's tolerance: a step whose input differs from the exact one
            of the derivative array on the same grid (`derivative_array_inverse_dynamics`,
            section 4D: pointwise for a flat task, along its reference trajectory with internal
            dynamics) by more than rtol times that input's peak gets `Status.ACCURACY_LOST`
            (failed solves keep their status).  Where the check is unavailable (the array's solve
            failed at that sample, neither Taylor mode gives the task structure, or the start is
            traced) the estimates decide: a step whose estimated input error (truncation +
            round-off noise, `input_error_estimate`; for BE the embedded |u_BE - u_BDF2| when no
            sample is checked) exceeds rtol times a lower bound of the input's peak; a step within
            two samples of a failed solve takes that failure's status.  None: no monitor.
        check_array: (mode, order, integrate) of the checking derivative array, found by
            `prepare` (`task_structure` at the concrete start, mode "jet", else "jvp"); ("none",
            0, False): no check; None (traced start): no check.
        input_degrees: (l,) relative degree of each input (`input_relative_degree`), used by
            `align` (BE) and by BDF2's start; None (default): found at the start of the grid,
            eagerly by `inverse_dynamics` (`prepare`), or by the level-2 test under an outer jit.

    Needs a uniform grid.  The stats hold the Newton iterations, the scaled pivot ratio, the
    estimated input errors per step (`error_truncation`, `error_noise`, (N, l), for information
    where the check decides), and with a monitor the check's |u - u*| (`error_check`, (N, l), NaN
    where unavailable) and where it was used (`error_checked`, (N,) bool; all False when the
    estimates decided throughout).
    """

    uniform_grid: ClassVar[bool] = True
    float64_required: ClassVar[bool] = True

    scheme: str = dataclasses.field(default="be", metadata=dict(static=True))
    tol: float = dataclasses.field(default=1e-10, metadata=dict(static=True))
    max_iter: int = dataclasses.field(default=20, metadata=dict(static=True))
    align: bool = dataclasses.field(default=True, metadata=dict(static=True))
    rtol: Any = 0.01
    input_degrees: Any = None
    check_array: Optional[tuple] = dataclasses.field(default=None, metadata=dict(static=True))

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
        from .._numerics.taylor import _concrete

        out = self
        if self.input_degrees is None and (self.align or self.scheme == "bdf2"):
            out = dataclasses.replace(out, input_degrees=input_relative_degree(model, servo, q0, qd0, ts[0]))
        if self.rtol is not None and self.check_array is None and _concrete(q0, qd0, ts, model, servo):
            out = dataclasses.replace(out, check_array=_check_array_options(model, servo, q0, qd0, ts[0]))
        return out

    def solve(self, model, servo, ts, q0, qd0):
        checked = self.rtol is not None and self.check_array is not None and self.check_array[0] != "none"
        # without the exact check, backward Euler's error (which mixes lags of terms of different
        # order, so its differences underestimate it) is taken from the BDF2 solution of the same
        # equations (second order: u_BE - u_BDF2 is BE's error to leading order; an embedded
        # estimate), marched beside it
        embedded = self.scheme == "be" and self.rtol is not None and not checked
        marches = _march(self, ("be", "bdf2") if embedded else (self.scheme,), model, servo, ts, q0, qd0)
        q, qd, u, lam, status, iters, rcond = marches[0]
        trunc, noise = input_error_estimate(u, self.scheme)
        if embedded:
            trunc = _window_max(jnp.maximum(trunc, jnp.abs(u - marches[1][2])), MONITOR_WINDOW)
        stats = dict(iterations=iters, rcond=rcond, error_truncation=trunc, error_noise=noise)
        if self.rtol is None:
            return Trajectory(t=ts, q=q, qd=qd, u=u, lam=lam, status=status), stats
        # the estimates are meaningful only where every solve in their stencil succeeded
        solved = _stencil((status == Status.SUCCESS).astype(u.dtype)[:, None], (1.0,) * 5)[:, 0] == 5.0
        # the peak of the exact input is at least |u| - (estimated error) at every sample: a
        # lower bound, so a noise-dominated u cannot inflate the reference of rtol
        peak = jnp.max(jnp.where(solved[:, None], jnp.maximum(jnp.abs(u) - trunc - noise, 0.0), 0.0), axis=0)
        used = jnp.max(jnp.abs(u), axis=0) > 0
        lost_est = jnp.any((trunc + noise > self.rtol * peak[None, :]) & used[None, :], axis=1) & solved
        # a sample next to a failed solve has no estimate (and its input, aligned or
        # extrapolated, may come from that solve): never SUCCESS; it takes the failure's status
        unknown = ~solved & (status == Status.SUCCESS)
        cause = _window_max(status[:, None], 2)[:, 0]
        est_status = jnp.where(unknown, cause, jnp.where(lost_est, Status.ACCURACY_LOST, status))
        if not checked:
            stats["error_check"] = jnp.full_like(u, jnp.nan)
            stats["error_checked"] = jnp.zeros(status.shape, bool)
            return Trajectory(t=ts, q=q, qd=qd, u=u, lam=lam, status=est_status.astype(jnp.int32)), stats
        # the exact check (docs/theory.md, section 4B): the inputs of the derivative array on the
        # same grid, u*(t_k) exactly for a flat task, and along the reference trajectory (its
        # internal dynamics integrated by RK4, O(h^4)) otherwise, so the error that accumulates
        # through the internal dynamics is measured too
        mode, order, integrate = self.check_array
        _, _, u_ref, _, st_ref, _ = derivative_array_inverse_dynamics(
            model, servo, ts, q0, qd0, order=order, integrate=integrate, mode=mode)
        ok = st_ref == Status.SUCCESS
        err = jnp.abs(u - u_ref)
        peak_ref = jnp.max(jnp.where(ok[:, None], jnp.abs(u_ref), 0.0), axis=0)
        lost = jnp.any(err > self.rtol * peak_ref[None, :], axis=1)
        chk_status = jnp.where(status != Status.SUCCESS, status, jnp.where(lost, Status.ACCURACY_LOST, status))
        # where the array is unavailable (its solve failed there), the estimates decide
        status = jnp.where(ok, chk_status, est_status).astype(jnp.int32)
        stats["error_check"] = jnp.where(ok[:, None], err, jnp.nan)
        stats["error_checked"] = ok
        return Trajectory(t=ts, q=q, qd=qd, u=u, lam=lam, status=status), stats


def _check_array_options(model, servo, q0, qd0, t0) -> tuple:
    """(mode, order, integrate) of the derivative array that checks the inputs (`task_structure`
    at the concrete start): Taylor mode "jet", or "jvp" where the model uses a primitive jet
    lacks; ("none", 0, False) where neither gives the structure (the estimates decide then)."""
    from .._structure import task_structure

    for mode in ("jet", "jvp"):
        try:
            st = task_structure(model, servo, q0, qd0, t0, mode=mode)
        except Exception:  # a primitive without a jet rule, or a structure that cannot be found
            continue
        return mode, int(st.order), bool(st.internal_dimension > 0)
    return "none", 0, False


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
