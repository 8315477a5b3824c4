"""Inverse dynamics and computed torque control (DESIGN section 4).

- A. acceleration level with multipliers: the extended hyper-matrix of (3.1), (3.27), (3.31)

      [[M,       phi_q^T, -H],   [q''; lam; u] = [-C; b_phi; b_sigma]
       [phi_q,   0,        0],
       [sigma_q, 0,        0]]

  solved through the Schur complement of M (constant for natural coordinates): one (m+l) x (m+l)
  solve.  Solvable iff sigma_q N H is nonsingular ("orthogonal realisation"); when it is singular
  ("tangential") the status says TANGENTIAL and suggests method="discretization".
- B. direct discretization (3.2.1): backward Euler on the DAE with phi = 0 and sigma = 0 imposed at
  the new time, solved for (v_{k+1}, lam_{k+1}, u_{k+1}) by the scaled Newton of `newton.py`.
- C. fully actuated (n = m + l): Newton on [phi; sigma](q, t) = 0, q' and q'' by implicit
  differentiation, u from the hyper-matrix.

`inverse_dynamics` computes feed-forward inputs along a task; `LagrangeCTC` and
`DiscretizationCTC` are feedback controllers for `closed_loop`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _small, _checks as checks
from ._dynamics import dynamics_terms, mass_inverse
from ._kinematics import baumgarte_rhs, constraint_levels, levels, servo_levels, time_derivative
from ._model import Model, ServoConstraint, validate_servo
from ._newton import _newton, newton
from ._simulate import DEFAULT_ALPHA, DEFAULT_BETA, Trajectory, rk4
from ._status import Status, raise_on_failure

__all__ = [
    "Coupling",
    "coupling",
    "CTCSolution",
    "ctc_accelerations",
    "inverse_dynamics",
    "LagrangeCTC",
    "DiscretizationCTC",
    "TANGENTIAL_RCOND",
]

Array = jax.Array

#: A scaled coupling matrix sigma_q N H whose reciprocal condition number is below this is
#: treated as singular (tangential realisation).
TANGENTIAL_RCOND = 1e-9


class Coupling(NamedTuple):
    """Solvability of acceleration-level CTC at one state (DESIGN 4A).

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
    """Tell whether acceleration-level CTC (method="multipliers", `LagrangeCTC`) applies at q.

    Computes the l x l coupling matrix sigma_q N H of DESIGN 4A, its scaled singular values, rank
    and condition: nonsingular = orthogonal realisation (strong inertial coupling), singular =
    tangential realisation (e.g. a non-collocated output of relative degree 4), where only
    direct discretization (method="discretization", `DiscretizationCTC`) works.

    Arguments:
        model, servo: the plant model and the task.
        q: (n,) configuration; t: time.

    Returns:
        `Coupling`.
    """
    q = jnp.asarray(q)
    t = jnp.asarray(t, q.dtype)
    z = jnp.zeros_like(q)
    A = constraint_levels(model, q, z, t).jac
    S = servo_levels(servo, q, z, t).jac
    return _coupling_from(_m_solver(model.M(q)), A, S, model.H(q))


