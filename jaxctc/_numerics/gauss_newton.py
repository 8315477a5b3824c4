"""Minimum-norm Gauss-Newton on the equilibrated derivative array (docs/theory.md, section 4D):
the solver of the derivative-array methods and `task_structure`, with its rank and conditioning
diagnostics and its implicit derivatives."""

from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .loops import entangle
from .newton import equilibrate, _value_and_jacfwd
from .._status import Status

Array = jax.Array


#: singular values of the equilibrated Jacobian below this x the largest span its null space.
NULL_RCOND = 1e-8
#: u^(0) is "not determined" (status SINGULAR) when the u^(0) block of an orthonormal basis of the
#: (scaled) null space with (q, q') fixed has a Frobenius norm above this.
DETERMINED_TOL = 1e-6
_STEP_RCOND = 1e-10  # truncation of the min-norm (pseudo-inverse) Gauss-Newton step
_XTOL = 1e-13
#: round-off allowance of a scaled residual, in units of eps x the size of its row's terms
#: (|r J| |z|): the floor that the evaluation of the array allows (`_within`)
_FLOOR_ULPS = 4.0


def _within(a, Js, z, c, tol):
    """Is every scaled residual |r F|_i (a) within tol + _FLOOR_ULPS eps (|Js| |z / c|)_i?

    The second term is the round-off floor of the row: the equilibration makes the Jacobian's
    entries O(1), not the unknowns, and the high Taylor coefficients of an array of large relative
    degree are large (three_cars, r = 6: |z / c| ~ 2e6-4e7), so a row summing terms of that size
    cannot be evaluated more exactly than a few eps x their size (measured: 0.35-0.92 x eps x
    the terms, 1.7e-10-3.5e-10 > tol = 1e-10, on every sample that stalled; issue 33).  A row
    whose terms are small still has to reach tol; a residual stalled far above its floor (an
    inconsistent array, a diverging iteration) still fails."""
    floor = _FLOOR_ULPS * jnp.finfo(a.dtype).eps * (jnp.abs(Js) @ jnp.abs(z / c))
    return jnp.all(a <= tol + floor)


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


# ------------------------------------------------------------------------------------------------
# A square array without SVDs: LU, a rigorous condition bound, and the SVDs only where needed


#: the fast path is used when ||Js||_F ||Jr^-1||_F (Jr: the columns other than the lexicographic
#: first block, square) is at most this.  It bounds s_max(Js) / s_p(Js) and s_max(Jr) / s_min(Jr)
#: from above, so every one of the p singular values is > 1e-6 s_max, far above both truncations
#: (_STEP_RCOND, NULL_RCOND): the truncated pseudo-inverse of Jr is Jr^-1, the projector Q of
#: `_step` is 0 (the first block's step is 0, as the SVDs decide), and the null spaces are
#: exactly the padding: what the SVDs would conclude, up to round-off in the values
_FAST_BOUND = 1e6


def _fast_cols(Js, opts: _Opts):
    """(si, ri) as slices when the fast path applies, else None: Jr = Js[:, ri] square and one
    contiguous block (slices: no index constants, which the batching of `_fast_or_exact` could not
    take), and the step either plain minimum norm without a first block (the controller of
    relative degree 2 in every output) or lexicographic (the controller's u^(1..r-2) first)."""
    p, k = Js.shape
    if opts.state_cols is None:
        si, ri = slice(0, 0), slice(0, k)
    elif not opts.lex:
        return None
    else:
        a, b = opts.state_cols
        if a != 0 and b != k:
            return None
        si, ri = slice(a, b), (slice(b, k) if a == 0 else slice(0, a))
    return (si, ri) if len(range(k)[ri]) == p else None


def _lu_fast(Js, b, ri):
    """(Jr^-1 b, ||Js||_F ||Jr^-1||_F, ok) with Jr = Js[:, ri] (non-finite entries zeroed) by one
    LU (getrf: a batch is one LAPACK call, 1.2 us per 11 x 11 matrix against 17.5 us for gesdd)
    and triangular solves with [b, I]; ok: the bound finite and <= _FAST_BOUND."""
    Js = jnp.where(jnp.isfinite(Js), Js, 0.0)
    k = Js.shape[0]
    X = jax.scipy.linalg.lu_solve(jax.scipy.linalg.lu_factor(Js[:, ri]),
                                  jnp.concatenate([b[:, None], jnp.eye(k, dtype=Js.dtype)], axis=1))
    bound = jnp.sqrt(jnp.sum(Js * Js)) * jnp.sqrt(jnp.sum(X[:, 1:] * X[:, 1:]))
    return X[:, 0], bound, jnp.isfinite(bound) & (bound <= _FAST_BOUND) & jnp.all(jnp.isfinite(X))


