"""Taylor machinery of the derivative arrays (docs/theory.md, section 4D (derivative arrays)):
time derivatives by Taylor-mode autodiff, the series of phi (3.2), sigma (3.3) and the dynamics
residual (3.1), the Taylor series of the constrained motion, the relative degree by autodiff, and
the minimum-norm Gauss-Newton (equilibrated, bounded, implicitly differentiable) that solves the
arrays of `_derivative_array`.

Every quantity of the derivative array is a time derivative of a position-level function along
a path: with x(s) = x_0 + x_1 s + x_2 s^2 / 2! + ... (x_k the k-th DERIVATIVE at s = 0, not the
normalised Taylor coefficient), ``taylor_derivatives(f, (x_0,), ((x_1, ..., x_K),))`` returns
f(x_0) and d^k/ds^k f(x(s)) at s = 0 for k = 1..K, all orders from ONE pass of Taylor-mode
autodiff (`jax.experimental.jet`, whose default ``factorial_scaled=True`` uses exactly this
derivative convention; checked in the tests: jet(exp, (0,), ((1, 0, 0),)) = (1, [1, 1, 1])).
Time enters as an ordinary primal with series (1, 0, ..., 0).  ``mode="jvp"`` computes the same
numbers by K nested forward-mode JVPs (cost ~3^K, a fallback for primitives jet lacks).
"""

from __future__ import annotations

import functools
import math
from typing import Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import jet as _jet

from .. import _config
from .._model import Model, ServoConstraint
from .loops import entangle
from .newton import equilibrate, _value_and_jacfwd
from .._status import Status

__all__ = ["taylor_derivatives", "time_series", "taylor_shift", "relative_degree", "MODES", "RELATIVE_DEGREE_RTOL",
           "NULL_RCOND", "DETERMINED_TOL"]

Array = jax.Array

MODES = ("jet", "jvp")


def time_series(t, K: int) -> list:
    """The derivative series of the time itself along s -> t + s.

    Arguments:
        t: the time (scalar array: its dtype is used); K: number of terms.
    Returns:
        [1, 0, ..., 0] (K scalars; [] for K = 0).
    """
    t = jnp.asarray(t)
    return ([jnp.ones_like(t)] + [jnp.zeros_like(t) for _ in range(K - 1)]) if K > 0 else []


def taylor_derivatives(
    f: Callable, primals: Sequence, series: Sequence[Sequence], *, mode: str = "jet"
) -> tuple[Array, list]:
    """Time derivatives of f along a path given by its derivatives (docs/theory.md, section 4D).

    Arguments:
        f: ``f(*primals) -> array`` (any jnp/lax function: forces by ``jax.grad`` of a potential,
            norms, atan2, ... are fine for both modes).
        primals: tuple of arrays x_0 (one per argument of f).
        series: one sequence per primal of K arrays (x_1, ..., x_K): the DERIVATIVES
            d^k x / ds^k at s = 0 (same shape as the primal).  Use `time_series` for time.
        mode: "jet" (one Taylor-mode pass, `jax.experimental.jet`) or "jvp" (K nested JVPs).

    Returns:
        (f(x_0), [f^(1), ..., f^(K)]): the value and the K derivatives of s -> f(x(s)) at s = 0.
    """
    if mode not in MODES:
        raise ValueError(f"taylor_derivatives: mode must be one of {MODES}, got {mode!r}")
    primals = tuple(jnp.asarray(p) for p in primals)
    series = [[jnp.asarray(c, p.dtype) for c in s] for p, s in zip(primals, series)]
    if len(series) != len(primals):
        raise ValueError(f"taylor_derivatives: {len(primals)} primals but {len(series)} series")
    K = len(series[0]) if series else 0
    if any(len(s) != K for s in series):
        raise ValueError(f"taylor_derivatives: every series needs the same number of terms, got {[len(s) for s in series]}")
    if K == 0:
        return f(*primals), []
    if mode == "jet":
        y, ys = _jet.jet(f, primals, tuple(tuple(s) for s in series))
        return y, list(ys)
    return _nested_jvp(f, primals, series, K)


def _nested_jvp(f, primals, series, K):
    dtype = jnp.result_type(*primals)

    def path(s):
        # x(s) = x_0 + sum_k x_k s^k / k!  (a polynomial: its derivatives at 0 are the x_k)
        return tuple(
            p + sum(c * (s**k / math.factorial(k)) for k, c in enumerate(ser, start=1))
            for p, ser in zip(primals, series)
        )

    def nest(k):
        if k == 0:
            return lambda s: [f(*path(s))]
        inner = nest(k - 1)

        def outer(s):
            p, t = jax.jvp(inner, (s,), (jnp.ones_like(s),))
            return p + [t[-1]]

        return outer

    out = nest(K)(jnp.zeros((), dtype))
    return out[0], out[1:]