class CTCSolution(NamedTuple):
    """One solve of the extended hyper-matrix: q'' (n,), lam (m,), u (l,), status, coupling rcond."""

    qdd: Array
    lam: Array
    u: Array
    status: Array
    rcond: Array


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
) -> CTCSolution:
    """Solve the extended hyper-matrix of DESIGN 4A at one state for (q'', lam, u).

    Eliminates q'' = M^-1 (H u - C - A^T lam) (Schur complement of M) and solves

        [B M^-1 A^T, -B M^-1 H] [lam; u] = -B M^-1 C - [b_phi; b_sigma],  B = [phi_q; sigma_q],

    with b_phi from (3.27) (gains alpha, beta) and b_sigma from (3.31) (gains K_alpha, K_beta,
    scalars or l x l matrices).

    Returns:
        `CTCSolution`; status TANGENTIAL when sigma_q N H is singular (then u is not meaningful),
        SINGULAR when A M^-1 A^T is, NONFINITE on NaN/inf.  For m, l <= 8 the status is decided
        from the scaled pivots of the eliminations (cheap), rcond is always the scaled
        singular-value ratio of `coupling`.
    """
    terms = dynamics_terms(model, q, qd, t, alpha, beta)
    sl = servo_levels(servo, q, qd, t)
    b_sigma = baumgarte_rhs(sl, k_alpha, k_beta)
    A, S, H, M = terms.phi.jac, sl.jac, terms.H, terms.M
    m, l = A.shape[0], H.shape[1]
    if max(m, l) > _small.UNROLL_MAX:
        return _ctc_accelerations_lapack(terms, sl, b_sigma)
    # Performance path (DESIGN 6): M^-1 once (unbatched and loop-invariant for constant M), block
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
        u, piv_G = _small.solve_pivots(G, mm(S, mm(Minv_At, Pinv_r1)) - r2)
        lam = Pinv_r1 + mm(Pinv_AMH, u)
        singular_P = _small.pivots_singular(piv_P, 1e-13)
    else:
        G = mm(S, Minv_H)
        u, piv_G = _small.solve_pivots(G, -r2)
        lam = jnp.zeros((0,), q.dtype)
        singular_P = jnp.asarray(False)
    qdd = mm(Minv_H, u) - Minv_C - mm(Minv_At, lam)
    # status from the pivots of the eliminations just done (a few comparisons); the returned
    # rcond keeps its singular-value definition and is dead code (removed by XLA) where, as in
    # `LagrangeCTC.step`, only u and the status are used.
    tangential = _pivot_tangential(piv_G, S, H, Minv, model.constant_mass)
    rcond, _ = _coupling_rank(G, S, H, Minv, model.constant_mass)
    y = jnp.concatenate([lam, u])
    finite = jnp.all(jnp.isfinite(y)) & jnp.all(jnp.isfinite(qdd))
    status = jnp.where(
        singular_P, Status.SINGULAR,
        jnp.where(tangential, Status.TANGENTIAL, jnp.where(finite, Status.SUCCESS, Status.NONFINITE)),
    ).astype(jnp.int32)
    return CTCSolution(qdd, lam, u, status, rcond)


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


def _coupling_rank(G, S, H, Minv, constant_mass):
    """rcond and tangential of `_coupling_from` (same scaling and thresholds), unrolled."""
    Minv_norm = jnp.linalg.norm(Minv, 2) if constant_mass else _small.norm2(Minv)
    scale = _small.norm2(S) * Minv_norm * jnp.linalg.norm(H, axis=0)
    scale = jnp.where(scale > 0, scale, 1.0)
    sv = _small.singular_values(G / scale[None, :])
    smax = jnp.maximum(_max(sv), jnp.finfo(G.dtype).tiny)
    rcond = _min(sv) / smax
    rank = sum(((s > TANGENTIAL_RCOND * smax) & (s > TANGENTIAL_RCOND)).astype(jnp.int32) for s in sv)
    tangential = ~(rank == G.shape[0]) | ~jnp.isfinite(rcond)
    return rcond, tangential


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


# ------------------------------------------------------------------------------------------------
# Direct discretization (DESIGN 4B)


def static_inputs(model: Model, q: Array, qd: Array, t) -> tuple[Array, Array]:
    """Least-squares static guess for (lam, u): [A^T, -H] [lam; u] = -C (q'' = 0).

    The first Newton solve of direct discretization needs consistent multipliers and inputs:
    with lam = 0, u = 0 the Jacobian can be exactly singular (DESIGN 4B).
    """
    A = constraint_levels(model, q, qd, t).jac
    K = jnp.concatenate([A.T, -model.H(q)], axis=1)
    y = jnp.linalg.lstsq(K, -model.C(q, qd, t))[0]
    m = A.shape[0]
    return y[:m], y[m:]


def _be_residual(model: Model, servo_fn, q, v, t_next, h, dims):
    """Backward-Euler residual of (3.1), (3.2), (3.3) at t_{k+1} for z = (v_{k+1}, lam, u)."""
    n, m = dims.n, dims.m

    def F(z):
        v1, lam, u = z[:n], z[n : n + m], z[n + m :]
        q1 = q + h * v1
        A = constraint_levels(model, q1, v1, t_next).jac
        dyn = model.M(q1) @ (v1 - v) + h * (model.C(q1, v1, t_next) + A.T @ lam - model.H(q1) @ u)
        return jnp.concatenate([dyn, model.phi(q1, t_next), servo_fn(q1, t_next)])

    return F