def _fast_or_exact(fast, exact, skip, *xs):
    """fast(*xs) -> (out, ok) where every member of a batch is ok, else exact(*xs) (the same
    values up to round-off where ok; docs/theory.md, section 4D); zeros where `skip` (a bool).
    Unbatched: real branches.  Under `jax.vmap` (custom_vmap): nothing where every member skips,
    else the fast path for the whole batch, and the exact one for the whole batch in a real branch
    when any member needs it, so a batch that never needs the SVDs runs none (a per-member select
    would run both).  fast and exact close over no traced values and no array constants."""

    def zeros(xs):
        return jax.tree_util.tree_map(jnp.zeros_like, jax.eval_shape(lambda: fast(*xs)[0]))

    @jax.custom_batching.custom_vmap
    def f(skip, *xs):
        def run():
            out, ok = fast(*xs)
            return jax.lax.cond(ok, lambda: out, lambda: exact(*xs))

        return jax.lax.cond(skip, lambda: zeros(xs), run)

    @f.def_vmap
    def rule(axis_size, in_batched, skip, *xs):
        xs = [x if bt else jnp.broadcast_to(x, (axis_size,) + x.shape) for x, bt in zip(xs, in_batched[1:])]
        skip = skip if in_batched[0] else jnp.broadcast_to(skip, (axis_size,))

        def run():
            out, ok = jax.vmap(fast)(*xs)
            res = jax.lax.cond(jnp.all(ok | skip), lambda: out, lambda: jax.vmap(exact)(*xs))
            return jax.tree_util.tree_map(lambda r: jnp.where(skip.reshape((-1,) + (1,) * (r.ndim - 1)), 0, r), res)

        # a batch of one: no branch around the step (measured: the branch cost 10 us per sample
        # at B = 1 under vmap, more than the LU it skips)
        res = jax.lax.cond(jnp.all(skip), lambda: jax.vmap(zeros)(xs), run) if axis_size > 1 else run()
        return res, jax.tree_util.tree_map(lambda _: True, res)

    return f(skip, *xs)


def _loop_step(done, Js, b, opts: _Opts):
    """The Gauss-Newton step of `_solve_impl`, `_step`(Js, b, 0, opts) (zeros where `done`: the
    final pass takes none), by LU where Js[:, ri] is square and well conditioned (`_fast_cols`,
    `_lu_fast`): then the step is Jr^-1 b in ri and 0 in the first block (docs/theory.md, section
    4D)."""
    def exact(Js, b):
        return _step(Js, b, jnp.zeros(Js.shape[1], b.dtype), opts)

    cols = _fast_cols(Js, opts)
    if cols is None:
        return jax.lax.cond(done, lambda: jnp.zeros_like(b, shape=(Js.shape[1],)), lambda: exact(Js, b))
    si, ri = cols
    nsi = len(range(Js.shape[1])[si])

    def fast(Js, b):
        xr, _, ok = _lu_fast(Js, b, ri)
        zs = jnp.zeros(nsi, b.dtype)
        return (jnp.concatenate([zs, xr]) if ri.start else jnp.concatenate([xr, zs])), ok

    return _fast_or_exact(fast, exact, done, Js, b)


def _final_diagnostics(Js, opts: _Opts):
    """`_diagnostics`(Js, opts), without SVDs where Js[:, ri] is square and well conditioned: u^(0)
    is then determined (undetermined 0), the free directions are the first block's columns
    (internal = their number, 0 without one) and cond is the bound ||Js||_F ||Jr^-1||_F (above
    the condition number by at most a factor sqrt(p); the controller does not report it)."""
    cols = _fast_cols(Js, opts)
    if cols is None:
        return _diagnostics(Js, opts)
    si, ri = cols
    dt, nsi = Js.dtype, len(range(Js.shape[1])[si])

    def fast(Js):
        _, bound, ok = _lu_fast(Js, jnp.zeros(Js.shape[0], dt), ri)
        return (bound, jnp.zeros((), dt), jnp.full((), nsi, jnp.int32)), ok

    def exact(Js):
        cond, und, internal = _diagnostics(Js, opts)
        return cond, und, internal.astype(jnp.int32)

    return _fast_or_exact(fast, exact, jnp.zeros((), bool), Js)


