"""Acceleration-level inverse dynamics and CTC with multipliers (docs/theory.md, section 4A).

The extended hyper-matrix of (3.1), (3.27), (3.31)

    [[M,       phi_q^T, -H],   [q''; lam; u] = [-C; b_phi; b_sigma]
     [phi_q,   0,        0],
     [sigma_q, 0,        0]]

is solved through the Schur complement of M (constant for natural coordinates): one (m+l) x (m+l)
solve.  It is solvable iff the coupling matrix sigma_q N H is nonsingular ("orthogonal
realisation"); when it is singular ("tangential") the status says TANGENTIAL and points to the
derivative-array or direct-discretization methods.  `Multipliers` integrates it along a task
(`inverse_dynamics`), `LagrangeCTC` is the feedback controller.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp

from .. import _config, _checks as checks
from .._numerics import small as _small
from .._numerics.bounded import MAX_INPUTS, box_least_squares
from .._bounds import InputBounds, bounds_field, resolve_bounds
from .._controller import ControlOutput, Controller
from .._dynamics import dynamics_terms, mass_inverse
from .base import InverseDynamicsMethod
from .._kinematics import baumgarte_rhs, constraint_jacobian, jacobian, servo_levels
from .._model import Model, ServoConstraint
from .._simulate import DEFAULT_ALPHA, DEFAULT_BETA, Trajectory
from .._status import Status
from .._stepping import Sample, time_loop

__all__ = [
    "Coupling",
    "coupling",
    "CTCSolution",
    "ctc_accelerations",
    "Multipliers",
    "LagrangeCTC",
    "TANGENTIAL_RCOND",
]

Array = jax.Array

#: A scaled coupling matrix sigma_q N H whose reciprocal condition number is below this is
#: treated as singular (tangential realisation).
TANGENTIAL_RCOND = 1e-9


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Coupling:
    """Solvability of acceleration-level CTC at one state (docs/theory.md, section 4A); a frozen
    dataclass pytree.

    Fields:
        matrix: the l x l coupling matrix sigma_q N H, N = M^-1 - M^-1 A^T (A M^-1 A^T)^-1 A M^-1.
        singular_values: its singular values, largest first, after scaling each column by
            |sigma_q| |M^-1| |H_i| (so they are dimensionless and comparable across inputs).
        rcond: smallest / largest scaled singular value.
        rank: numerical rank (scaled singular values above TANGENTIAL_RCOND times the largest,
            and above TANGENTIAL_RCOND absolutely).
        column_coupled: (l,) bool, whether input i reaches the servo-constraints at acceleration
            level (its scaled column is not negligible).
        tangential: True when the matrix is singular: acceleration-level CTC is impossible.
    """

    matrix: Array
    singular_values: Array
    rcond: Array
    rank: Array
    column_coupled: Array
    tangential: Array

    @property
    def realisation(self) -> str:
        """'orthogonal' or 'tangential' (concrete values only)."""
        return "tangential" if bool(self.tangential) else "orthogonal"


def _coupling_from(M_solve, A, S, H):
    """sigma_q N H from a solve with M (callable), A = phi_q, S = sigma_q."""
    Minv_H = M_solve(H)
    if A.shape[0] > 0:
        Minv_At = M_solve(A.T)
        P = A @ Minv_At
        NH = Minv_H - Minv_At @ jnp.linalg.solve(P, A @ Minv_H)
    else:
        NH = Minv_H
    G = S @ NH
    Minv_norm = jnp.linalg.norm(M_solve(jnp.eye(A.shape[1], dtype=A.dtype)), 2)
    scale = jnp.linalg.norm(S, 2) * Minv_norm * jnp.linalg.norm(H, axis=0)
    scale = jnp.where(scale > 0, scale, 1.0)
    Gs = G / scale[None, :]
    sv = jnp.linalg.svd(Gs, compute_uv=False)
    smax = jnp.maximum(sv[0], jnp.finfo(G.dtype).tiny)
    rcond = sv[-1] / smax
    good = (sv > TANGENTIAL_RCOND * smax) & (sv > TANGENTIAL_RCOND)
    rank = jnp.sum(good)
    coupled = jnp.linalg.norm(Gs, axis=0) > TANGENTIAL_RCOND
    tangential = ~(rank == G.shape[0]) | ~jnp.isfinite(rcond)
    return Coupling(G, sv, rcond, rank, coupled, tangential)


def _m_solver(M):
    cf = jax.scipy.linalg.cho_factor(M)
    return lambda B: jax.scipy.linalg.cho_solve(cf, B)


def coupling(model: Model, servo: ServoConstraint, q: Array, t=0.0) -> Coupling:
    """Tell whether acceleration-level CTC (method=`Multipliers()`, `LagrangeCTC`) applies at q.

    Computes the l x l coupling matrix sigma_q N H of docs/theory.md, section 4A, its scaled singular values, rank
    and condition: nonsingular = orthogonal realisation (strong inertial coupling), singular =
    tangential realisation (e.g. a non-collocated output of relative degree 4), where only
    the derivative array (method=`DerivativeArray()`, `DerivativeArrayCTC`) and direct discretization
    (method=`Discretization()`, `DiscretizationCTC`) work.

    Arguments:
        model, servo: the plant model and the task.
        q: (n,) configuration; t: time.

    Returns:
        `Coupling`.
    """
    q = jnp.asarray(q)
    return _coupling_at(model, servo, q, jnp.asarray(t, q.dtype))


@_config.jit
def _coupling_at(model: Model, servo: ServoConstraint, q: Array, t: Array) -> Coupling:
    """`coupling` as one compiled program per model and task (eagerly it would run op by op:
    about 75 small compilations per new model); inlined under an outer trace."""
    A = constraint_jacobian(model, q, t)
    S = jacobian(servo, q, t)
    return _coupling_from(_m_solver(model.M(q)), A, S, model.H(q))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CTCSolution:
    """One solve of the extended hyper-matrix: q'' (n,), lam (m,), u (l,), status, coupling rcond
    (None when not computed: `ctc_accelerations(..., with_rcond=False)`), saturated ((l,) bool,
    the inputs held at a bound; None without bounds)."""

    qdd: Array
    lam: Array
    u: Array
    status: Array
    rcond: Array
    saturated: Array = None


def ctc_accelerations(
    model: Model,
    servo: ServoConstraint,
    q: Array,
    qd: Array,
    t,
    *,
    k_alpha=20.0,
    k_beta=100.0,
    alpha=DEFAULT_ALPHA,
    beta=DEFAULT_BETA,
    with_rcond: bool = True,
    bounds: InputBounds | None = None,
    priority: tuple | None = None,
) -> CTCSolution:
    """Solve the extended hyper-matrix of docs/theory.md, section 4A at one state for (q'', lam, u).

    Eliminates q'' = M^-1 (H u - C - A^T lam) (Schur complement of M) and solves

        [B M^-1 A^T, -B M^-1 H] [lam; u] = -B M^-1 C - [b_phi; b_sigma],  B = [phi_q; sigma_q],

    with b_phi from (3.27) (gains alpha, beta) and b_sigma from (3.31) (gains K_alpha, K_beta,
    scalars or l x l matrices).

    Arguments:
        with_rcond: compute `CTCSolution.rcond` (static).  False (the controller and the
            integrated inverse dynamics, whose status comes from the pivots) leaves it None: its
            unrolled singular values were about 85 % of the traced step (7 000 of 8 200 equations
            on the crane) although XLA then removed them as dead code, so every trace,
            transformation and compile paid for them.
        bounds: optional `InputBounds` (or "model": the model's `input_bounds`): the input is then the bounded least-squares (or, with
            `priority`, lexicographic) best realisation of the servo accelerations
            (exact active-set enumeration; docs/theory.md, section "Input bounds: saturation as
            temporary underactuation"), bitwise the unbounded one when that lies in the box; q''
            and lam follow from the bounded u.  Needs l <= 6.
        priority: tuple of servo-constraint row indices, highest first (static; with bounds).

    Returns:
        `CTCSolution`; status TANGENTIAL when sigma_q N H is singular (then u is not meaningful),
        SINGULAR when A M^-1 A^T is, NONFINITE on NaN/inf.  For m, l <= 8 the status is decided
        from the scaled pivots of the eliminations (cheap); rcond (with_rcond=True) is the scaled
        singular-value ratio of `coupling`.
    """
    terms = dynamics_terms(model, q, qd, t, alpha, beta)
    sl = servo_levels(servo, q, qd, t)
    b_sigma = baumgarte_rhs(sl, k_alpha, k_beta)
    A, S, H, M = terms.phi.jac, sl.jac, terms.H, terms.M
    m, l = A.shape[0], H.shape[1]
    bounds = resolve_bounds(bounds_field(bounds, "ctc_accelerations"), model)
    if bounds is not None:  # shapes only: static under jit
        bounds.check(l, "ctc_accelerations")
        if l > MAX_INPUTS:
            raise ValueError(f"ctc_accelerations: bounds need l <= {MAX_INPUTS} inputs, got l = {l}")
    if max(m, l) > _small.UNROLL_MAX:
        sol = _ctc_accelerations_lapack(terms, sl, b_sigma)
        return sol if with_rcond else dataclasses.replace(sol, rcond=None)
    # Performance path (docs/theory.md, section 6): M^-1 once (unbatched and loop-invariant for constant M), block
    # elimination of lam with P = A M^-1 A^T (m x m), so that the l x l system left for u is
    # exactly -(sigma_q N H) u = ..., the coupling matrix itself; tiny solves and singular values
    # unrolled (`_small`) so they vectorise across a batch.  Same results as the LAPACK path
    # (`_ctc_accelerations_lapack`) to round-off.
    Minv = mass_inverse(M)
    mm = functools.partial(_small.matmul, unroll=False)  # XLA dots, tangents without batched dots
    Minv_At, Minv_H, Minv_C = mm(Minv, A.T), mm(Minv, H), mm(Minv, terms.C)
    r1 = -mm(A, Minv_C) - terms.b
    r2 = -mm(S, Minv_C) - b_sigma
    if m > 0:
        P = mm(A, Minv_At)
        X, piv_P = _small.solve_pivots(P, jnp.concatenate([mm(A, Minv_H), r1[:, None]], axis=1))
        Pinv_AMH, Pinv_r1 = X[:, :l], X[:, l]
        NH = Minv_H - mm(Minv_At, Pinv_AMH)
        G = mm(S, NH)
        rhs = mm(S, mm(Minv_At, Pinv_r1)) - r2
        u, piv_G = _small.solve_pivots(G, rhs)
        lam = Pinv_r1 + mm(Pinv_AMH, u)
        singular_P = _small.pivots_singular(piv_P, 1e-13)
    else:
        G = mm(S, Minv_H)
        rhs = -r2
        u, piv_G = _small.solve_pivots(G, rhs)
        lam = jnp.zeros((0,), q.dtype)
        singular_P = jnp.asarray(False)
        Pinv_r1 = Pinv_AMH = None
    qdd = mm(Minv_H, u) - Minv_C - mm(Minv_At, lam)
    saturated = None
    if bounds is not None:  # G u - rhs = sigma'' - v: the servo acceleration error, affine in u
        u_b, saturated = box_least_squares(G, rhs, u, *bounds.arrays(l), priority)
        lam_b = Pinv_r1 + mm(Pinv_AMH, u_b) if m > 0 else lam
        qdd_b = mm(Minv_H, u_b) - Minv_C - mm(Minv_At, lam_b)
        held = jnp.any(saturated)  # False exactly when u lies in the box: the unbounded values, bitwise
        u, lam, qdd = (jnp.where(held, b, a) for a, b in ((u, u_b), (lam, lam_b), (qdd, qdd_b)))
    # status from the pivots of the eliminations just done (a few comparisons); rcond keeps its
    # singular-value definition and is traced only when asked for
    tangential = _pivot_tangential(piv_G, S, H, Minv, model.constant_mass)
    rcond = _coupling_rcond(G, S, H, Minv, model.constant_mass) if with_rcond else None
    y = jnp.concatenate([lam, u])
    finite = jnp.all(jnp.isfinite(y)) & jnp.all(jnp.isfinite(qdd))
    status = jnp.where(
        singular_P, Status.SINGULAR,
        jnp.where(tangential, Status.TANGENTIAL, jnp.where(finite, Status.SUCCESS, Status.NONFINITE)),
    ).astype(jnp.int32)
    return CTCSolution(qdd, lam, u, status, rcond, saturated)


def _min(xs):
    out = xs[0]
    for x in xs[1:]:
        out = jnp.minimum(out, x)
    return out


def _max(xs):
    out = xs[0]
    for x in xs[1:]:
        out = jnp.maximum(out, x)
    return out


def _pivot_tangential(piv_G, S, H, Minv, constant_mass):
    """Tangential decision of the performance path from the pivots U_jj of the LU of the coupling
    matrix G = sigma_q N H (`_small.solve_pivots`), with the column scaling of `_coupling_from`:
    the scaled pivots U_jj / (|sigma_q| |M^-1| |H_j|), singular when the smallest is below
    TANGENTIAL_RCOND times the largest or absolutely.  |sigma_q| is the Frobenius norm here
    (within sqrt(l) of the 2-norm; it only moves the absolute threshold), which avoids a Jacobi
    SVD of sigma_q per call.  Agrees with the singular-value rank of `coupling` away from the
    threshold (exactly singular or well conditioned coupling); the diagnostic keeps the SVD."""
    Minv_norm = jnp.linalg.norm(Minv, 2) if constant_mass else jnp.sqrt(jnp.sum(Minv * Minv))
    scale = jnp.sqrt(jnp.sum(S * S)) * Minv_norm * jnp.linalg.norm(H, axis=0)
    scale = jnp.where(scale > 0, scale, 1.0)
    return _small.pivots_singular([p / scale[j] for j, p in enumerate(piv_G)], TANGENTIAL_RCOND, TANGENTIAL_RCOND)


def _coupling_rcond(G, S, H, Minv, constant_mass):
    """rcond of `_coupling_from` (same scaling), unrolled."""
    Minv_norm = jnp.linalg.norm(Minv, 2) if constant_mass else _small.norm2(Minv)
    scale = _small.norm2(S) * Minv_norm * jnp.linalg.norm(H, axis=0)
    scale = jnp.where(scale > 0, scale, 1.0)
    sv = _small.singular_values(G / scale[None, :])
    smax = jnp.maximum(_max(sv), jnp.finfo(G.dtype).tiny)
    return _min(sv) / smax


def _ctc_accelerations_lapack(terms, sl, b_sigma) -> CTCSolution:
    """The general path (LAPACK solves, as originally written) for large m or l."""
    A, S, H, M = terms.phi.jac, sl.jac, terms.H, terms.M
    m = A.shape[0]
    M_solve = _m_solver(M)
    B = jnp.concatenate([A, S], axis=0)
    Minv_BT = M_solve(B.T)
    Minv_H = M_solve(H)
    Minv_C = M_solve(terms.C)
    G = jnp.concatenate([B @ Minv_BT[:, :m], -B @ Minv_H], axis=1)
    rhs = -B @ Minv_C - jnp.concatenate([terms.b, b_sigma])
    y = jnp.linalg.solve(G, rhs)
    lam, u = y[:m], y[m:]
    qdd = Minv_H @ u - Minv_C - Minv_BT[:, :m] @ lam
    cp = _coupling_from(M_solve, A, S, H)
    finite = jnp.all(jnp.isfinite(y)) & jnp.all(jnp.isfinite(qdd))
    if m > 0:
        P = A @ Minv_BT[:, :m]
        sv = jnp.linalg.svd(P, compute_uv=False)
        singular_P = ~(sv[-1] > 1e-13 * sv[0])
    else:
        singular_P = jnp.asarray(False)
    status = jnp.where(
        singular_P, Status.SINGULAR,
        jnp.where(cp.tangential, Status.TANGENTIAL, jnp.where(finite, Status.SUCCESS, Status.NONFINITE)),
    ).astype(jnp.int32)
    return CTCSolution(qdd, lam, u, status, cp.rcond)



@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Multipliers(InverseDynamicsMethod):
    """Inverse dynamics at acceleration level (docs/theory.md, section 4A): the extended
    hyper-matrix of (3.1), (3.27), (3.31) solved at every RK4 stage, integrated along the task.

    Fails (TANGENTIAL) when the coupling matrix sigma_q N H is singular; use `DerivativeArray`
    there.

    Arguments:
        k_alpha, k_beta: servo gains of (3.31) (scalars or l x l positive definite matrices).
        alpha, beta: Baumgarte gains of the geometric constraint (3.27).
        substeps: RK4 steps per grid interval (static).
        bounds, priority: input bounds and servo-row priority as for `LagrangeCTC`: the history
            then realises the task only as far as the bounded inputs can (`Trajectory.saturated`
            says where an input is held).
    """

    k_alpha: Any = 20.0
    k_beta: Any = 100.0
    alpha: Any = DEFAULT_ALPHA
    beta: Any = DEFAULT_BETA
    substeps: int = dataclasses.field(default=1, metadata=dict(static=True))
    bounds: Any = None
    priority: Any = dataclasses.field(default=None, metadata=dict(static=True))

    def __post_init__(self):
        object.__setattr__(self, "bounds", bounds_field(self.bounds, "Multipliers"))
        object.__setattr__(self, "priority", _priority_field(self.priority, "Multipliers"))

    def check(self, model, servo, ts, q0, qd0, dims) -> None:
        checks.positive_int(self.substeps, "substeps", "Multipliers")
        checks.controller_gains(self, "Multipliers", dims)
        _check_bounds(resolve_bounds(self.bounds, model), self.priority, dims.l, "Multipliers")

    def solve(self, model, servo, ts, q0, qd0):
        ok = jnp.asarray(Status.SUCCESS, jnp.int32)

        def sample(k, t, dt, q, qd, carry):
            return Sample(q, qd, (), carry, ok, ())

        bounds = resolve_bounds(self.bounds, model)

        def accel(q, qd, t, hold):
            sol = ctc_accelerations(model, servo, q, qd, t, k_alpha=self.k_alpha, k_beta=self.k_beta,
                                    alpha=self.alpha, beta=self.beta, with_rcond=False, bounds=bounds,
                                    priority=self.priority)
            return sol.qdd, sol

        q, qd, _, sol, st = time_loop(
            ts, q0, qd0, (), sample, accel, substeps=self.substeps, aux_status=lambda s: s.status
        )
        # the diagnostic once per sample, outside the loop (vectorised LAPACK SVDs, not traced into
        # every RK4 stage)
        rcond = jax.vmap(lambda q_, t_: coupling(model, servo, q_, t_).rcond)(q, ts)
        saturated = jnp.zeros(sol.u.shape, bool) if sol.saturated is None else sol.saturated
        return (Trajectory(t=ts, q=q, qd=qd, u=sol.u, lam=sol.lam, status=st, saturated=saturated),
                dict(coupling_rcond=rcond))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LagrangeCTC(Controller):
    """Acceleration-level computed torque control with the stabilised servo-constraint (3.31).

    At each sample, at the measured state, solves the extended hyper-matrix (docs/theory.md, section 4A) with the
    controller's own model for u, so that (with an exact model) the servo error obeys
    sigma'' + K_alpha sigma' + K_beta sigma = 0.

    Arguments:
        model: the controller's model (may differ from the plant's).
        servo: the task.
        k_alpha, k_beta: servo gains of (3.31) (scalars or l x l positive definite matrices).
        alpha, beta: Baumgarte gains of the controller's geometric constraint (3.27).
        bounds: input limits: None (default: unbounded, the model's `input_bounds` are NOT taken
            implicitly), an `InputBounds`, or "model" (the controller model's `input_bounds`).
            With bounds each step applies the input within the box whose servo-constraint
            accelerations come closest to the stabilised target (3.31) in least squares
            (docs/theory.md, section "Input bounds: saturation as temporary underactuation"; exact
            active-set enumeration, *The solver*): an input held at its bound is one
            input fewer, the task is relaxed.  Bitwise the unbounded input when that lies within
            the bounds; `ControlOutput.saturated` marks the held inputs.  Needs l <= 6.
        priority: with bounds, a tuple of servo-constraint row indices, highest first (static):
            lexicographic instead of least squares, the first row's error minimised first, then
            the next one's keeping it, ... (rows not listed follow in index order).
    """

    model: Model
    servo: ServoConstraint
    k_alpha: Any = 20.0
    k_beta: Any = 100.0
    alpha: Any = DEFAULT_ALPHA
    beta: Any = DEFAULT_BETA
    bounds: Any = None
    priority: Any = dataclasses.field(default=None, metadata=dict(static=True))

    def __post_init__(self):
        object.__setattr__(self, "bounds", bounds_field(self.bounds, "LagrangeCTC"))
        object.__setattr__(self, "priority", _priority_field(self.priority, "LagrangeCTC"))

    def init(self, q0: Array, qd0: Array, t0) -> Any:
        """Controller state (none for LagrangeCTC)."""
        return ()

    def step(self, state, q: Array, qd: Array, t, dt) -> ControlOutput:
        """Input for the coming sample from the measured state (q, qd) at time t."""
        sol = ctc_accelerations(self.model, self.servo, q, qd, t, k_alpha=self.k_alpha, k_beta=self.k_beta,
                                alpha=self.alpha, beta=self.beta, with_rcond=False,
                                bounds=resolve_bounds(self.bounds, self.model), priority=self.priority)
        return ControlOutput(sol.u, state, sol.status, sol.saturated)

    def check(self, q0, qd0=None, t0=0.0, dt=None) -> None:
        """Raise if the model or the task do not fit q0 (the checks every controller shares: the
        servo's shape (l,), the gains' shapes and signs, the mass matrix and the independence of
        the constraints at q0), or if acceleration-level CTC is impossible at q0 (tangential
        realisation)."""
        checks.controller_task(self, q0, t0, "LagrangeCTC")
        _check_bounds(resolve_bounds(self.bounds, self.model), self.priority, self.model.dims(q0).l, "LagrangeCTC")
        if not all(checks.is_concrete(x) for x in jax.tree_util.tree_leaves((q0, t0, self.model, self.servo))):
            return  # under a trace the analysis could not raise: not traced into the caller's program
        cp = coupling(self.model, self.servo, q0, t0)
        if checks.is_concrete(cp.tangential) and bool(cp.tangential):  # concrete: not inside a caller's jit
            raise ValueError(
                "LagrangeCTC: the coupling matrix sigma_q N H is singular at q0 (rank "
                f"{int(cp.rank)} of {cp.matrix.shape[0]}, scaled rcond {float(cp.rcond):.2e}): tangential "
                "realisation, acceleration-level CTC cannot produce the inputs. Use DerivativeArrayCTC or "
                "DiscretizationCTC (inverse dynamics: method=jaxctc.DerivativeArray() or jaxctc.Discretization())."
            )



def _priority_field(priority, where: str):
    """priority as a static tuple of ints (hashable), or None."""
    if priority is None:
        return None
    try:
        return tuple(int(i) for i in priority)
    except (TypeError, ValueError):
        raise TypeError(f"{where}: argument 'priority' must be None or a tuple of row indices, got {priority!r}") from None


def _check_bounds(bounds, priority, l: int, where: str) -> None:
    """The bounds fit l inputs (l <= MAX_INPUTS) and priority lists distinct rows 0..l-1."""
    if bounds is not None:
        bounds.check(l, where)
        if l > MAX_INPUTS:
            raise ValueError(f"{where}: argument 'bounds' needs l <= {MAX_INPUTS} inputs (active-set enumeration), got l = {l}")
    if priority is not None:
        if bounds is None:
            raise ValueError(f"{where}: argument 'priority' only applies with 'bounds' (got bounds=None)")
        if len(set(priority)) != len(priority) or any(not 0 <= i < l for i in priority):
            raise ValueError(f"{where}: argument 'priority' must list distinct servo rows in 0..{l - 1}, got {priority!r}")