def _be_value_and_jac(model: Model, servo_fn, q, v, t_next, h, dims):
    """z -> (F(z), dF/dz) for the backward-Euler residual F of `_be_residual`, using its structure:
    (lam, u) enter only the dynamics rows, linearly, through h (A(q1)^T lam - H(q1) u), so their
    Jacobian columns are [h A(q1)^T; 0; 0] and [-h H(q1); 0; 0] (q1 = q + h v1 does not depend on
    them); only the n columns of v1 take a forward-mode pass (`jax.jacfwd`), which also returns
    F(z), A(q1) and H(q1).  Same residual and Jacobian as ``jax.jacfwd(F)`` (to round-off), with
    n instead of n + m + l tangent directions."""
    n, m = dims.n, dims.m
    F = _be_residual(model, servo_fn, q, v, t_next, h, dims)

    def fj(z):
        lam, u = z[n : n + m], z[n + m :]

        def of_v(v1):
            q1 = q + h * v1
            y = F(jnp.concatenate([v1, lam, u]))
            return y, (y, constraint_levels(model, q1, v1, t_next).jac, model.H(q1))

        J_v, (y, A, H) = jax.jacfwd(of_v, has_aux=True)(z[:n])
        rest = jnp.zeros((y.shape[0] - n, m + H.shape[1]), y.dtype)
        J_lu = jnp.concatenate([jnp.concatenate([h * A.T, -h * H], axis=1), rest], axis=0)
        return y, jnp.concatenate([J_v, J_lu], axis=1)

    return F, fj


def _be_step(model, servo_fn, q, v, z_guess, t_next, h, dims, tol, max_iter):
    """One backward-Euler step: scaled Newton (`newton`) on `_be_residual`, Jacobian by
    `_be_value_and_jac`."""
    F, fj = _be_value_and_jac(model, servo_fn, q, v, t_next, h, dims)
    sol = _newton(F, fj, z_guess, tol=tol, max_iter=max_iter)
    v1 = sol.z[: dims.n]
    return q + h * v1, sol


def _shift(x: Array, s: int) -> Array:
    """x[k] <- x[k + s], holding the last value at the end (s >= 0)."""
    if s == 0:
        return x
    return jnp.concatenate([x[s:], jnp.repeat(x[-1:], s, axis=0)], axis=0)


def _discretization(model, servo, ts, q0, qd0, dims, *, tol, max_iter, align):
    h_all = jnp.diff(ts)
    lam0, u0 = static_inputs(model, q0, qd0, ts[0])
    z0 = jnp.concatenate([qd0, lam0, u0])

    def step(carry, k):
        q, v, z = carry
        h = h_all[k]
        q1, sol = _be_step(model, servo, q, v, z, ts[k + 1], h, dims, tol, max_iter)
        return (q1, sol.z[: dims.n], sol.z), (q1, sol.z, sol.status, sol.iterations, sol.rcond)

    _, (qs, zs, st, iters, rcond) = jax.lax.scan(step, (q0, qd0, z0), jnp.arange(ts.shape[0] - 1))
    n, m = dims.n, dims.m
    q = jnp.concatenate([q0[None], qs])
    qd = jnp.concatenate([qd0[None], zs[:, :n]])
    lam_be = jnp.concatenate([lam0[None], zs[:, n : n + m]])
    u_be = jnp.concatenate([u0[None], zs[:, n + m :]])
    status = jnp.concatenate([jnp.zeros((1,), jnp.int32), st])
    if align:
        # Backward Euler: q_{k+1} - 2 q_k + q_{k-1} = h^2 a_{k+1}, so the forces found at step k+1
        # act at t_k (lag h); an input that reaches sigma only through two more integrations
        # (relative degree 4, tangential) lags 2h.  Align each to the time it acts.
        cp = coupling(model, servo, q0, ts[0])
        lam = _shift(lam_be, 1)
        u = jnp.where(cp.column_coupled[None, :], _shift(u_be, 1), _shift(u_be, 2))
    else:
        lam, u = lam_be, u_be
    info = dict(iterations=jnp.concatenate([jnp.zeros((1,), iters.dtype), iters]),
                rcond=jnp.concatenate([jnp.ones((1,), rcond.dtype), rcond]))
    return Trajectory(ts, q, qd, u, lam, status), info