def taylor_shift(X: Array, h) -> Array:
    """Derivatives at t + h of the polynomial with derivatives X[0..K] at t (top one held):

        X_j(t + h) = sum_{i >= j} X_i h^(i - j) / (i - j)!

    Arguments:
        X: (K + 1, ...) derivatives x, x', ..., x^(K) at t.
        h: the shift (scalar, may be traced).
    Returns:
        (K + 1, ...) the shifted derivatives (the predictor of the next solve).
    """
    K1 = X.shape[0]
    h = jnp.asarray(h, X.dtype)
    rows = []
    for j in range(K1):
        acc = X[j]
        for i in range(j + 1, K1):
            acc = acc + X[i] * (h ** (i - j) / math.factorial(i - j))
        rows.append(acc)
    return jnp.stack(rows) if K1 else X


#: sigma_i^(j) "depends on u^(0)" when |d sigma_i^(j) / du0| > this x its path magnitude
#: sum_k |d sigma_i^(j) / dq^(k)| |dq^(k) / du0| (the size of the terms whose sum it is: exact
#: cancellation in autodiff leaves ~1e-16 of it).
RELATIVE_DEGREE_RTOL = 1e-9


# ------------------------------------------------------------------------------------------------
# Series of phi (3.2), sigma (3.3) and the residual of (3.1), all orders from one pass each


def _phi_series(model, Q, t, K, mode):
    y, ys = taylor_derivatives(model.phi, (Q[0], t), (list(Q[1 : K + 1]), time_series(t, K)), mode=mode)
    return jnp.stack([y] + ys)  # (K + 1, m)


def _sigma_series(servo, Q, t, K, mode):
    y, ys = taylor_derivatives(servo, (Q[0], t), (list(Q[1 : K + 1]), time_series(t, K)), mode=mode)
    return jnp.stack([y] + ys)  # (K + 1, l)


def _dyn_series(model, Q, Lam, U, t, J, mode):
    """[g^(0), ..., g^(J)] (J + 1, n) of the residual of (3.1); needs Q[0..J+2], Lam[0..J], U[0..J]."""
    with_lam = len(Lam) > 0 and Lam[0].shape[0] > 0

    def g(q, qd, qdd, u, t, *lam):
        f = model.M(q) @ qdd + model.C(q, qd, t) - model.H(q) @ u
        if with_lam:  # phi_q^T lam as one vector-Jacobian product
            f = f + jax.vjp(lambda q_: model.phi(q_, t), q)[1](lam[0])[0]
        return f

    prim = (Q[0], Q[1], Q[2], U[0], t) + ((Lam[0],) if with_lam else ())
    ser = (Q[1 : J + 1], Q[2 : J + 2], Q[3 : J + 3], U[1 : J + 1], time_series(t, J))
    ser = ser + ((Lam[1 : J + 1],) if with_lam else ())
    y, ys = taylor_derivatives(g, prim, [list(s) for s in ser], mode=mode)
    return jnp.stack([y] + ys)


@_config.jit
def _static_guess(model, q, qd, t):
    """Least-squares (lam, u) of [phi_q^T, -H] [lam; u] = -C (q'' = 0): the first guess."""
    A = jax.jacfwd(model.phi)(q, t).reshape(-1, q.shape[0])
    y = jnp.linalg.lstsq(jnp.concatenate([A.T, -model.H(q)], axis=1), -model.C(q, qd, t))[0]
    return y[: A.shape[0]], y[A.shape[0] :]


