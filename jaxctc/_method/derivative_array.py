"""Derivative arrays: inverse dynamics and computed torque control from EXACT time derivatives of
the task, the constraints and the dynamics (docs/theory.md, section 4D (derivative arrays)).

Direct discretization differentiates the sampled task r times numerically (r the relative
degree), so its round-off grows like 2^r / h^r.  Here every derivative comes from Taylor-mode
autodiff (`_taylor.taylor_derivatives`) and the equations are solved pointwise, independent of h.

The derivative array of order r at time t has the unknowns z = (q^(0..r), lam^(0..r-2),
u^(0..r-2)) (derivatives at t) and the equations

    sigma^(j)(t) = 0, j = 0..r     (3.3)      phi^(j)(t) = 0, j = 0..r     (3.2)
    g^(j)(t) = 0, j = 0..r-2,  g = M(q) q'' + C(q, q', t) + phi_q(q, t)^T lam - H(q) u   (3.1)

It is underdetermined: 2 (n - m - l) more unknowns than equations (the top coefficients of u
that reach no equation, and, for tasks with internal dynamics, directions of (q, q')).  It is
solved by minimum-norm Gauss-Newton on the equilibrated Jacobian (`_taylor._solve`): from a
predictor (the Taylor shift of the previous solution) this is a projection onto the solution
manifold that keeps the free directions at their predicted values (with internal dynamics: the
minimum-norm change of (q, q') first, `_taylor._step`).  Implicit derivatives use the same
convention: tangent = min-norm solution of the linearised equations + the predictor's tangent
along the free directions (held at the prediction).

The Taylor machinery (derivatives, series of phi, sigma and (3.1), the relative degree) and the
solver live in `_taylor`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import warnings
from typing import Any, ClassVar, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks as checks, _config
from .._controller import ControlOutput, Controller
from .._model import Model, ServoConstraint
from .._numerics.arrays import _array_residual, _cold_guess, _Layout
from .._numerics.loops import entangle
from .._numerics.taylor import (
    MODES,
    RELATIVE_DEGREE_RTOL,
    _concrete,
    _dyn_series,
    _phi_series,
    _prepare,
    _sigma_series,
    relative_degree,
)
from .._numerics.gauss_newton import DETERMINED_TOL, NULL_RCOND, _Opts, _solve
from .._bounds import bounds_field, resolve_bounds
from .._simulate import Trajectory
from .._structure import task_structure
from .base import InverseDynamicsMethod
from .derivative_array_bounds import bounded_input
from .multipliers import _check_bounds, _priority_field

__all__ = [
    "relative_degree",
    "derivative_array_inverse_dynamics",
    "DerivativeArrayCTC",
    "DerivativeArrayState",
    "RELATIVE_DEGREE_RTOL",
    "NULL_RCOND",
    "DETERMINED_TOL",
    "DerivativeArray",
]

Array = jax.Array


# ------------------------------------------------------------------------------------------------
# Inverse dynamics along a time grid


@_config.jit(static_argnames=("lay", "integrate", "tol", "max_iter", "mode"))
def _inverse_scan(model, servo, ts, q0, qd0, lay, integrate, tol, max_iter, mode):
    F = _array_residual(lay, mode)
    a, b = lay.u_cols
    opts = _Opts(tol, max_iter, (a, b), lay.state_cols, lex=bool(integrate))

    def solve(z, t):
        return _solve(F, (model, servo, t), z, opts)

    def with_state(z, q, qd):
        Q, Lam, U = lay.split(z)
        return lay.join(jnp.concatenate([q[None], qd[None], Q[2:]]), Lam, U)

    def out(sol):
        Q, Lam, U = lay.split(sol.z)
        return (Q[0], Q[1], U[0], Lam[0], sol.status, sol.iterations, sol.residual, sol.cond, sol.undetermined,
                sol.internal)

    z0 = _cold_guess(model, q0, qd0, ts[0], lay, mode)
    t_prev = jnp.concatenate([ts[:1], ts[:-1]])  # the first solve projects the cold guess (h = 0)

    if not integrate:  # flat: pointwise solves from the Taylor-shifted previous solution

        def step(z, tt):
            t0, t1 = tt
            sol = solve(lay.shift(z, t1 - t0), t1)
            return sol.z, out(sol)

        return jax.lax.scan(step, z0, (t_prev, ts))[1]

    # internal dynamics: RK4 on the projected state; the 3 inner stages and the final projection
    # are 4 passes of one inner scan (one traced solve): stage i solves at the state
    # (q, q') + a_i k_i, the last at the RK4 combination
    frac = jnp.asarray([0.5, 0.5, 1.0, 1.0], q0.dtype)  # stage time offsets / h
    shift = jnp.asarray([0.5, 0.0, 0.5, 0.0], q0.dtype)  # predictor shifts / h
    weight = jnp.asarray([2.0, 2.0, 1.0, 0.0], q0.dtype)

    def step(z, tt):
        t0, t1 = tt
        h = t1 - t0
        Q = lay.split(z)[0]
        q, qd = Q[0], Q[1]

        def stage(carry, i):
            zs, kq, kv, sq, sv, worst = carry
            last = i == 3
            qs = jnp.where(last, q + h / 6.0 * sq, q + frac[i] * h * kq)
            vs = jnp.where(last, qd + h / 6.0 * sv, qd + frac[i] * h * kv)
            sol = solve(with_state(lay.shift(zs, shift[i] * h), qs, vs), t0 + frac[i] * h)
            Qs = lay.split(sol.z)[0]
            worst = jnp.maximum(worst, sol.status)
            return (sol.z, Qs[1], Qs[2], sq + weight[i] * Qs[1], sv + weight[i] * Qs[2], worst), sol

        init = entangle((z, Q[1], Q[2], Q[1], Q[2], jnp.zeros((), jnp.int32)), z)  # batched as the stages (`_loops`)
        (zn, _, _, _, _, worst), sols = jax.lax.scan(stage, init, jnp.arange(4))
        sol = jax.tree_util.tree_map(lambda x: x[-1], sols)
        return zn, out(sol._replace(status=worst))

    return jax.lax.scan(step, z0, (t_prev, ts))[1]


def derivative_array_inverse_dynamics(
    model: Model,
    servo: ServoConstraint,
    ts,
    q0,
    qd0,
    *,
    order: Optional[int] = None,
    integrate: Optional[bool] = None,
    tol: float = 1e-10,
    max_iter: int = 8,
    mode: str = "jet",
):
    """Inputs that realise sigma(q, t) = 0 (3.3) along a grid, from the derivative array solved
    pointwise (docs/theory.md, section 4D (derivative arrays); (3.1)-(3.3)).

    At each ts[k] the array of order r (sigma^(0..r) = 0, phi^(0..r) = 0 and the dynamics (3.1)
    differentiated 0..r-2 times, unknowns q^(0..r), lam^(0..r-2), u^(0..r-2)) is solved by
    minimum-norm Gauss-Newton from the Taylor shift of the previous solution (the first from
    (q0, qd0), the motion under the least-squares static inputs).  u[k] = u(ts[k]) exactly, with
    no lag and no numerical differentiation, so the error does not grow as h shrinks.
      - Flat tasks (no free (q, q') directions: internal dimension 0, e.g. the trolley crane's
        load): the pointwise solution is exact, independent of h.
      - Tasks with internal dynamics (e.g. the crane of Fig. 3.1, internal dimension 2): the
        free directions are integrated by RK4 with the vector field (q', q'') of the PROJECTED
        state (the array solved at each stage, warm-started by Taylor shift), and the new state
        is projected again; the error converges like h^4.  The projection changes (q, q') by the
        least (scaled) amount first and only then the other unknowns: a plain minimum-norm step
        would trade the prediction errors of q'', lam, u against the free directions and leave an
        O(h)-per-step drift (measured: a 1e-4 error plateau on the crane).
      - Singular zero dynamics (the cart-pole tip with a massless rod: relative degree 4 at the
        vertical, 2 with a coupling ~ sin^2(theta) elsewhere): `task_structure` at the vertical
        start says internal dimension 0, so the default is the pointwise solve, which follows
        the smooth solution (with O(h) error; the RK4 branch is unstable there); statuses
        SINGULAR where the rank of the array changes.
    Gradients with respect to the model and servo params (forward and reverse mode) are implicit
    (`_taylor._solve`), never through the iterations; they match finite differences.

    Arguments:
        model, servo: the `Model` (3.1)-(3.2) and the task (3.3).
        ts: (N,) increasing times; q0, qd0: (n,) state at ts[0], consistent with phi and sigma.
        order: the array order r; default `task_structure(...).order` at (q0, qd0, ts[0])
            (needs concrete arguments; pass `order` and `integrate` to use it under jit).
        integrate: RK4 on the free directions (default: when the internal dimension is > 0;
            True is always safe, only slower).
        tol: tolerance on the max scaled residual (a row also passes within its round-off floor, a few
            eps x the size of its terms); max_iter: Gauss-Newton iterations per solve.
        mode: Taylor mode, "jet" or "jvp" (`taylor_derivatives`).

    Returns:
        (q, qd, u, lam, status, stats): (N, n), (N, n), (N, l), (N, m) arrays on the grid, status
        (N,) int32 `Status` (SUCCESS, NOT_CONVERGED, SINGULAR when the array does not determine
        u^(0) from (q, q'), NONFINITE), and stats: dict of (N,) "iterations", "residual" (scaled),
        "cond" (equilibrated condition number), "undetermined" (the null-space measure of u^(0)),
        "free_state" (free (q, q') directions), and the ints "order", "internal_dimension" (None
        when not computed).
    """
    q0, qd0, t0 = _prepare(q0, qd0, jnp.asarray(ts)[0])
    ts = jnp.asarray(ts, q0.dtype)
    dims = model.dims(q0)
    internal = None
    if order is None or integrate is None:
        if not _concrete(q0, qd0, ts, model, servo):
            raise ValueError("derivative_array_inverse_dynamics: pass 'order' and 'integrate' when tracing "
                             "(the task structure is found from concrete values)")
        ts_ = task_structure(model, servo, q0, qd0, t0, mode=mode)
        internal = ts_.internal_dimension
        order = ts_.order if order is None else int(order)
        integrate = internal > 0 if integrate is None else bool(integrate)
    lay = _Layout(dims.n, dims.m, dims.l, int(order))
    q, qd, u, lam, st, it, res, cond, und, free = _inverse_scan(
        model, servo, ts, q0, qd0, lay=lay, integrate=bool(integrate), tol=float(tol), max_iter=int(max_iter), mode=mode)
    stats = dict(iterations=it, residual=res, cond=cond, undetermined=und, free_state=free, order=int(order),
                 internal_dimension=internal)
    return q, qd, u, lam, st, stats


# ------------------------------------------------------------------------------------------------
# Feedback control


def _ctc_residual(lay: _Layout, rdeg: tuple, mode: str):
    """y = (q^(2..r), lam^(0..r-2), u^(0..r-2)) -> residual of the controller's array at the
    measured (q, q'): (3.1) differentiated 0..r-2 times; phi^(j) + 2 alpha phi^(j-1) + beta^2
    phi^(j-2) = 0, j = 2..r (the derivatives of (3.27)); per output i the stabilised
    servo-constraint L_i = sigma_i^(r_i) + sum_p K_ip sigma_i^(p) (the order-r_i form of (3.31))
    and its derivatives up to order r - r_i."""

    def F(y, args):
        model, servo, q, qd, t, gains, alpha, beta = args
        Q2, Lam, U = lay.split(y)
        Q = [q, qd] + list(Q2)
        parts = [_dyn_series(model, Q, Lam, U, t, lay.r - 2, mode).ravel()]
        if lay.m:
            P = _phi_series(model, Q, t, lay.r, mode)
            parts.append((P[2:] + 2.0 * alpha * P[1:-1] + beta**2 * P[:-2]).ravel())
        S = _sigma_series(servo, Q, t, lay.r, mode)
        for i, ri in enumerate(rdeg):
            for k in range(lay.r - ri + 1):
                parts.append((S[ri + k, i] + sum(gains[i][p] * S[p + k, i] for p in range(ri)))[None])
        return jnp.concatenate(parts)

    return F


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DerivativeArrayState:
    """State of `DerivativeArrayCTC`: the last solution y = (q^(2..r), lam^(0..r-2), u^(0..r-2))
    at time t (the warm start, Taylor-shifted to the next sample), and the relative degrees
    (static)."""

    y: Array
    t: Array
    relative_degree: tuple = dataclasses.field(default=(), metadata=dict(static=True))


def _default_gains(rdeg, bandwidth, dtype):
    bw = jnp.asarray(bandwidth, dtype)
    return [jnp.stack([math.comb(r, p) * bw ** (r - p) for p in range(r)]) for r in rdeg]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DerivativeArrayCTC(Controller):
    """Computed torque control of any relative degree from the derivative array (docs/theory.md,
    section 4D (derivative arrays); (3.1), (3.2), (3.27), (3.31)): never differentiates samples.

    At each sample, with the measured (q, q') FIXED, solves for (q^(2..r), lam^(0..r-2),
    u^(0..r-2)) (min-norm Gauss-Newton from the previous solution shifted in time):
      - the dynamics (3.1) differentiated 0..r-2 times;
      - the Baumgarte-stabilised constraints (3.27) and their derivatives:
        phi^(j) + 2 alpha phi^(j-1) + beta^2 phi^(j-2) = 0, j = 2..r;
      - per output i, with its relative degree r_i, the stabilised servo-constraint
        sigma_i^(r_i) + K_{i,r_i-1} sigma_i^(r_i-1) + ... + K_{i,0} sigma_i = 0 (for r_i = 2 this is
        (3.31) with K_alpha = K_i1, K_beta = K_i0), and, when r_i < r = max r_i, the same equation
        differentiated up to order r (so the error obeys the same law and the extra derivatives
        of u that the other outputs need are determined: e.g. the trolley crane, r = (4, 2)).
    and applies u = u^(0).  The input derivatives u^(1..r-2), which the held input does not have,
    start at zero and are kept of minimum norm (zero-order-hold closure): u^(0) is then
    determined also where an output's lower-order coupling is weak but nonzero.  With an exact
    model the servo error obeys the linear law above (up to the zero-order hold).  For r_i = 2 for all outputs it is `LagrangeCTC`.

    What the state carries: the previous solution, Taylor-shifted to the new sample, is only
    the Newton starting point.  Its u^(1..r-2) are zeroed, and with (q, q') measured the
    differentiated (3.1) and (3.27) give q^(j+2), lam^(j) from u^(j) and the lower coefficients
    (the hyper-matrix [[M, A^T], [A, 0]]).  So once the closure fixes u^(1..r-2), every unknown
    is determined wherever u^(0) is (status SUCCESS), and no direction is held at its
    prediction.  The new state is then a function of the measured (q, q', t) alone, to the
    solver's tolerance: nothing is integrated from sample to sample, and at rest the state is
    the rest solution.  This holds for any horizon and sample time (two cars joined by a
    spring, r = 4: 10 s at 1 ms and 40 s at 4 ms, u^(1..2) exactly 0, servo error at round-off
    at rest).  It was not so before issue 33, through the closure's own step: the minimum-norm
    u^(1..r-2) came from the pseudo-inverse of a round-off matrix, so they took noise of the
    size of the predictor's residual.  The Taylor shift fed that noise back, and it grew by
    x1.01-1.09 per sample until it swamped u^(0).  `_taylor._step` now judges that block's
    rank against its size before projection.

    Arguments:
        model, servo: the controller's model and the task.
        bandwidth: default gains: the coefficients of (s + bandwidth)^r_i (r_i poles at
            -bandwidth rad/s).
        gains: explicit gains: a sequence with, per output, the r_i coefficients K_{i,0..r_i-1},
            or an (l, r) array (row i: K_{i,0..r_i-1} in its first r_i entries).
        alpha, beta: Baumgarte gains of (3.27).
        tol, max_iter: Gauss-Newton tolerance (scaled residual; a row also passes within its
            round-off floor, a few eps x the size of its terms) and iteration bound (static).
        relative_degree: the r_i as a tuple of ints (static); None: found by `relative_degree`
            at the first state in `init` (needs concrete values; `for_task` does it up front).
        mode: Taylor mode (static), "jet" or "jvp".
        bounds, priority: input bounds (None, an `InputBounds` or "model") and servo-row priority
            as for `LagrangeCTC`: u^(0) is then the box-constrained least-squares (or lexicographic)
            best realisation of the laws L_i (docs/theory.md, section "Input bounds: saturation as
            temporary underactuation", *The higher-order law*), bitwise the unbounded
            one when that lies within the bounds; `ControlOutput.saturated` marks held inputs.
    """

    model: Model
    servo: ServoConstraint
    bandwidth: Any = 20.0
    gains: Any = None
    alpha: Any = 10.0
    beta: Any = 10.0
    tol: float = dataclasses.field(default=1e-10, metadata=dict(static=True))
    max_iter: int = dataclasses.field(default=8, metadata=dict(static=True))
    relative_degree: Optional[tuple] = dataclasses.field(default=None, metadata=dict(static=True))
    mode: str = dataclasses.field(default="jet", metadata=dict(static=True))
    bounds: Any = None
    priority: Any = dataclasses.field(default=None, metadata=dict(static=True))

    def __post_init__(self):
        object.__setattr__(self, "bounds", bounds_field(self.bounds, "DerivativeArrayCTC"))
        object.__setattr__(self, "priority", _priority_field(self.priority, "DerivativeArrayCTC"))

    @classmethod
    def for_task(cls, model, servo, q0, qd0, t0=0.0, **kwargs) -> "DerivativeArrayCTC":
        """A controller with the relative degrees found at the concrete state (q0, qd0, t0)."""
        checks.task(model, servo, jnp.asarray(q0), "DerivativeArrayCTC.for_task")  # the servo's shape (l,) first
        return cls(model, servo, relative_degree=cls._degrees_at(model, servo, q0, qd0, t0, kwargs.get("mode", "jet")),
                   **kwargs)

    @staticmethod
    def _degrees_at(model, servo, q0, qd0, t0, mode):
        if not _concrete(q0, qd0, t0):
            raise ValueError("DerivativeArrayCTC: the relative degrees are found from a concrete first state; "
                             "pass relative_degree=(...) or use DerivativeArrayCTC.for_task(...) outside jit")
        # concrete values inside a caller's trace: evaluate now instead of staging; at top level
        # the compiled programs (under ensure_compile_time_eval they run op by op: 2x slower)
        with jax.ensure_compile_time_eval() if _config.staging() else contextlib.nullcontext():
            rd = relative_degree(model, servo, q0, qd0, t0, mode=mode)
        if np.any(rd < 0):
            raise ValueError(f"DerivativeArrayCTC: servo-constraint(s) {np.flatnonzero(rd < 0).tolist()} see no input")
        return tuple(int(x) for x in rd)

    def _layout(self, q, rdeg):
        d = self.model.dims(q)
        return _Layout(d.n, d.m, d.l, max(rdeg), fixed=True)

    def _gains(self, rdeg, dtype):
        if self.gains is None:
            return _default_gains(rdeg, self.bandwidth, dtype)
        if hasattr(self.gains, "ndim") and getattr(self.gains, "ndim") == 2:
            return [jnp.asarray(self.gains, dtype)[i, :r] for i, r in enumerate(rdeg)]
        return [jnp.asarray(k, dtype) for k in self.gains]

    def init(self, q0, qd0, t0) -> DerivativeArrayState:
        """The controller state before the first sample.

        Arguments:
            q0, qd0: (n,) first state; t0: its time.  When `relative_degree` is None they must be
                concrete: the relative degrees are found here (eagerly, `relative_degree`).

        Returns:
            `DerivativeArrayState`: warm-start coefficients (the motion under the least-squares
            static inputs), t0 and the relative degrees.
        """
        q0, qd0, t0 = _prepare(q0, qd0, t0)
        rdeg = self.relative_degree or self._degrees_at(self.model, self.servo, q0, qd0, t0, self.mode)
        y = _cold_guess(self.model, q0, qd0, t0, self._layout(q0, rdeg), self.mode)
        return DerivativeArrayState(y, t0, tuple(rdeg))

    def step(self, state: DerivativeArrayState, q, qd, t, dt) -> ControlOutput:
        """The input for [t, t + dt) from the measured state (q, qd) at time t.

        Arguments:
            state: the `DerivativeArrayState` of the previous sample (or of `init`); its
                coefficients, shifted to t, are the first guess.
            q, qd: (n,) measured state (held fixed); t: time; dt: sample time (unused: nothing is
                discretised).

        Returns:
            `ControlOutput(u, new_state, status)`: u = u^(0); status SUCCESS, NOT_CONVERGED,
            NONFINITE, or SINGULAR when the array does not determine u^(0) even with the
            zero-order-hold closure (u^(1..r-2) of minimum norm, docs/theory.md section 4D); then
            u is the minimum-norm choice.
        """
        q, qd, t = _prepare(q, qd, t)
        rdeg = tuple(self.relative_degree or state.relative_degree)
        lay = self._layout(q, rdeg)
        F = _ctc_residual(lay, rdeg, self.mode)
        args = (self.model, self.servo, q, qd, t, self._gains(rdeg, q.dtype), jnp.asarray(self.alpha, q.dtype),
                jnp.asarray(self.beta, q.dtype))
        # zero-order-hold closure: the held input has u^(1..r-2) = 0 over the sample, so the
        # predictor's input derivatives are zeroed and the solve keeps them of minimum norm
        # (lexicographic block); u^(0) is then determined also where an output's coupling at a
        # lower order is weak but nonzero (the cart-pole tip near the vertical)
        y0 = lay.shift(state.y, t - state.t)
        a, b = lay.u_cols
        k = y0.shape[0]
        if b < k:
            y0 = y0.at[b:].set(0.0)
        opts = _Opts(self.tol, self.max_iter, (a, b), (b, k), lex=True) if b < k else _Opts(self.tol, self.max_iter, (a, b), None)
        sol = _solve(F, args, y0, opts)
        u, sat = lay.split(sol.z)[2][0], None
        bounds = resolve_bounds(self.bounds, self.model)
        if bounds is not None:  # the state keeps the unbounded solution: the next warm start
            u, sat = bounded_input(F, args, sol.z, lay, rdeg, bounds, self.priority)
        return ControlOutput(u, DerivativeArrayState(sol.z, t, rdeg), sol.status, sat)

    def check(self, q0, qd0=None, t0=0.0, dt=None) -> None:
        """Eager checks before a run: warns on float32 data; raises when the model or the task do
        not fit q0 (the checks every controller shares: the servo's shape (l,), the mass matrix and
        the independence of the constraints at q0), when 'bandwidth' is not a positive scalar,
        'alpha', 'beta' not scalars or (m,) vectors >= 0, or explicit per-output gains not l
        vectors of r_i positive entries.

        Arguments:
            q0: (n,) first state; t0: its time (qd0, dt: accepted for the `Controller` protocol).
        """
        if jnp.asarray(q0).dtype != jnp.float64:
            warnings.warn("DerivativeArrayCTC: float32 state; the derivative array needs float64", stacklevel=2)
        dims = checks.controller_task(self, q0, t0, "DerivativeArrayCTC", matrix=())
        checks.per_output_gains(self.gains, dims.l, self.relative_degree, "DerivativeArrayCTC")
        _check_bounds(resolve_bounds(self.bounds, self.model), self.priority, dims.l, "DerivativeArrayCTC")


# ------------------------------------------------------------------------------------------------
# The inverse-dynamics method object


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DerivativeArray(InverseDynamicsMethod):
    """Inverse dynamics from the derivative array, solved pointwise (docs/theory.md, section 4D).

    At each time the servo-constraints sigma^(0..r), the geometric constraints phi^(0..r) and the
    dynamics (3.1) differentiated 0..r-2 times, all exact by Taylor-mode autodiff, are solved by
    minimum-norm Gauss-Newton for the derivatives of q (to order r), lam and u (to order r-2):
    no numerical differentiation of the task, so the input error does not grow as h shrinks.
    Free directions of (q, q') (the internal dynamics) are integrated by RK4 on the projected
    vector field.

    Arguments:
        order: the array order r; None (default) finds it with `task_structure` at the start
            (needs concrete arguments: under `jax.jit` pass `order` and `integrate`).
        integrate: integrate the internal dynamics (None: when the internal dimension is > 0).
        tol: tolerance on the scaled residual (a row also passes within its round-off floor, a few
            eps x the size of its terms); max_iter: Gauss-Newton iterations per solve.
        mode: Taylor mode, "jet" (`jax.experimental.jet`) or "jvp" (nested JVPs, for models
            using a primitive jet lacks).

    The stats hold per step "iterations", "residual", "cond" (equilibrated condition number),
    "undetermined" (how much of u^(0) lies in the null space; SINGULAR when it does) and
    "free_state", plus "order" (`task_structure` gives the internal dimension).
    """

    float64_required: ClassVar[bool] = True

    order: Optional[int] = dataclasses.field(default=None, metadata=dict(static=True))
    integrate: Optional[bool] = dataclasses.field(default=None, metadata=dict(static=True))
    tol: float = dataclasses.field(default=1e-10, metadata=dict(static=True))
    max_iter: int = dataclasses.field(default=8, metadata=dict(static=True))
    mode: str = dataclasses.field(default="jet", metadata=dict(static=True))

    def check(self, model, servo, ts, q0, qd0, dims) -> None:
        if self.mode not in MODES:
            raise ValueError(f"DerivativeArray: 'mode' must be one of {MODES}, got {self.mode!r}")
        checks.positive_int(self.max_iter, "max_iter", "DerivativeArray")
        checks.positive_tol(self.tol, "tol", "DerivativeArray")
        if self.order is not None and int(self.order) < 2:
            raise ValueError(f"DerivativeArray: 'order' must be >= 2 (inputs act at acceleration level), got {self.order}")

    def prepare(self, model, servo, ts, q0, qd0) -> "DerivativeArray":
        """The method with `order` and `integrate` from `task_structure` at the (concrete)
        start, found here once instead of inside the compiled solve; unchanged when both are
        given or the arguments are traced (then `solve` asks for them)."""
        if (self.order is not None and self.integrate is not None) or not _concrete(q0, qd0, ts, model, servo):
            return self
        st = task_structure(model, servo, q0, qd0, ts[0], mode=self.mode)
        return dataclasses.replace(self, order=st.order if self.order is None else self.order,
                                   integrate=st.internal_dimension > 0 if self.integrate is None else self.integrate)

    def solve(self, model, servo, ts, q0, qd0):
        q, qd, u, lam, status, stats = derivative_array_inverse_dynamics(
            model, servo, ts, q0, qd0, order=self.order, integrate=self.integrate, tol=self.tol,
            max_iter=self.max_iter, mode=self.mode,
        )
        arrays = {k: v for k, v in stats.items() if hasattr(v, "shape")}
        scalars = {k: v for k, v in stats.items() if not hasattr(v, "shape") and v is not None}
        return Trajectory(t=ts, q=q, qd=qd, u=u, lam=lam, status=status), {**arrays, **scalars}