# ------------------------------------------------------------------------------------------------
# Fully actuated Newton (DESIGN 4C)


def _fully_actuated(model, servo, ts, q0, dims, *, tol, max_iter):
    def g(q, t):
        return jnp.concatenate([model.phi(q, t), servo(q, t)])

    def at(q_guess, t):
        sol = newton(lambda q: g(q, t), q_guess, tol=tol, max_iter=max_iter)
        q = sol.z
        B = jax.jacfwd(g)(q, t)
        g_t = time_derivative(g)(q, jnp.zeros_like(q), t)
        qd = jnp.linalg.solve(B, -g_t)  # implicit differentiation of g(q(t), t) = 0
        qdd = jnp.linalg.solve(B, -levels(g, q, qd, t).gamma)
        A = B[: dims.m]
        K = jnp.concatenate([A.T, -model.H(q)], axis=1)  # n x (m + l), square
        y = jnp.linalg.solve(K, -model.C(q, qd, t) - model.M(q) @ qdd)
        finite = jnp.all(jnp.isfinite(y)) & jnp.all(jnp.isfinite(qdd))
        status = jnp.where(sol.status != 0, sol.status, jnp.where(finite, Status.SUCCESS, Status.NONFINITE))
        return q, qd, y[: dims.m], y[dims.m :], status.astype(jnp.int32), sol.iterations

    def step(q_prev, t):
        q, qd, lam, u, st, it = at(q_prev, t)
        return q, (q, qd, u, lam, st, it)

    _, (q, qd, u, lam, st, it) = jax.lax.scan(step, q0, ts)
    return Trajectory(ts, q, qd, u, lam, st), dict(iterations=it)


# ------------------------------------------------------------------------------------------------
# Acceleration level along the task (DESIGN 4A)


def _multipliers(model, servo, ts, q0, qd0, *, k_alpha, k_beta, alpha, beta, substeps):
    def accel(q, qd, t):
        sol = ctc_accelerations(model, servo, q, qd, t, k_alpha=k_alpha, k_beta=k_beta, alpha=alpha, beta=beta)
        return sol.qdd, sol

    def step(carry, k):
        q, qd = carry
        t = ts[k]
        h = (ts[jnp.minimum(k + 1, ts.shape[0] - 1)] - t) / substeps

        def sub(c, j):
            qn, qdn, sol = rk4(accel, c[0], c[1], t + j * h, h)
            return (qn, qdn), sol

        (qn, qdn), sols = jax.lax.scan(sub, (q, qd), jnp.arange(substeps, dtype=q0.dtype))
        sol = jax.tree_util.tree_map(lambda x: x[0], sols)  # the solve at (q, qd, t)
        # once a failed step has made the state non-finite, say so (not SINGULAR of a NaN matrix)
        finite = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(qd))
        st = jnp.where(finite, sol.status, Status.NONFINITE).astype(jnp.int32)
        return (qn, qdn), (q, qd, sol.u, sol.lam, st, sol.rcond)

    _, (q, qd, u, lam, st, rc) = jax.lax.scan(step, (q0, qd0), jnp.arange(ts.shape[0]))
    return Trajectory(ts, q, qd, u, lam, st), dict(coupling_rcond=rc)


_METHODS = ("multipliers", "discretization", "newton")


