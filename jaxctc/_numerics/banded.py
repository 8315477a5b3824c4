"""Block-tridiagonal linear algebra for the boundary-value problems of stable inversion
(docs/theory.md, section "Stable inversion").

A system of N block rows of size p, row j touching the unknown blocks j - 1, j, j + 1,

    L_j w_{j-1} + D_j w_j + U_j w_{j+1} = b_j,

is never formed as a dense (N p)^2 matrix.  Its blocks come from a linear map (the Jacobian-vector
product of the residual) by three colours of probes: the columns i of every block k with
k mod 3 = c are perturbed at once (`blocks_from_linear`), so 3 p products give every block.  It is
solved by block QR elimination along the grid (`factor`, `solve`): at block column j the p rows
carried from the previous step and the p rows of block row j + 1 (a 2p x 3p slab) are triangularised
by a Householder QR of their first p columns; the p leading rows are a row of the block upper
triangular factor (bandwidth 3 blocks), the other p rows are carried on.  Orthogonal elimination
needs no pivoting across blocks and is backward stable (the diagonal blocks need not be
invertible), and everything is a `lax.scan`: jit-, vmap- and differentiation-friendly.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

__all__ = ["BlockTridiagonal", "Factors", "blocks_from_linear", "factor", "matvec", "solve"]

Array = jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BlockTridiagonal:
    """The blocks (each (N, p, p)): row j is L[j] w_{j-1} + D[j] w_j + U[j] w_{j+1}
    (L[0] and U[N-1] are ignored)."""

    L: Array
    D: Array
    U: Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Factors:
    """The block QR factors of `factor`: Q (N-1, 2p, 2p), the rows of the block upper triangular
    factor R0 (N, p, p) (upper triangular), R1, R2 (N, p, p) (on w_{j+1}, w_{j+2}), and the pivot
    ratio min |diag R0| / max |diag R0|."""

    Q: Array
    Q_last: Array
    R0: Array
    R1: Array
    R2: Array
    rcond: Array


def blocks_from_linear(g, N: int, p: int, dtype) -> BlockTridiagonal:
    """The blocks of the block-tridiagonal linear map g: R^(N p) -> R^(N p) (row block j depending
    on the unknown blocks j-1, j, j+1) from 3 p products (three colours of probes)."""
    k = jnp.arange(N)
    eye = jnp.eye(p, dtype=dtype)
    # probe (c, i): e_i in every block k with k mod 3 = c
    probes = ((k[None, :] % 3) == jnp.arange(3)[:, None]).astype(dtype)  # (3, N)
    P = probes[:, None, :, None] * eye[None, :, None, :]  # (3, p, N, p)
    R = jax.vmap(g)(P.reshape(3 * p, N * p)).reshape(3, p, N, p)  # (colour, column i, row block j, row)

    def block(offset):
        c = (k + offset) % 3
        return jnp.swapaxes(R[c, :, k, :], 1, 2)  # (N, row, column)

    return BlockTridiagonal(block(-1), block(0), block(1))


def matvec(B: BlockTridiagonal, w: Array) -> Array:
    """B w for w of shape (N, p)."""
    z = jnp.zeros_like(w[:1])
    prev = jnp.concatenate([z, w[:-1]])
    nxt = jnp.concatenate([w[1:], z])
    return (jnp.einsum("jab,jb->ja", B.L, prev) + jnp.einsum("jab,jb->ja", B.D, w)
            + jnp.einsum("jab,jb->ja", B.U, nxt))


def factor(B: BlockTridiagonal) -> Factors:
    """Block QR elimination of B along the grid (one `lax.scan`; see the module docstring)."""
    p = B.D.shape[1]
    zeros = jnp.zeros((p, p), B.D.dtype)
    carry0 = jnp.concatenate([B.D[0], B.U[0], zeros], axis=1)  # (p, 3p) on blocks 0, 1, 2

    def step(C, new):
        S = jnp.concatenate([C, jnp.concatenate(new, axis=1)], axis=0)  # (2p, 3p) on j, j+1, j+2
        Q, _ = jnp.linalg.qr(S[:, :p], mode="complete")
        T = Q.T @ S
        return jnp.concatenate([T[p:, p:], zeros], axis=1), (Q, T[:p, :p], T[:p, p:2 * p], T[:p, 2 * p:])

    C, (Q, R0, R1, R2) = jax.lax.scan(step, carry0, (B.L[1:], B.D[1:], B.U[1:]))
    Ql, Rl = jnp.linalg.qr(C[:, :p], mode="complete")
    R0 = jnp.concatenate([R0, Rl[None]])
    R1 = jnp.concatenate([R1, zeros[None]])
    R2 = jnp.concatenate([R2, zeros[None]])
    d = jnp.abs(jnp.diagonal(R0, axis1=1, axis2=2))
    rcond = jnp.min(d) / jnp.maximum(jnp.max(d), jnp.finfo(d.dtype).tiny)
    return Factors(Q, Ql, R0, R1, R2, rcond)


def solve(F: Factors, b: Array) -> Array:
    """The solution w (N, p) of B w = b (b (N, p)) from the factors of `factor`; linear in b (two
    scans: the orthogonal transformations forward, then block back-substitution)."""
    p = b.shape[1]

    def fwd(c, xs):
        Q, bj = xs
        t = Q.T @ jnp.concatenate([c, bj])
        return t[p:], t[:p]

    c, top = jax.lax.scan(fwd, b[0], (F.Q, b[1:]))
    top = jnp.concatenate([top, (F.Q_last.T @ c)[None]])

    def back(carry, xs):
        x1, x2 = carry
        R0, R1, R2, t = xs
        x = jax.scipy.linalg.solve_triangular(R0, t - R1 @ x1 - R2 @ x2, lower=False)
        return (x, x1), x

    z = jnp.zeros((p,), b.dtype)
    _, x = jax.lax.scan(back, (z, z), (F.R0, F.R1, F.R2, top), reverse=True)
    return x