def _state_series(model, q, qd, t, U, K, mode):
    """q^(0..K+2), lam^(0..K) of the constrained motion (3.1) with the exact (unstabilised)
    acceleration-level constraints phi^(j+2) = 0 for inputs with derivatives U[0..K].  The j-th
    derivative of (3.1) and phi^(j+2) are affine in their top coefficients (q^(j+2), lam^(j)) with
    the hyper-matrix [[M, A^T], [A, 0]] of q, so each order costs one Taylor pass and one solve."""
    n = q.shape[0]
    A = jax.jacfwd(model.phi)(q, t).reshape(-1, n)
    m = A.shape[0]
    KKT = jnp.block([[model.M(q), A.T], [A, jnp.zeros((m, m), q.dtype)]])
    lu = jax.scipy.linalg.lu_factor(KKT)
    Q, Lam = [q, qd], []
    for j in range(K + 1):
        Qz, Lz = Q + [jnp.zeros_like(q)], Lam + [jnp.zeros((m,), q.dtype)]
        rhs = [_dyn_series(model, Qz, Lz, U, t, j, mode)[j]]
        if m:
            rhs.append(_phi_series(model, Qz, t, j + 2, mode)[j + 2])
        x = jax.scipy.linalg.lu_solve(lu, -jnp.concatenate(rhs))
        Q.append(x[:n])
        Lam.append(x[n:])
    return Q, Lam


# ------------------------------------------------------------------------------------------------
# Relative degree by autodiff


@_config.jit(static_argnames=("K", "mode"))
def _input_sensitivity(model, servo, q, qd, t, u0, K, mode):
    """d sigma^(j) / du0 (K+1, l, l) along the constrained motion, and its path magnitudes."""
    l = u0.shape[0]

    def states(u0):
        return jnp.stack(_state_series(model, q, qd, t, [u0] + [jnp.zeros_like(u0)] * (K - 2), K - 2, mode)[0])

    Qs, dQ = _value_and_jacfwd(states)(u0)  # (K+1, n), (K+1, n, l): one trace of the series
    dS = jax.jacfwd(lambda Qs: _sigma_series(servo, list(Qs), t, K, mode))(Qs)  # (K+1, l, K+1, n)
    D = jnp.einsum("jikn,knl->jil", dS, dQ)
    scale = jnp.einsum("jik,k->ji", jnp.linalg.norm(dS, axis=3), jnp.linalg.norm(dQ.reshape(K + 1, -1), axis=1))
    return D.reshape(K + 1, -1, l), scale


def _concrete(*xs):
    return all(not isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(xs))


def _prepare(q, qd, t):
    q = jnp.asarray(q)
    q = q if jnp.issubdtype(q.dtype, jnp.floating) else q.astype(float)
    return q, jnp.asarray(qd, q.dtype), jnp.asarray(t, q.dtype)


def _sensitivities(model, servo, q, qd, t, max_order, u, mode, *, per_input: bool = False):
    q, qd, t = _prepare(q, qd, t)
    if not _concrete(q, qd, t, u):
        raise ValueError("relative_degree / task_structure need concrete (not traced) q, qd, t")
    u0 = _static_guess(model, q, qd, t)[1] if u is None else jnp.asarray(u, q.dtype)
    # orders 2, 4, 6, ...: the low orders do not depend on the truncation, so stop at the first
    # truncation that shows every output its input (compile time grows quickly with the order)
    mo = int(max_order)
    for K in sorted({min(k, mo) for k in (*range(2, mo + 2, 2), mo)}):
        D, scale = (np.asarray(x) for x in _input_sensitivity(model, servo, q, qd, t, u0, K=K, mode=mode))
        if np.all((_input_appearance if per_input else _first_appearance)(D, scale) >= 0):
            break
        if not np.isfinite(D).any():  # the motion's series is not finite from its first solve (e.g. a
            break  # singular hyper-matrix); every higher order depends on it: none appears
    return D, scale


def _first_index(hit):
    """Per column of hit (K+1, k): the first row that is True, -1 for none."""
    return np.where(hit.any(axis=0), np.argmax(hit, axis=0), -1)


def _first_appearance(D, scale):
    """Per output i: the first order at which d sigma_i^(k) / du0 (all inputs) is nonzero."""
    mag = np.linalg.norm(D, axis=2)  # (K+1, l)
    return _first_index((mag > RELATIVE_DEGREE_RTOL * scale) & (scale > 0))


def _input_appearance(D, scale):
    """Per input j: the first order at which d sigma_i^(k) / du0_j is nonzero for some output i."""
    hit = (np.abs(D) > RELATIVE_DEGREE_RTOL * scale[:, :, None]) & (scale[:, :, None] > 0)
    return _first_index(np.any(hit, axis=1))