def inverse_dynamics(
    model: Model,
    servo: ServoConstraint,
    ts: Array,
    q0: Array,
    qd0: Array,
    *,
    method: str = "discretization",
    throw: bool = True,
    k_alpha=20.0,
    k_beta=100.0,
    alpha=DEFAULT_ALPHA,
    beta=DEFAULT_BETA,
    substeps: int = 1,
    tol: float = 1e-10,
    max_iter: int = 20,
    align: bool = True,
    return_info: bool = False,
) -> Trajectory:
    """Inputs u(t) that make the model realise the servo-constraints sigma(q, t) = 0 along ts.

    Arguments:
        model: the `Model`; servo: the task, one servo-constraint per input.
        ts: (N,) increasing time grid; q0, qd0: (n,) initial state, consistent with phi and sigma.
        method:
            "multipliers": acceleration-level extended hyper-matrix (DESIGN 4A; (3.27), (3.31)),
                integrated with RK4 (`substeps` per interval) under Baumgarte gains alpha, beta
                and servo gains k_alpha, k_beta; fails (TANGENTIAL) when sigma_q N H is singular.
            "discretization": backward Euler of the DAE with phi = 0 and sigma = 0 at every new
                time, one scaled Newton solve per step (DESIGN 4B), warm-started, first guess by
                a least-squares static solve.  With `align=True` (default) the inputs are shifted
                to the time they act: BE forces lag by h, and inputs not coupled at acceleration
                level (relative degree 4) by 2h; the aligned error falls like h^2.
            "newton": fully actuated systems (n = m + l): Newton on [phi; sigma](q, t) = 0 at each
                time, q' and q'' by implicit differentiation, u from the hyper-matrix (DESIGN 4C).
        throw: raise `SolverError` (naming the step and the failure) if any step fails; with
            throw=False inspect `Trajectory.status` instead.
        tol, max_iter: Newton tolerance on the scaled residual and iteration bound.
        return_info: also return a dict of diagnostics (Newton iterations and pivot rcond per
            step, or the coupling rcond for "multipliers").

    Returns:
        `Trajectory` with u[k] the input acting at ts[k] (and lam[k], q[k], qd[k] at ts[k]),
        status[k] a `jaxctc.Status` code; (trajectory, info) if `return_info`.
    """
    if method not in _METHODS:
        raise ValueError(f"inverse_dynamics: method must be one of {_METHODS}, got {method!r}")
    if method == "discretization":
        q0, qd0 = checks.warn_float32((q0, qd0), "inverse_dynamics(method='discretization')")
    q0, qd0 = checks.state(model, q0, qd0, "inverse_dynamics")
    # the alignment of the discretization inputs shifts by whole samples: it needs a uniform grid
    uniform = method == "discretization" and align
    ts = checks.time_grid(ts, "inverse_dynamics", dtype=q0.dtype, uniform=uniform)
    dims = model.dims(q0)
    validate_servo(servo, q0, dims)
    if method != "newton":  # for "newton", q0 is only the first guess of the position solve
        checks.consistent(model, q0, qd0, ts[0], "inverse_dynamics", servo=servo)
    if method == "multipliers":
        traj, info = _multipliers(
            model, servo, ts, q0, qd0, k_alpha=k_alpha, k_beta=k_beta, alpha=alpha, beta=beta, substeps=int(substeps)
        )
    elif method == "discretization":
        traj, info = _discretization(model, servo, ts, q0, qd0, dims, tol=tol, max_iter=max_iter, align=align)
    else:
        if dims.n != dims.m + dims.l:
            raise ValueError(
                f"inverse_dynamics: method='newton' needs a fully actuated model (n = m + l), got "
                f"n = {dims.n}, m = {dims.m}, l = {dims.l} ({dims.n - dims.m} DoF, {dims.l} inputs); "
                f"use method='discretization' or 'multipliers' for underactuated systems"
            )
        traj, info = _fully_actuated(model, servo, ts, q0, dims, tol=tol, max_iter=max_iter)
    if throw:
        raise_on_failure(traj.status, f"inverse_dynamics(method={method!r})")
    return (traj, info) if return_info else traj


# ------------------------------------------------------------------------------------------------
# Feedback controllers for closed_loop


