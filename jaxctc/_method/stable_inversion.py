"""Stable (non-causal) inversion: the bounded inverse of a task whose zero dynamics are unstable,
as one boundary-value problem over the whole (extended) grid (docs/theory.md, section "Stable
inversion").

The servo-constraint DAE (3.1)-(3.3) is discretised on the uniform grid by a staggered
central-difference (Stoermer-Verlet) collocation of order 2 (q, lam, u at the nodes, v at the half
steps: no sampling zeros, so relative degree 4 inverts as well as 2), its
boundary conditions split the zero dynamics (a dichotomy: the stable and marginal modes and the
hidden constraint levels are fixed at the start, the unstable modes at the end), and the whole
trajectory is solved by Newton with a block-tridiagonal Jacobian from autodiff, eliminated along
the grid by block QR, never as a dense (N p)^2 matrix.
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks as checks
from .. import _config
from .._kinematics import constraint_jacobian
from .._model import Model, ServoConstraint, validate_servo
from .._numerics import banded
from .._numerics.newton import PIVOT_TOL, _newton
from .._simulate import Trajectory
from .._status import Status, raise_on_failure
from .._structure import TaskStructure, _fmt, _linearisation, _output_jacobian, task_structure

__all__ = ["PREVIEW_TOL", "PreviewWarning", "stable_inversion"]

Array = jax.Array

#: the preview is too short (a `PreviewWarning`) when exp(-Re(lambda) T_pre) exceeds this for the
#: slowest unstable zero-dynamics eigenvalue lambda at the start
PREVIEW_TOL = 1e-3


class PreviewWarning(UserWarning):
    """`stable_inversion`: the preview before the task is too short for the unstable internal
    motion to decay (exp(-Re(lambda) T_pre) > `PREVIEW_TOL`): the start deviates from rest."""


def _plan(structure: TaskStructure, where: str) -> tuple:
    """(number of unstable modes, relative degrees, sign-function shift, unstable eigenvalues)."""
    if not isinstance(structure, TaskStructure):
        raise TypeError(f"{where}: argument 'structure' must be a jaxctc.TaskStructure, got {type(structure).__name__}")
    ev = structure.zero_dynamics_eigenvalues
    if not structure.regular or ev is None:
        raise ValueError(f"{where}: the task has no relative-degree vector at the start (decoupling matrix "
                         f"singular: {structure}); stable inversion needs a regular task")
    bad = structure.unstable_eigenvalues
    delta = 0.5 * float(np.min(bad.real)) if bad.size else 1.0
    rdeg = tuple(int(r) for r in structure.relative_degree)
    if max(rdeg) > 4:
        raise ValueError(f"{where}: relative degree {max(rdeg)} > 4 is not supported (the collocation's "
                         f"boundary rows cover outputs of relative degree up to 4); got {rdeg}")
    return int(bad.size), rdeg, delta, bad


def _sign(X: Array, iterations: int = 60) -> Array:
    """Matrix sign function by the determinant-scaled Newton iteration X <- (mu X + (mu X)^-1) / 2."""
    k = X.shape[0]

    def body(_, X):
        mu = jnp.exp(-jnp.linalg.slogdet(X)[1] / k)
        return 0.5 * (mu * X + jnp.linalg.inv(mu * X))

    return jax.lax.fori_loop(0, iterations, body, X)


def _boundary_rows(model, servo, q, qd, t, n_unstable: int, rdeg: tuple, delta: float):
    """Rows (on x - x*, x = (q, v)) of the dichotomy boundary conditions from the linearisation at
    the rest state (q, qd, t) (docs/theory.md, section 8): (start rows, end rows).  In the reduced
    coordinates xi = T^T x of {phi = 0, phi' = 0}, with A_cl = A_r - B_r D^-1 C* (the inputs that
    hold sigma^(r_i) = 0), E_U is the invariant subspace of the eigenvalues with Re > delta
    (from the matrix sign of A_cl - delta I).  Start rows: the annihilator of E_U and of the
    position-level output rows c_i (those are the node equations sigma = 0 already); end rows:
    the left unstable invariant subspace.  Outputs of relative degree 3 or 4 also leave their
    velocity-level row free at the start (sigma at nodes 0, 1 fixes it); the third result is their
    decoupling rows D_i (for the hold rows at the end, `_residual`)."""
    n = q.shape[0]
    Fx, Fu, G, _ = _linearisation(model, q, qd, t)
    Cy = _output_jacobian(servo, q, t)
    k = 2 * n - G.shape[0]
    T = jnp.linalg.svd(G)[2][G.shape[0]:].T if G.shape[0] else jnp.eye(2 * n, dtype=q.dtype)
    Ar, Br, Cr = T.T @ Fx @ T, T.T @ Fu, Cy @ T
    Drows, Crows, levels = [], [], [Cr]
    for i, r in enumerate(rdeg):
        c = Cr[i]
        for j in range(r - 1):
            c = c @ Ar
            if j == 0 and r > 2:  # the velocity level of an output of relative degree 3 or 4: the
                levels.append(c[None])  # node equations sigma at nodes 0, 1 fix it (docs/theory.md)
        Drows.append(c @ Br)
        Crows.append(c @ Ar)
    D = jnp.stack(Drows)
    if n_unstable:
        Acl = Ar - Br @ jnp.linalg.solve(D, jnp.stack(Crows))
        P = 0.5 * (jnp.eye(k, dtype=q.dtype) + _sign(Acl - delta * jnp.eye(k, dtype=q.dtype)))
        Uu, _, Vt = jnp.linalg.svd(P)
        E, left = Uu[:, :n_unstable], Vt[:n_unstable]
        fixed = jnp.concatenate([E.T] + levels)
    else:
        left, fixed = jnp.zeros((0, k), q.dtype), jnp.concatenate(levels)
    start = jnp.linalg.svd(fixed)[2][fixed.shape[0]:] if fixed.shape[0] else jnp.eye(k, dtype=q.dtype)
    high = np.array([r > 2 for r in rdeg], bool)
    return start @ T.T, left @ T.T, D[high]


def _rest_state(model, sig, q_guess, t, tol, max_iter):
    """The rest state of the task held at its value at t: phi = 0, sigma = 0 and the static balance
    C(q, 0, t) + A^T lam - H u = 0 for (q, lam, u), by `newton` (differentiable)."""
    n = q_guess.shape[0]
    m = model.phi(q_guess, t).shape[0]

    def F(z):
        q, lam, u = z[:n], z[n:n + m], z[n + m:]
        A = constraint_jacobian(model, q, t)
        return jnp.concatenate([model.phi(q, t), sig(q, t), model.C(q, jnp.zeros_like(q), t) + A.T @ lam
                                - model.H(q) @ u])

    from .discretization import static_inputs

    lam0, u0 = static_inputs(model, q_guess, jnp.zeros_like(q_guess), t)
    sol = _newton(F, None, jnp.concatenate([q_guess, lam0, u0]), tol=tol, max_iter=max_iter)
    return sol.z[:n], sol.status


def _scales(B: banded.BlockTridiagonal):
    """Row and column scales (powers of two, as `equilibrate`) of a block-tridiagonal matrix."""

    def pow2(x):
        x = jnp.where((x > 0) & jnp.isfinite(x), x, 1.0)
        return jnp.exp2(-jnp.round(jnp.log2(x)))

    z = jnp.zeros_like(B.D[:1, 0])
    colmax = jnp.max(jnp.abs(B.D), axis=1)
    colmax = jnp.maximum(colmax, jnp.concatenate([jnp.max(jnp.abs(B.L[1:]), axis=1), z]))
    colmax = jnp.maximum(colmax, jnp.concatenate([z, jnp.max(jnp.abs(B.U[:-1]), axis=1)]))
    c = pow2(colmax)
    cp, cn = jnp.concatenate([c[:1], c[:-1]]), jnp.concatenate([c[1:], c[-1:]])
    rowmax = jnp.maximum(jnp.max(jnp.abs(B.L * cp[:, None, :]), axis=2), jnp.max(jnp.abs(B.D * c[:, None, :]), axis=2))
    rowmax = jnp.maximum(rowmax, jnp.max(jnp.abs(B.U * cn[:, None, :]), axis=2))
    return pow2(rowmax), c


def _scaled(B, r, c):
    cp, cn = jnp.concatenate([c[:1], c[:-1]]), jnp.concatenate([c[1:], c[-1:]])
    return banded.BlockTridiagonal(r[:, :, None] * B.L * cp[:, None, :], r[:, :, None] * B.D * c[:, None, :],
                                   r[:, :, None] * B.U * cn[:, None, :])


def _blocks(g, N, p, dtype):
    return banded.blocks_from_linear(lambda x: g(x.reshape(N, p)).ravel(), N, p, dtype)


def _banded_newton(F, w0, tol, max_iter, xtol=1e-13):
    """Newton on F(w) = 0, w (N, p), with the block-tridiagonal Jacobian of `_blocks` (one
    `jax.linearize` per iterate), frozen equilibration, the tests and statuses of `newton`, and
    the implicit derivative through `jax.lax.custom_root` with the same banded solve."""
    N, p = w0.shape

    def solve(f, guess):
        def fj(w):
            Fw, g = jax.linearize(f, w)
            return Fw, _blocks(g, N, p, w.dtype)

        F0, B0 = fj(guess)
        r, c = _scales(B0)

        def cond(s):
            return (s[3] < max_iter) & ~s[5]

        def body(s):
            w, Fw, B, k, _, _, prev = s
            fac = banded.factor(_scaled(B, r, c))
            dz = banded.solve(fac, -r * Fw)
            w_new = w + c * dz
            F_new, B_new = fj(w_new)
            step = jnp.max(jnp.abs(dz))
            bad = ~jnp.all(jnp.isfinite(w_new)) | ~jnp.all(jnp.isfinite(F_new)) | (fac.rcond < PIVOT_TOL)
            small = jnp.max(jnp.abs(r * F_new)) <= tol
            done = bad | (small & ((step <= xtol * (1.0 + jnp.max(jnp.abs(w_new / c)))) | (step > 0.5 * prev)))
            keep = lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.where(bad, x, y), a, b)
            return keep(w, w_new), keep(Fw, F_new), keep(B, B_new), k + 1, fac.rcond, done, step

        one = jnp.ones((), guess.dtype)
        init = (guess, F0, B0, jnp.asarray(0), one, jnp.asarray(False), jnp.asarray(jnp.inf, guess.dtype))
        w, Fw, _, k, rc, _, _ = jax.lax.while_loop(cond, body, init)
        resid = jnp.max(jnp.abs(r * Fw))
        finite = jnp.all(jnp.isfinite(w)) & jnp.all(jnp.isfinite(Fw)) & jnp.isfinite(resid)
        status = jnp.where(~finite, Status.NONFINITE, jnp.where(rc < PIVOT_TOL, Status.SINGULAR,
                           jnp.where(resid <= tol, Status.SUCCESS, Status.NOT_CONVERGED)))
        status = jnp.where(jnp.all(jnp.isfinite(F0)), status, Status.NONFINITE)
        return w, (status.astype(w.dtype), k.astype(w.dtype), resid, rc)

    def tangent_solve(g, y):
        B = _blocks(g, N, p, y.dtype)
        r, c = _scales(B)
        return c * banded.solve(banded.factor(_scaled(B, r, c)), r * y)

    w, aux = jax.lax.custom_root(F, w0, solve, tangent_solve, has_aux=True)
    return w, jax.tree_util.tree_map(jax.lax.stop_gradient, aux)


def _residual(model, sig, t, q0, qd0, q_end, rows_start, rows_end, rows_hold, dims):
    """w (N, p) -> the residual (N, p) of the collocation BVP (docs/theory.md, "Stable inversion"):
    block j holds (q_j, v_{j-1/2}, lam_j, u_j); the rows are [start conditions on (q_0, v_0);
    per node j < N-1: phi, sigma at node j, the q-row q_{j+1} - q_j - h v_{j+1/2} and the v-row
    M(q_j) (v_{j+1/2} - v_{j-1/2}) - h (H u_j - C(q_j, v_j, t_j) - A^T lam_j), v_j the mean of the
    two half-step velocities; last node: phi, sigma, the unused (lam, u) of the last block = 0,
    end conditions].  An output of relative degree 3 or 4 reaches its node equation two steps after
    the input: its velocity level is left free at the start (fixed by sigma at nodes 0, 1) and its
    input combination `rows_hold` (the decoupling row) held over the last two inputs,
    D_i (u_{N-2} - u_{N-3}) = 0 (exact when the task is at rest there), a row placed before the
    last group.  All cut into N chunks of p rows (row chunk j touches w_{j-1}, w_j, w_{j+1}:
    block tridiagonal)."""
    n, m = dims.n, dims.m
    N = t.shape[0]
    h = t[1] - t[0]

    def F(w):
        q, vh, Y = w[:, :n], w[:, n:2 * n], w[:, 2 * n:]
        lam, u = Y[:, :m], Y[:, m:]
        node = jax.vmap(lambda q, t: jnp.concatenate([model.phi(q, t), sig(q, t)]))(q, t)
        vn = 0.5 * (vh[:-1] + vh[1:])  # node velocities v_0 .. v_{N-2}

        def dyn(q, v, t, va, vb, lam, u):
            A = constraint_jacobian(model, q, t)
            return model.M(q) @ (vb - va) - h * (model.H(q) @ u - model.C(q, v, t) - A.T @ lam)

        vrows = jax.vmap(dyn)(q[:-1], vn, t[:-1], vh[:-1], vh[1:], lam[:-1], u[:-1])
        qrows = q[1:] - q[:-1] - h * vh[1:]
        groups = jnp.concatenate([node[:-1], vrows, qrows], axis=1)
        hold = rows_hold @ (u[-2] - u[-3])
        phid = jax.jvp(model.phi, (q[0], t[0]), (vn[0], jnp.ones_like(t[0])))[1]
        x0 = jnp.concatenate([q[0] - q0, vn[0] - qd0])
        xe = jnp.concatenate([q[-1] - q_end, vh[-1]])
        start = jnp.concatenate([phid, rows_start @ x0])
        last = jnp.concatenate([node[-1], Y[-1], rows_end @ xe])
        return jnp.concatenate([start, groups[:-1].ravel(), hold, groups[-1], last]).reshape(N, -1)

    return F


def _extrapolate_last(X: Array) -> Array:
    """X with its last row replaced by the linear extrapolation 2 X[-2] - X[-3]."""
    return jnp.concatenate([X[:-1], (2.0 * X[-2] - X[-3])[None]])


def _node_velocities(vh: Array) -> Array:
    """Node velocities from the half-step ones (block j holds v_{j-1/2}): means of neighbours,
    the last by linear extrapolation."""
    return _extrapolate_last(jnp.concatenate([0.5 * (vh[:-1] + vh[1:]), vh[-1:]]))


@_config.jit(static_argnames=("plan", "tol", "max_iter"))
def _core(model, servo, t, t_first, t_last, q0, qd0, plan, tol, max_iter):
    n_unstable, rdeg, delta = plan
    dims = model.dims(q0)
    n, m, l = dims.n, dims.m, dims.l
    N = t.shape[0]

    def sig(q, tt):
        return servo(q, jnp.clip(tt, t_first, t_last))

    q_end, st_end = _rest_state(model, sig, q0, t[-1], tol, max_iter)
    # the rows select directions only (no derivative through them: the SVDs of a projector are
    # degenerate); the solution depends on them at the level of exp(-Re(lambda) T_pre)
    frozen = jax.lax.stop_gradient((model, servo, q0, qd0, q_end, t_first, t_last))
    rs, _, _ = _boundary_rows(*frozen[:4], frozen[5], n_unstable, rdeg, delta)
    _, re, de = _boundary_rows(frozen[0], frozen[1], frozen[4], jnp.zeros_like(q0), frozen[6], n_unstable, rdeg, delta)
    F = _residual(model, sig, t, q0, qd0, q_end, rs, re, de, dims)
    from .discretization import static_inputs

    lam0, u0 = static_inputs(model, q0, qd0, t[0])
    s = jnp.clip((t - t_first) / (t_last - t_first), 0.0, 1.0)[:, None]
    w0 = jnp.concatenate([q0 + s * (q_end - q0), jnp.broadcast_to(qd0, (N, n)),
                          jnp.broadcast_to(jnp.concatenate([lam0, u0]), (N, m + l))], axis=1)
    w, (status, iters, resid, rcond) = _banded_newton(F, w0, tol, max_iter)
    q, v, Y = w[:, :n], _node_velocities(w[:, n:2 * n]), w[:, 2 * n:]
    Yn = _extrapolate_last(Y)
    status = jnp.maximum(status.astype(jnp.int32), st_end)
    finite = jnp.all(jnp.isfinite(w), axis=1)
    status = jnp.where(finite, jnp.full((N,), status, jnp.int32), Status.NONFINITE).astype(jnp.int32)
    full = lambda x: jnp.full((N,), x)
    stats = dict(iterations=full(iters).astype(jnp.int32), residual=full(resid), rcond=full(rcond),
                 v_half=w[:, n:2 * n])
    return Trajectory(t=t, q=q, qd=v, u=Yn[:, m:], lam=Yn[:, :m], status=status,
                      servo_error=jax.vmap(sig)(q, t), constraint_error=jax.vmap(model.phi)(q, t), stats=stats)


def _preview(preview, where: str) -> tuple[float, float]:
    pair = tuple(preview) if isinstance(preview, (tuple, list)) else (preview, preview)
    if len(pair) != 2 or not all(isinstance(x, (int, float, np.floating, np.integer)) for x in pair) \
            or not all(np.isfinite(x) and x >= 0 for x in pair):
        raise ValueError(f"{where}: argument 'preview' must be a non-negative number of seconds or a pair "
                         f"(before, after), got {preview!r}")
    return float(pair[0]), float(pair[1])


def stable_inversion(model: Model, servo: ServoConstraint, ts: Array, q0: Array, qd0: Array, *,
                     preview=1.0, tol: float = 1e-10, max_iter: int = 20, throw: bool = True,
                     structure: TaskStructure | None = None) -> Trajectory:
    """The bounded (non-causal) inverse of a task, also when its zero dynamics are unstable
    (non-minimum phase), as one boundary-value problem (docs/theory.md, section "Stable inversion").

    Formulation.  On the extended uniform grid t_k = ts[0] - T_pre + k h (the step h of ts, up to
    ts[-1] + T_post), with the task held at its end values outside ts (sigma evaluated at
    clip(t, ts[0], ts[-1])), the unknowns are q_k, lam_k, u_k at the nodes and v_{k+1/2} at the half
    steps; the equations are the central-difference (Stoermer-Verlet) collocation of (3.1)-(3.3),
    order 2:

        q_{k+1} - q_k = h v_{k+1/2},
        M(q_k) (v_{k+1/2} - v_{k-1/2}) = h (H(q_k) u_k - C(q_k, v_k, t_k) - A(q_k)^T lam_k),
        phi(q_k, t_k) = 0,   sigma(q_k, t_k) = 0   at every node

    (v_k the mean of the two half-step velocities; unlike the trapezoidal rule it has no sampling
    zeros at z = -1, so outputs of relative degree 4 invert without a growing (-1)^k mode), and
    2 n - m - l boundary conditions that split the zero
    dynamics (a dichotomy, from the linearisation of `task_structure`, section 8): at the start
    phi'(q_0, v_0) = 0 and every direction of the state except the unstable zero-dynamics modes
    (the hidden output levels, the stable and marginal modes) equal to (q0, qd0); at the end the
    unstable modes equal to the rest state of the final task value (solved for: phi = 0,
    sigma = 0, static balance).  For a linear system with the task constant outside ts these are
    exact: the bounded solution has no stable-mode motion before the task moves and no unstable
    one after it stops.  The unstable modes therefore move before ts[0] (the input acts before
    the output moves), and the start r.q[0], r.qd[0] deviates from (q0, qd0) along them by about
    exp(-Re(lambda) T_pre) of their size at ts[0]: a `PreviewWarning` names lambda and the needed
    preview when that exceeds `PREVIEW_TOL`.  A minimum-phase or flat task gets no end conditions
    (everything is fixed at the start): the causal inverse, to O(h^2).  Relative degrees up to 4
    (docs/theory.md for the rows of degree 3, 4; above 4: ValueError).  Newton (tolerance `tol`
    on the equilibrated residual, at most `max_iter` iterations) uses the block-tridiagonal
    Jacobian from autodiff, eliminated along the grid by block QR;
    its derivative comes from the implicit function theorem (`jax.lax.custom_root`, the same
    banded solve).

    Arguments:
        model, servo: the `Model` (3.1)-(3.2) and the task (3.3); q0, qd0: the rest state at ts[0],
            consistent with phi and sigma there.
        ts: the task's uniform grid (concrete: it fixes the shapes).
        preview: seconds added before ts[0] and after ts[-1] (a number for both or a pair).
        tol, max_iter: Newton's tolerance and iteration bound.
        throw: raise `SolverError` when a node's status is not SUCCESS.
        structure: the `task_structure` at (q0, qd0, ts[0]); None: computed here (concrete
            arguments needed: pass it under jax.jit / vmap / grad).  Its unstable eigenvalues
            and relative degrees shape the boundary conditions.

    Returns:
        `Trajectory` on the extended grid (``r.t[0] = ts[0] - T_pre``): q, qd, u, lam at the nodes
        (qd: means of the half-step velocities; the last qd, u, lam extrapolated), status per node (SUCCESS,
        NOT_CONVERGED, SINGULAR, NONFINITE), servo_error (the task imposed at the nodes:
        round-off), constraint_error; stats: iterations, residual, rcond, v_half (N, n: v_{k-1/2}).
    """
    where = "stable_inversion"
    q0, qd0 = checks.state(model, q0, qd0, where)
    if not checks.is_concrete(jnp.asarray(ts)):
        raise ValueError(f"{where}: argument 'ts' must be concrete (it fixes the grid); close over it under jax.jit")
    ts = np.asarray(checks.time_grid(ts, where, dtype=q0.dtype, uniform=True))
    pre, post = _preview(preview, where)
    checks.positive_tol(tol, "tol", where)
    checks.positive_int(max_iter, "max_iter", where)
    dims = model.dims(q0)
    validate_servo(servo, q0, dims, where)
    leaves = jax.tree_util.tree_leaves((model, servo, q0, qd0))
    concrete = not _config.staging() and not any(isinstance(x, jax.core.Tracer) for x in leaves)
    if concrete:
        checks.consistent(model, q0, qd0, ts[0], where, servo=servo)
    if structure is None:
        if not concrete:
            raise ValueError(f"{where}: the arguments are traced (jax.jit / vmap / grad): pass "
                             "structure=jaxctc.task_structure(model, servo, q0, qd0, ts[0]) computed outside")
        structure = task_structure(model, servo, q0, qd0, ts[0])
    n_unstable, rdeg, delta, bad = _plan(structure, where)
    if bad.size:
        slow = bad[int(np.argmin(bad.real))]
        if np.exp(-slow.real * pre) > PREVIEW_TOL:
            need = np.log(1.0 / PREVIEW_TOL) / slow.real
            warnings.warn(f"{where}: preview {pre:.4g} s too short: the unstable zero-dynamics eigenvalue "
                          f"{_fmt([slow])} 1/s decays only to exp(-Re(lambda) T_pre) = {np.exp(-slow.real * pre):.2g} "
                          f"before ts[0]; a preview of at least {need:.3g} s is needed", PreviewWarning, stacklevel=2)
    h = float(ts[1] - ts[0])
    n_pre, n_post = int(round(pre / h)), int(round(post / h))
    k = np.arange(-n_pre, ts.shape[0] + n_post)
    t = jnp.asarray(ts[0] + h * k, q0.dtype)
    if t.shape[0] < 4:
        raise ValueError(f"{where}: the extended grid needs at least 4 nodes, got {t.shape[0]}")
    traj = _core(model, servo, t, jnp.asarray(ts[0], q0.dtype), jnp.asarray(ts[-1], q0.dtype), q0, qd0,
                 (n_unstable, rdeg, delta), float(tol), int(max_iter))
    if throw:
        raise_on_failure(traj.status, where)
    return traj