def relative_degree(model: Model, servo: ServoConstraint, q, qd, t=0.0, *, max_order: int = 8, u=None,
                    mode: str = "jet") -> np.ndarray:
    """Relative degree of each servo-constraint by autodiff (docs/theory.md, section 4D; (3.1)-(3.3)).

    For each sigma_i, the smallest j such that sigma_i^(j), computed along the constrained motion
    (q'' and lam from the hyper-matrix [[M, phi_q^T], [phi_q, 0]] with the exact, unstabilised
    acceleration-level constraints), depends on u^(0): the Taylor series of the motion comes from
    `_state_series` with u(s) = u0 + 0 s + ..., the dependence from `jax.jacfwd` in u0.  "Depends"
    means |d sigma_i^(j)/du0| > RELATIVE_DEGREE_RTOL (1e-9) x sum_k |d sigma_i^(j)/dq^(k)|
    |dq^(k)/du0| (chain-rule path magnitude: an exact cancellation leaves ~1e-16 of it, a
    physical coupling does not).  This is the first appearance per output, a property of the
    state: e.g. the trolley crane's load x_p has relative degree 4 with the cable vertical (the
    default start) but 2 with the cable inclined (then the decoupling matrix is singular; see
    `task_structure`).

    Arguments:
        model, servo: the `Model` (3.1)-(3.2) and the task (3.3); q, qd, t: a concrete state.
        max_order: highest derivative examined.
        u: the inputs at which the coupling is evaluated (default: the least-squares static
            inputs; the coupling can vanish at u = 0, e.g. a force acting through a tension).
        mode: "jet" or "jvp" (see `taylor_derivatives`).

    Returns:
        (l,) int array; -1 for an output that no input reaches up to max_order.
    """
    return _first_appearance(*_sensitivities(model, servo, q, qd, t, max_order, u, mode))


#: singular values of the equilibrated Jacobian below this x the largest span its null space.
NULL_RCOND = 1e-8
#: u^(0) is "not determined" (status SINGULAR) when the u^(0) block of an orthonormal basis of the
#: (scaled) null space with (q, q') fixed has a Frobenius norm above this.
DETERMINED_TOL = 1e-6
_STEP_RCOND = 1e-10  # truncation of the min-norm (pseudo-inverse) Gauss-Newton step
_XTOL = 1e-13


# ------------------------------------------------------------------------------------------------
# Minimum-norm Gauss-Newton with frozen equilibration, status, and implicit derivatives


class _Opts(NamedTuple):
    """Static solver options: tolerance, iteration bound, the columns of u^(0) and of (q, q')
    (None: the controller's array), and `lex`: minimum norm of the (q, q') block first."""

    tol: float
    max_iter: int
    u_cols: tuple
    state_cols: Optional[tuple]
    lex: bool = False


class _Solution(NamedTuple):
    z: Array
    status: Array
    iterations: Array
    residual: Array
    cond: Array
    undetermined: Array
    internal: Array


def _after(x, *done):
    """x, held back until `done` is computed: orders one batched LAPACK call after another.

    jaxlib 0.10's batched LAPACK kernels split a batch over XLA's CPU thread pool and wait for the
    parts on a thread of that same pool: when as many of them run at once as the pool has
    threads, none of the parts can start and the program never returns (seen as a hang of a
    `DerivativeArrayCTC` closed loop vmapped over 1024-4096 starts on two cores; bench/NOTES.md).  Two factorisations that no data orders (two SVDs of one Jacobian, the first
    guess's least squares and the state series' LU) are therefore ordered by this barrier;
    values unchanged."""
    return jax.lax.optimization_barrier((x, done))[0]


def _svd(Js):
    """Full SVD (U, s, Vt) of a scaled Jacobian (non-finite entries zeroed), the singular values
    padded with zeros to one per column."""
    Js = jnp.where(jnp.isfinite(Js), Js, 0.0)
    U, s, Vt = jnp.linalg.svd(Js, full_matrices=True)
    k = Js.shape[1]
    return U, jnp.concatenate([s, jnp.zeros(max(0, k - s.shape[0]), s.dtype)])[:k], Vt


def _cols(opts: _Opts, k: int):
    if opts.state_cols is None:
        return np.arange(0), np.arange(k)
    a, b = opts.state_cols
    return np.arange(a, b), np.concatenate([np.arange(0, a), np.arange(b, k)])