class ControlOutput(NamedTuple):
    u: Array
    state: Any
    status: Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LagrangeCTC:
    """Acceleration-level computed torque control with the stabilised servo-constraint (3.31).

    At each sample, at the measured state, solves the extended hyper-matrix (DESIGN 4A) with the
    controller's own model for u, so that (with an exact model) the servo error obeys
    sigma'' + K_alpha sigma' + K_beta sigma = 0.

    Arguments:
        model: the controller's model (may differ from the plant's).
        servo: the task.
        k_alpha, k_beta: servo gains of (3.31) (scalars or l x l positive definite matrices).
        alpha, beta: Baumgarte gains of the controller's geometric constraint (3.27).
    """

    model: Model
    servo: ServoConstraint
    k_alpha: Any = 20.0
    k_beta: Any = 100.0
    alpha: Any = DEFAULT_ALPHA
    beta: Any = DEFAULT_BETA

    def init(self, q0: Array, qd0: Array, t0) -> Any:
        """Controller state (none for LagrangeCTC)."""
        return ()

    def step(self, state, q: Array, qd: Array, t, dt) -> ControlOutput:
        """Input for the coming sample from the measured state (q, qd) at time t."""
        sol = ctc_accelerations(
            self.model, self.servo, q, qd, t, k_alpha=self.k_alpha, k_beta=self.k_beta, alpha=self.alpha, beta=self.beta
        )
        return ControlOutput(sol.u, state, sol.status)

    def check(self, q0) -> None:
        """Raise if acceleration-level CTC is impossible at q0 (tangential realisation)."""
        cp = coupling(self.model, self.servo, q0, 0.0)
        if checks.is_concrete(cp.tangential) and bool(cp.tangential):
            raise ValueError(
                "LagrangeCTC: the coupling matrix sigma_q N H is singular at q0 (rank "
                f"{int(cp.rank)} of {cp.matrix.shape[0]}, scaled rcond {float(cp.rcond):.2e}): tangential "
                "realisation, acceleration-level CTC cannot produce the inputs. Use DiscretizationCTC "
                "(or inverse_dynamics(..., method='discretization'))."
            )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DiscretizationCTC:
    """Direct-discretization computed torque control with PD-modified servo-constraints (DESIGN 4B).

    At each sample, from the measured state (q, q') at t, one backward-Euler step of length dt is
    solved by Newton for (v, lam, u) such that the servo-constraints at t + dt equal the servo
    error prescribed by the PD law  e'' + K_D e' + K_P e = 0  (discretised by backward Euler from
    the measured e = sigma, e' = sigma'), i.e. q_c'' = q_c^d'' + K_D (q_c^d' - q_c') + K_P (q_c^d - q_c)
    for the coordinate form.  Works for tangential problems, where `LagrangeCTC` cannot.

    Arguments:
        model, servo: the controller's model and the task.
        dt: discretisation step (usually the sample time).
        kp, kd: PD gains (scalars or (l,) vectors).
        tol, max_iter: Newton settings.
    """

    model: Model
    servo: ServoConstraint
    dt: Any = 1e-3
    kp: Any = 100.0
    kd: Any = 20.0
    tol: float = dataclasses.field(default=1e-10, metadata=dict(static=True))
    max_iter: int = dataclasses.field(default=20, metadata=dict(static=True))

    def init(self, q0: Array, qd0: Array, t0) -> Array:
        """Warm start (v, lam, u) from the least-squares static solve."""
        lam0, u0 = static_inputs(self.model, q0, qd0, t0)
        return jnp.concatenate([qd0, lam0, u0])

    def target_error(self, q, qd, t):
        """Servo error at t + dt prescribed by backward Euler on e'' + K_D e' + K_P e = 0."""
        lv = servo_levels(self.servo, q, qd, t)
        h, kp, kd = self.dt, jnp.asarray(self.kp, q.dtype), jnp.asarray(self.kd, q.dtype)
        # [1, -h; h kp, 1 + h kd] [e1; ed1] = [e; ed]
        det = (1 + h * kd) + h * h * kp
        e1 = ((1 + h * kd) * lv.value + h * lv.vel) / det
        return e1

    def step(self, state, q: Array, qd: Array, t, dt) -> ControlOutput:
        """Input for the coming sample from the measured state (q, qd) at time t."""
        dims = self.model.dims(q)
        e1 = self.target_error(q, qd, t)
        servo = self.servo

        def servo_fn(q1, t1):
            return servo(q1, t1) - e1

        _, sol = _be_step(self.model, servo_fn, q, qd, state, t + self.dt, self.dt, dims, self.tol, self.max_iter)
        u = sol.z[dims.n + dims.m :]
        return ControlOutput(u, sol.z, sol.status)

    def check(self, q0) -> None:
        """Warn on float32 data (see `checks.warn_float32`)."""
        checks.warn_float32((q0,), "DiscretizationCTC")