def _solve_impl(F, args, z0, opts: _Opts):
    """Min-norm Gauss-Newton (`_step`).  One residual-and-Jacobian evaluation per loop pass
    (traced once): evaluate at z, freeze the equilibration at the first pass, stop when the
    scaled residual is <= tol and the last step reached round-off (tiny, or no longer
    shrinking), or when it is <= tol and the next step is predicted below round-off (the last
    step x the residual's reduction) or the residual is at its round-off floor (no polishing pass:
    1 iteration per sample for the crane's controller, 2 before), or when the residual is within
    its round-off floor (`_within`) and the last step no longer halved it (a residual at the floor
    of the arithmetic: further steps only reshuffle its round-off), else step.  The step and the
    diagnostics avoid SVDs where the array allows (`_loop_step`, `_final_diagnostics`).  SUCCESS:
    the final residual within tol or that floor."""
    fj = _value_and_jacfwd(lambda z: F(z, args))
    p = jax.eval_shape(lambda z: F(z, args), z0).shape[0]
    k, dt = z0.shape[0], z0.dtype

    def body(st):
        z, r, c, it, _, prev, prev2, _, _, res_prev = st
        Fz, J = fj(z)
        J = jnp.where(jnp.isfinite(J), J, 0.0)
        r0, c0 = equilibrate(J)
        r, c = jnp.where(it == 0, r0, r), jnp.where(it == 0, c0, c)
        Js = r[:, None] * J * c[None, :]
        res = jnp.max(jnp.abs(r * Fz))
        bad = ~(jnp.all(jnp.isfinite(z)) & jnp.all(jnp.isfinite(Fz)))
        polished = (prev <= _XTOL * (1.0 + jnp.max(jnp.abs(z / c)))) | (prev > 0.5 * prev2)
        # above tol (below it the test above decides, as before): at the floor and no longer halving
        stalled = (res > opts.tol) & (res > 0.5 * res_prev) & _within(jnp.abs(r * Fz), Js, z, c, opts.tol)
        # within tol and the next step predicted below round-off (the last step x the residual's
        # reduction: the controller's affine array of relative degree 2 after one step), or the
        # residual at the round-off floor of its rows (an exact predictor): the polishing pass saved
        ahead = prev * res / jnp.where(res_prev > 0, res_prev, 1.0) <= _XTOL * (1.0 + jnp.max(jnp.abs(z / c)))
        early = (res <= opts.tol) & (ahead | _within(jnp.abs(r * Fz), Js, z, c, 0.0))
        done = bad | ((res <= opts.tol) & polished) | early | stalled | (it >= opts.max_iter)
        # the step of the final pass is not taken: a real branch skips its factorisations for an
        # unbatched solve, and on the fast path (`_fast_or_exact`) for a batch whose members are all done
        dy = _loop_step(done, Js, -r * Fz, opts)
        step = jnp.max(jnp.abs(dy))
        return (jnp.where(done, z, z + c * dy), r, c, it + jnp.where(done, 0, 1), done, jnp.where(done, prev, step),
                jnp.where(done, prev2, prev), Fz, Js, res)

    inf = jnp.asarray(jnp.inf, dt)
    init = (z0, jnp.ones(p, dt), jnp.ones(k, dt), jnp.asarray(0), jnp.asarray(False), inf, inf, jnp.zeros(p, dt),
            jnp.zeros((p, k), dt), inf)
    init = entangle(init, z0)  # batched as the iterations will be (z0 is, in a batch): vmap traces the body once
    z, r, c, it, _, _, _, Fz, Js, _ = jax.lax.while_loop(lambda st: ~st[4], body, init)
    resid = jnp.max(jnp.abs(r * Fz))
    converged = (resid <= opts.tol) | _within(jnp.abs(r * Fz), Js, z, c, opts.tol)
    # diagnostics on the Jacobian at the solution re-equilibrated there (the frozen scales come
    # from the predictor, whose free coefficients may be poor; the null-space tests and the
    # condition number are properties of the solution)
    J = Js / (r[:, None] * c[None, :])
    r2, c2 = equilibrate(J)
    cond, und, internal = _final_diagnostics(r2[:, None] * J * c2[None, :], opts)
    finite = jnp.all(jnp.isfinite(z)) & jnp.all(jnp.isfinite(Fz))
    status = jnp.where(
        ~finite,
        Status.NONFINITE,
        jnp.where(und > DETERMINED_TOL, Status.SINGULAR, jnp.where(converged, Status.SUCCESS, Status.NOT_CONVERGED)),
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