def _min_norm(Js, b, w, svd=None, scale=None):
    """x = Js^+ b + (I - Js^+ Js) w (SVD, truncated at _STEP_RCOND): the min-norm least-squares
    solution plus the part of w in the null space; and Q b -> the residual projector.  `svd`:
    `_svd(Js)` if already computed.  `scale`: truncate at _STEP_RCOND x max(s_max, scale) instead
    of _STEP_RCOND x s_max (for a projected matrix: its singular values are measured against the
    size of the matrix before projection, so a block that the projection annihilates, leaving
    round-off, has rank 0 and not the rank of its round-off)."""
    U, s, Vt = _svd(Js) if svd is None else svd
    mn = min(Js.shape)
    ref = s[0] if scale is None else jnp.maximum(s[0], scale)
    keep = s > _STEP_RCOND * jnp.maximum(ref, jnp.finfo(s.dtype).tiny)
    sinv = jnp.where(keep, 1.0 / jnp.where(keep, s, 1.0), 0.0)[:mn]
    x = Vt[:mn].T @ (sinv * (U.T @ b)[:mn]) + w - Vt.T @ jnp.where(keep, Vt @ w, 0.0)
    Uk = jnp.where(keep[:mn][None, :], U[:, :mn], 0.0)
    return x, lambda y: y - Uk @ (Uk.T @ y)


def _step(Js, b, w, opts: _Opts):
    """A solution dy of Js dy = b (least squares): with `lex`, the (q, q') block of minimum norm
    among all solutions and then the rest of minimum norm (the free directions of the STATE stay
    at the guess, whatever the guess of the other unknowns); else plain minimum norm.  The
    components of w along the free directions are added (w = 0 in the iterations; the tangent
    of the predictor in `_solve_jvp`).

    The first block's system Q Js_s xs = Q b (Q: the projector on the residuals that the other
    unknowns cannot reach) is truncated relative to the size of Js_s, not of Q Js_s: where the
    other unknowns reach every equation (the controller's array of a clean relative degree, whose
    input derivatives u^(1..r-2) then reach nothing new), Q Js_s and Q b are round-off, and the
    pseudo-inverse of round-off relative to itself gave an O(|b|) step of pure noise in the
    first block (DerivativeArrayCTC, issue 33: through the Taylor-shifted predictor it grew by
    x1.01-1.08 per sample until it swamped u^(0)).  Where Q Js_s is genuine (the inverse
    dynamics' state block, reached by sigma^(0..1) and phi^(0..1) only) nothing changes."""
    if not opts.lex or opts.state_cols is None:
        return _min_norm(Js, b, w)[0]
    si, ri = _cols(opts, Js.shape[1])
    Jr = Js[:, ri]
    svd_r = _svd(Jr)  # once for both solves with Jr: the second SVD (of Q Js_s) follows it
    _, Q = _min_norm(Jr, b, jnp.zeros(ri.shape[0], b.dtype), svd_r)
    Jss = Js[:, si]
    xs = _min_norm(Q(Jss), Q(b), w[si], scale=jnp.sqrt(jnp.sum(Jss * Jss)))[0]
    xr = _min_norm(Jr, b - Js[:, si] @ xs, w[ri], svd_r)[0]
    return jnp.concatenate([xs, xr])[np.argsort(np.concatenate([si, ri]))]  # a gather: transposable


def _null_mask(s):
    return s <= NULL_RCOND * jnp.maximum(s[0], jnp.finfo(s.dtype).tiny)


def _diagnostics(Js, opts: _Opts):
    """(cond, undetermined, internal) of a scaled Jacobian Js: the condition number over its
    numerical rank; the Frobenius norm of the u^(0) block of an orthonormal basis of the null
    space with (q, q') fixed (0 when u^(0) is determined by (q, q')); and the dimension of the
    null space's projection on (q, q') (free directions of the state = null(Js) - null(Js
    without the (q, q') columns))."""
    _, s, Vt = _svd(Js)
    null = _null_mask(s)
    cond = s[0] / jnp.min(jnp.where(null, jnp.inf, s))
    si, ri = _cols(opts, Js.shape[1])
    if si.shape[0]:
        _, sr, Vr = _svd(_after(Js[:, ri], s))
        null_r = _null_mask(sr)
    else:
        Vr, null_r = Vt, null
    u_idx = np.searchsorted(ri, np.arange(*opts.u_cols))
    und = jnp.sqrt(jnp.sum(jnp.where(null_r[:, None], Vr[:, u_idx] ** 2, 0.0)))
    return cond, und, jnp.sum(null) - jnp.sum(null_r)


