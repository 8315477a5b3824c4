"""Unrolled linear algebra for tiny fixed-size matrices (docs/theory.md, section 6, private).

On CPU a batch (under `jax.vmap`) of tiny LAPACK calls (getrf/gesdd on 4 x 4) costs microseconds
per member; written entry by entry with jnp ops the same arithmetic becomes a few elementwise
loops over the batch that XLA fuses and vectorises.  Sizes are static (Python loops unroll).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero

__all__ = ["matmul", "schur_solve", "solve_pivots", "pivots_singular", "singular_values", "norm2", "UNROLL_MAX"]

#: Largest size for which the unrolled routines are used (code size grows like k^3).
UNROLL_MAX = 8


def matmul(A: jax.Array, B: jax.Array, unroll: bool = True) -> jax.Array:
    """A @ B for tiny matrices, with a tangent rule that suits both differentiation modes.

    A: (r, c); B: (c,) or (c, k).
    unroll=True: the sum over j of the outer products A[:, j] B[j, :] (c elementwise terms).  Under
    `jax.vmap` a batched `@` of tiny matrices becomes a batched dot (or, with one operand
    unbatched, a GEMM with transposes around it), each a separate kernel that materialises its
    operands; the unrolled form is elementwise over the batch, so XLA fuses it with the producers
    and consumers (the plant's RK4 stages; bench/NOTES.md).
    unroll=False: XLA's dot (the controller, whose products with the unbatched M^-1 are GEMMs;
    unrolled they are slower).

    Differentiation (custom JVP, the same for both): the tangent dA @ B + A @ dB is written as
    broadcast products summed over the contraction, so that reverse mode transposes them into
    broadcasts and sums instead of slices (each slice's transpose would scatter into a zero
    matrix), and a vmapped tangent (jax.jacfwd) adds no batched dots (faster forward-mode
    gradients of the controller's products).  Symbolic-zero tangents (a constant M^-1) are skipped.
    Exact zero sizes give zeros."""
    return _matmul(A, B, bool(unroll))


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _matmul(A, B, unroll=True):
    if not unroll:
        return A @ B
    vec = B.ndim == 1
    Bm = B[:, None] if vec else B
    (r, c), k = A.shape, Bm.shape[1]
    if r == 0 or c == 0 or k == 0:
        out = jnp.zeros((r, k), jnp.result_type(A, B))
    else:
        # sum over j of the outer products A[:, j] B[j, :]: c elementwise terms (few traced ops)
        out = A[:, 0:1] * Bm[0:1, :]
        for j in range(1, c):
            out = out + A[:, j : j + 1] * Bm[j : j + 1, :]
    return out[:, 0] if vec else out


def _live(tangents):
    """Tangents with symbolic zeros as None: a constant operand (the unbatched M^-1 of the plant)
    then adds no work; XLA would not remove a product with instantiated zeros (0 * x is not 0 for
    x = inf / NaN)."""
    return tuple(None if isinstance(t, SymbolicZero) else t for t in tangents)


def _sum(terms, like):
    """Sum of the terms that are not None; zeros like `like` if there are none."""
    terms = [t for t in terms if t is not None]
    return sum(terms[1:], terms[0]) if terms else jnp.zeros_like(like)


def _matmul_jvp(unroll, primals, tangents):
    A, B = primals
    dA, dB = _live(tangents)
    out = _matmul(A, B, unroll)
    return out, _sum([None if dA is None else _matmul_sum(dA, B), None if dB is None else _matmul_sum(A, dB)], out)


_matmul.defjvp(_matmul_jvp, symbolic_zeros=True)


def _matmul_sum(A, B):
    """A @ B as one broadcast product and sum over the contraction (linear in each argument;
    transposes into broadcasts and sums, batches over extra axes without batched dots)."""
    if B.ndim == 1:
        return jnp.sum(A * B[None, :], axis=1)
    return jnp.sum(A[:, :, None] * B[None, :, :], axis=1)


def schur_solve(Minv: jax.Array, A: jax.Array, f: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(q'', lam) of M q'' + A^T lam = f, A q'' = b by the Schur complement of M (3.32):

        P = A M^-1 A^T,  lam = P^-1 (A M^-1 f - b),  q'' = M^-1 (f - A^T lam).

    Minv: (n, n) = M^-1; A: (m, n), m <= UNROLL_MAX; f: (n,); b: (m,).  Products by `matmul`, the
    m x m solve by the unrolled LU.

    Differentiation (custom JVP, implicit): the tangent solves the same system,
    M dq'' + A^T dlam = df - dA^T lam - dM q'',  A dq'' = db - dA q'', reusing the LU of P:

        r = M^-1 (df - dA^T lam) + dMinv (f - A^T lam),  dlam = P^-1 (A r + dA q'' - db),
        dq'' = r - M^-1 A^T dlam,

    about half the products of differentiating the explicit formula term by term.  Symbolic-zero tangents (a constant M^-1) are skipped; the
    tangent map is linear in (dMinv, dA, df, db), so reverse mode transposes it."""
    return _schur(Minv, A, f, b)


def _schur_parts(Minv, A, f, b):
    Minv_f = _matmul(Minv, f)
    Minv_At = _matmul(Minv, A.T)
    lu = _lu_factor(_matmul(A, Minv_At))
    lam = _lu_apply(lu, _matmul(A, Minv_f) - b)
    return Minv_f - _matmul(Minv_At, lam), lam, Minv_At, lu


@jax.custom_jvp
def _schur(Minv, A, f, b):
    return _schur_parts(Minv, A, f, b)[:2]


def _schur_jvp(primals, tangents):
    Minv, A, f, b = primals
    dMinv, dA, df, db = _live(tangents)
    qdd, lam, Minv_At, lu = _schur_parts(Minv, A, f, b)
    g = None if df is None and dA is None else _sum([df, None if dA is None else -_matmul_sum(dA.T, lam)], f)
    r = _sum([None if g is None else _matmul_sum(Minv, g),
              None if dMinv is None else _matmul_sum(dMinv, f - _matmul(A.T, lam))], qdd)
    rhs = _sum([_matmul_sum(A, r), None if dA is None else _matmul_sum(dA, qdd), None if db is None else -db], b)
    dlam = _lu_apply(lu, rhs)
    return (qdd, lam), (r - _matmul_sum(Minv_At, dlam), dlam)


_schur.defjvp(_schur_jvp, symbolic_zeros=True)


def solve_pivots(A: jax.Array, b: jax.Array) -> tuple[jax.Array, list]:
    """x = A^-1 b by Gaussian elimination with partial pivoting (first largest |pivot|, as LAPACK;
    A: (k, k); b: (k,) or (k, r)), and the pivots: the list of the k diagonal entries U_jj of the LU
    factors (P A = L U).  Row pivoting compares entries within one column, so scaling column j
    of A by 1/d_j scales U_jj by 1/d_j and changes nothing else: the pivots of a column-scaled
    matrix are U_jj / d_j (used for the cheap singularity tests of `pivots_singular`).

    Differentiation (`_solve_pivots_jvp`): x is differentiated as x = A^-1 b, not through the
    unrolled elimination; the pivots only feed status tests and get zero derivatives."""
    return _solve_pivots(A, b)


@jax.custom_jvp
def _solve_pivots(A, b):
    lu = _lu_factor(A)
    return _lu_apply(lu, b), list(lu[0][i][i] for i in range(A.shape[0]))


@_solve_pivots.defjvp
def _solve_pivots_jvp(primals, tangents):
    """JVP of x = A^-1 b: dx = A^-1 (db - dA x), with the LU factors of the primal solve.  The
    tangent map is linear in (dA, db) through `_lu_apply` (selects with fixed predicates, products
    with fixed multipliers), so reverse mode transposes it into one solve with A^T (grad_b =
    A^-T g, grad_A = -grad_b x^T) instead of differentiating the pivot search and elimination.
    The pivots are status quantities (stop_gradient semantics: zero tangents)."""
    A, b = primals
    dA, db = tangents
    lu = _lu_factor(A)
    x = _lu_apply(lu, b)
    piv = list(lu[0][i][i] for i in range(A.shape[0]))
    dx = _lu_apply(lu, db - dA @ x)
    return (x, piv), (dx, [jnp.zeros_like(p) for p in piv])


def _lu_factor(A):
    """Unrolled LU with partial pivoting (first largest |pivot|, as LAPACK getrf): returns
    (U rows as lists of scalars, per stage j the pivot offset p_j (row j + p_j swapped with row
    j), per stage the multipliers L_ij of rows i > j).  Each stage is materialised with an
    `optimization_barrier`: without it XLA fuses every later entry's whole dependency chain into
    its consumers and recomputes it (measured 2.5x slower)."""
    k = A.shape[0]
    rows = [[A[i, j] for j in range(k)] for i in range(k)]
    perm, mult = [], []
    for j in range(k):
        # pivot search among rows j..k-1 (first maximum, like idamax)
        best = jnp.abs(rows[j][j])
        p = jnp.zeros((), jnp.int32)
        for i in range(j + 1, k):
            a = jnp.abs(rows[i][j])
            take = a > best
            best = jax.lax.select(take, a, best)  # (scalars: lax.select, not jnp.where's jitted wrapper)
            p = jax.lax.select(take, jnp.int32(i - j), p)
        if j + 1 < k:
            rows = _swap_rows(rows, j, p)
        inv = 1.0 / rows[j][j]
        fs = []
        for i in range(j + 1, k):
            f = rows[i][j] * inv
            fs.append(f)
            rows[i] = [rows[i][c] if c <= j else rows[i][c] - f * rows[j][c] for c in range(k)]
        perm.append(p)
        mult.append(fs)
        rows, mult[-1] = jax.lax.optimization_barrier((rows, fs))
    return rows, perm, mult


def _swap_rows(rows, j, p):
    """Swap row j with row j + p (p a traced offset >= 0) in a list of rows of scalars."""
    k, w = len(rows), len(rows[0])
    piv = list(rows[j])
    for i in range(j + 1, k):
        sel = p == (i - j)
        piv = [jax.lax.select(sel, rows[i][c], piv[c]) for c in range(w)]
    out = list(rows)
    for i in range(j + 1, k):
        sel = p == (i - j)
        out[i] = [jax.lax.select(sel, rows[j][c], rows[i][c]) for c in range(w)]
    out[j] = piv
    return out


def _lu_apply(lu, b):
    """x = A^-1 b from the factors of `_lu_factor` (row swaps and eliminations applied to b in
    the order of the factorisation, then back substitution with U): the same operations on b as
    a joint elimination of [A, b], and linear in b.  b: (k,) or (k, r)."""
    U, perm, mult = lu
    k = len(U)
    vec = b.ndim == 1
    bb = b[:, None] if vec else b
    r = bb.shape[1]
    rows = [_unstack(row) for row in _unstack(bb)]
    for j in range(k):
        if j + 1 < k:
            rows = _swap_rows(rows, j, perm[j])
        for i in range(j + 1, k):
            f = mult[j][i - j - 1]
            rows[i] = [rows[i][c] - f * rows[j][c] for c in range(r)]
    x = [[None] * r for _ in range(k)]
    for i in reversed(range(k)):
        for c in range(r):
            s = rows[i][c]
            for jj in range(i + 1, k):
                s = s - U[i][jj] * x[jj][c]
            x[i][c] = s / U[i][i]
    X = jnp.stack([jnp.stack(xi) for xi in x])
    return X[:, 0] if vec else X


def _unstack(x):
    """The entries of x along its first axis, as a list (one split, then reshapes): reverse mode
    transposes it into one concatenate, where indexing x[i] would scatter every entry into zeros."""
    return [p.reshape(p.shape[1:]) for p in jnp.split(x, x.shape[0])]


def pivots_singular(pivots: list, rtol, atol=0.0) -> jax.Array:
    """Numerical singularity from LU pivots: min |U_jj| <= rtol * max |U_jj|, or <= atol, or any
    pivot not finite.  The pivot ratio estimates the reciprocal condition number (exactly
    singular -> a zero pivot; for tiny matrices usually within a small factor, though partial
    pivoting can overestimate it in contrived cases), so this decides like a singular-value test
    away from the threshold, at the cost of a few comparisons."""
    a = [jnp.abs(p) for p in pivots]
    lo, hi = a[0], a[0]
    for x in a[1:]:
        lo, hi = jnp.minimum(lo, x), jnp.maximum(hi, x)
    finite = jnp.isfinite(a[0])  # per pivot: min/max and compares need not propagate NaN
    for x in a[1:]:
        finite = finite & jnp.isfinite(x)
    ok = finite & (lo > rtol * hi) & (lo > atol)
    return ~ok


def singular_values(G: jax.Array, sweeps: int = 6) -> list:
    """Singular values of G (p, l) by one-sided (Hestenes) Jacobi with a fixed number of cyclic
    sweeps (quadratic convergence: 6 sweeps reach round-off for l <= 8 in practice), as a list of
    l scalars in no particular order.  High relative accuracy, also for tiny singular values."""
    p, l = G.shape
    cols = [[G[i, j] for i in range(p)] for j in range(l)]
    dt = G.dtype
    eps = jnp.finfo(dt).eps
    for _ in range(sweeps if l > 1 else 0):
        for a in range(l - 1):
            for b in range(a + 1, l):
                ca, cb = cols[a], cols[b]
                alpha = sum(x * x for x in ca)
                beta = sum(x * x for x in cb)
                gamma = sum(x * y for x, y in zip(ca, cb))
                skip = ~(jnp.abs(gamma) > eps * jnp.sqrt(alpha * beta))
                g_safe = jnp.where(skip, 1.0, gamma)
                zeta = (beta - alpha) / (2.0 * g_safe)
                t = jnp.sign(zeta) / (jnp.abs(zeta) + jnp.sqrt(1.0 + zeta * zeta))
                t = jnp.where(zeta == 0, 1.0, t)
                c = 1.0 / jnp.sqrt(1.0 + t * t)
                s = c * t
                c = jnp.where(skip, 1.0, c)
                s = jnp.where(skip, 0.0, s)
                cols[a] = [c * x - s * y for x, y in zip(ca, cb)]
                cols[b] = [s * x + c * y for x, y in zip(ca, cb)]
                cols = jax.lax.optimization_barrier(cols)
    return [jnp.sqrt(sum(x * x for x in col)) for col in cols]


def norm2(A: jax.Array) -> jax.Array:
    """Spectral norm (largest singular value) of a small matrix."""
    Mt = A.T if A.shape[0] > A.shape[1] else A
    # columns of Mt.T... use the orientation with fewer columns for fewer rotations
    G = Mt.T  # (max(p,q), min(p,q))
    sv = singular_values(G)
    out = sv[0]
    for s in sv[1:]:
        out = jnp.maximum(out, s)
    return out