def _solve_impl(F, args, z0, opts: _Opts):
    """Min-norm Gauss-Newton (`_step`).  One residual-and-Jacobian evaluation per loop pass
    (traced once): evaluate at z, freeze the equilibration at the first pass, stop when the
    scaled residual is <= tol and the last step reached round-off (tiny, or no longer
    shrinking), else step."""
    fj = _value_and_jacfwd(lambda z: F(z, args))
    p = jax.eval_shape(lambda z: F(z, args), z0).shape[0]
    k, dt = z0.shape[0], z0.dtype

    def body(st):
        z, r, c, it, _, prev, prev2, _, _ = st
        Fz, J = fj(z)
        J = jnp.where(jnp.isfinite(J), J, 0.0)
        r0, c0 = equilibrate(J)
        r, c = jnp.where(it == 0, r0, r), jnp.where(it == 0, c0, c)
        Js = r[:, None] * J * c[None, :]
        res = jnp.max(jnp.abs(r * Fz))
        bad = ~(jnp.all(jnp.isfinite(z)) & jnp.all(jnp.isfinite(Fz)))
        polished = (prev <= _XTOL * (1.0 + jnp.max(jnp.abs(z / c)))) | (prev > 0.5 * prev2)
        done = bad | ((res <= opts.tol) & polished) | (it >= opts.max_iter)
        # the step of the final pass is not taken: a real branch skips its factorisations for an
        # unbatched solve (under vmap both branches run, as a select)
        dy = jax.lax.cond(done, lambda: jnp.zeros_like(z), lambda: _step(Js, -r * Fz, jnp.zeros_like(z), opts))
        step = jnp.max(jnp.abs(dy))
        return (jnp.where(done, z, z + c * dy), r, c, it + jnp.where(done, 0, 1), done, jnp.where(done, prev, step),
                jnp.where(done, prev2, prev), Fz, Js)

    inf = jnp.asarray(jnp.inf, dt)
    init = (z0, jnp.ones(p, dt), jnp.ones(k, dt), jnp.asarray(0), jnp.asarray(False), inf, inf, jnp.zeros(p, dt),
            jnp.zeros((p, k), dt))
    init = entangle(init, z0)  # batched as the iterations will be (z0 is, in a batch): vmap traces the body once
    z, r, c, it, _, _, _, Fz, Js = jax.lax.while_loop(lambda st: ~st[4], body, init)
    resid = jnp.max(jnp.abs(r * Fz))
    # diagnostics on the Jacobian at the solution re-equilibrated there (the frozen scales come
    # from the predictor, whose free coefficients may be poor; the null-space tests and the
    # condition number are properties of the solution)
    J = Js / (r[:, None] * c[None, :])
    r2, c2 = equilibrate(J)
    cond, und, internal = _diagnostics(r2[:, None] * J * c2[None, :], opts)
    finite = jnp.all(jnp.isfinite(z)) & jnp.all(jnp.isfinite(Fz))
    status = jnp.where(
        ~finite,
        Status.NONFINITE,
        jnp.where(und > DETERMINED_TOL, Status.SINGULAR, jnp.where(resid <= opts.tol, Status.SUCCESS, Status.NOT_CONVERGED)),
    )
    info = jnp.stack([status.astype(dt), it.astype(dt), resid, cond, und, internal.astype(dt)])
    return z, info, r, c, Js


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 3))
def _solve_cj(F, args, z0, opts):
    return _solve_impl(F, args, z0, opts)


@_solve_cj.defjvp
def _solve_jvp(F, opts, primals, tangents):
    """Implicit tangent at the root z: dz = c dy, dy = `_step`(Js, -r dF, dz0 / c), Js the
    equilibrated Jacobian at z (returned by the solve, scales r, c), dF the tangent of F in the
    arguments (one JVP):
    the (lexicographic) min-norm solution of the linearised equations plus the predictor's
    tangent along the free directions (they are held at their predicted values; for a flat task
    they do not reach u^(0)).  Linear in (dargs, dz0), so reverse mode transposes it."""
    args, z0 = primals
    dargs, dz0 = tangents
    out = _solve_cj(F, args, z0, opts)
    z, r, c, Js = out[0], out[2], out[3], out[4]  # Js: the equilibrated Jacobian at z
    dF = jax.jvp(lambda a: F(z, a), (args,), (dargs,))[1]
    dz = c * _step(Js, -r * dF, dz0 / c, opts)
    return out, (dz,) + jax.tree_util.tree_map(jnp.zeros_like, out[1:])


def _solve(F, args, z0, opts: _Opts) -> _Solution:
    z, info = _solve_cj(F, args, z0, opts)[:2]
    info = jax.lax.stop_gradient(info)
    return _Solution(z, info[0].astype(jnp.int32), info[1].astype(jnp.int32), info[2], info[3], info[4],
                     info[5].astype(jnp.int32))
