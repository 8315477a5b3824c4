"""Forward dynamics of the plant (given u), in the four formulations of the source text.

All four give the same q'' on a consistent state (tested); each is a `Formulation` object, the
only form the API takes (``method=HyperMatrix()``):

- `HyperMatrix` (3.28): [[M, A^T], [A, 0]] [q''; lam] = [H u - C; b]
- `ClosedFormMultipliers` (3.32): lam = (A M^-1 A^T)^-1 (A M^-1 (H u - C) - b), q'' = M^-1 (H u - C - A^T lam)
- `Projection` (3.37)-(3.39): P_a^T (M q'' + C - H u) = 0 with P_a = I - A^+ A, and A q'' = b
- `WeightedProjection` (3.40)-(3.41): the same with the mass-weighted pseudoinverse
  A~ = L^-1 (A L^-1)^+ (M = L^T L), P_a = I - A~ A

where A = phi_q and b = -gamma - 2 alpha phi' - beta^2 phi is the Baumgarte-stabilised
acceleration-level constraint (3.27).  The projection forms yield lam by least squares from (3.1).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._kinematics import Levels, baumgarte_rhs, constraint_levels
from ._model import Model

__all__ = [
    "forward_dynamics",
    "DynamicsTerms",
    "dynamics_terms",
    "Formulation",
    "HyperMatrix",
    "ClosedFormMultipliers",
    "Projection",
    "WeightedProjection",
    "formulation_object",
]

Array = jax.Array

class DynamicsTerms(NamedTuple):
    """The terms of (3.1), (3.27) at one state: M, C, H, the constraint levels and b."""

    M: Array
    C: Array
    H: Array
    phi: Levels
    b: Array


def dynamics_terms(model: Model, q: Array, qd: Array, t, alpha=0.0, beta=0.0) -> DynamicsTerms:
    """Evaluate M, C, H, phi levels and the Baumgarte right-hand side b of (3.27) at one state."""
    lv = constraint_levels(model, q, qd, t)
    alpha = jnp.asarray(alpha, q.dtype)
    beta = jnp.asarray(beta, q.dtype)
    b = baumgarte_rhs(lv, 2.0 * alpha, beta**2)
    return DynamicsTerms(model.M(q), model.C(q, qd, t), model.H(q), lv, b)


def mass_inverse(M: Array) -> Array:
    """M^-1 by Cholesky (M symmetric positive definite).  For a constant M (natural coordinates)
    this is unbatched under vmap and hoisted out of loops: factor once, not per use (docs/theory.md, section 6)."""
    cf = jax.scipy.linalg.cho_factor(M)
    return jax.scipy.linalg.cho_solve(cf, jnp.eye(M.shape[0], dtype=M.dtype))


def _hypermatrix(M, A, f, b):
    n, m = M.shape[0], A.shape[0]
    K = jnp.block([[M, A.T], [A, jnp.zeros((m, m), M.dtype)]])
    x = jnp.linalg.solve(K, jnp.concatenate([f, b]))
    return x[:n], x[n:]


def _multipliers(M, A, f, b):
    cf = jax.scipy.linalg.cho_factor(M)
    Minv_f = jax.scipy.linalg.cho_solve(cf, f)
    Minv_At = jax.scipy.linalg.cho_solve(cf, A.T)
    lam = jnp.linalg.solve(A @ Minv_At, A @ Minv_f - b)  # (3.32) with the stabilised rhs
    return Minv_f - Minv_At @ lam, lam


def _projected(M, A, f, b, pinv_A):
    """Solve P_a^T (M q'' - f) = 0, A q'' = b with P_a = I - pinv_A A  (3.39)."""
    n = M.shape[0]
    Pa = jnp.eye(n, dtype=M.dtype) - pinv_A @ A
    S = jnp.concatenate([Pa.T @ M, A], axis=0)  # full column rank, consistent: exact solution
    r = jnp.concatenate([Pa.T @ f, b])
    qdd = jnp.linalg.lstsq(S, r)[0]
    lam = jnp.linalg.lstsq(A.T, f - M @ qdd)[0]  # lam from (3.1) by least squares
    return qdd, lam


def _projection(M, A, f, b):
    return _projected(M, A, f, b, jnp.linalg.pinv(A))  # Moore-Penrose, (3.38)


def _weighted_projection(M, A, f, b):
    U = jnp.linalg.cholesky(M).T  # M = U^T U, the text's L
    Uinv = jax.scipy.linalg.solve_triangular(U, jnp.eye(M.shape[0], dtype=M.dtype), lower=False)
    A_tilde = Uinv @ jnp.linalg.pinv(A @ Uinv)  # (3.40)
    return _projected(M, A, f, b, A_tilde)  # (3.41)


@dataclasses.dataclass(frozen=True)
class Formulation:
    """A forward-dynamics formulation: ``formulation(M, A, f, b) -> (q'', lam)`` solves (3.1) with
    the stabilised acceleration-level constraint A q'' = b (3.27), f = H u - C.

    Subclasses are small frozen (hashable) objects, so a `Plant` holds one as a static field.
    `schur` marks the formulations whose solution the plant may compute through the Schur
    complement of a constant M (docs/theory.md, section 6): the same q'' and lam to round-off.
    """

    schur: ClassVar[bool] = False

    def __call__(self, M: Array, A: Array, f: Array, b: Array) -> tuple[Array, Array]:
        raise NotImplementedError


@dataclasses.dataclass(frozen=True)
class HyperMatrix(Formulation):
    """The hyper-matrix (3.28): ``[[M, A^T], [A, 0]] [q''; lam] = [f; b]``, one dense solve."""

    schur: ClassVar[bool] = True

    def __call__(self, M, A, f, b):
        return _hypermatrix(M, A, f, b)


@dataclasses.dataclass(frozen=True)
class ClosedFormMultipliers(Formulation):
    """Closed-form multipliers (3.32), then q'' = M^-1 (f - A^T lam)."""

    schur: ClassVar[bool] = True

    def __call__(self, M, A, f, b):
        return _multipliers(M, A, f, b)


@dataclasses.dataclass(frozen=True)
class Projection(Formulation):
    """Projection onto the admissible motions (3.37)-(3.39) with the Moore-Penrose pseudoinverse."""

    def __call__(self, M, A, f, b):
        return _projection(M, A, f, b)


@dataclasses.dataclass(frozen=True)
class WeightedProjection(Formulation):
    """Projection with the mass-weighted pseudoinverse (3.40)-(3.41)."""

    def __call__(self, M, A, f, b):
        return _weighted_projection(M, A, f, b)


#: the shipped formulations, as an error message names them
_SHIPPED = "jaxctc.HyperMatrix(), jaxctc.ClosedFormMultipliers(), jaxctc.Projection(), jaxctc.WeightedProjection()"


def formulation_object(method, where: str = "forward_dynamics") -> Formulation:
    """`method` itself if it is a `Formulation` object; TypeError naming the classes otherwise."""
    from . import _checks as checks

    return checks.method_instance(method, Formulation, _SHIPPED, where)


def forward_dynamics(
    model: Model,
    q: Array,
    qd: Array,
    t,
    u: Array,
    *,
    alpha=0.0,
    beta=0.0,
    method: Formulation = HyperMatrix(),
    f_ext: Array | None = None,
) -> tuple[Array, Array]:
    """Accelerations and multipliers of the constrained plant for a given input u.

    Arguments:
        model: the `Model`.
        q, qd: state, (n,) each.
        t: time (scalar).
        u: inputs, (l,).
        alpha, beta: Baumgarte gains of (3.27) (0 = no stabilisation).
        method: a `Formulation` (`HyperMatrix()` (3.28), `ClosedFormMultipliers()` (3.32),
            `Projection()` (3.37)-(3.39), `WeightedProjection()` (3.40)-(3.41)); a name is a
            TypeError.
        f_ext: optional external generalised force (n,) added to the right-hand side of (3.1)
            (disturbances): M q'' + C + phi_q^T lam = H u + f_ext.

    Returns:
        (qdd, lam): (n,) accelerations and (m,) Lagrange multipliers.

    Raises:
        TypeError: `method` is not a `Formulation` object (e.g. a name).
        ValueError, on a concrete (not traced) state: wrong shapes of q, qd, u, f_ext (naming the
        argument), a mass matrix that is not symmetric positive definite at q, or redundant
        constraints (phi_q of rank < m: the multipliers are not unique).
    """
    from . import _checks as checks

    solve = formulation_object(method)
    q = jnp.asarray(q)
    concrete = checks.is_concrete(q) and checks.is_concrete(qd)
    if concrete:  # eager call: shapes, finiteness, M(q) symmetric positive definite
        q, qd = checks.state(model, q, qd, "forward_dynamics", names=("q", "qd"))
    qd = jnp.asarray(qd, q.dtype)
    u = jnp.asarray(u, q.dtype)
    terms = dynamics_terms(model, q, qd, t, alpha, beta)
    if u.shape != (terms.H.shape[1],):
        raise ValueError(f"forward_dynamics: 'u' must have shape ({terms.H.shape[1]},), got {u.shape}")
    f = terms.H @ u - terms.C
    if f_ext is not None:
        f_ext = jnp.asarray(f_ext, q.dtype)
        if f_ext.shape != f.shape:
            raise ValueError(f"forward_dynamics: 'f_ext' must have shape {f.shape} (one force per coordinate), "
                             f"got {f_ext.shape}")
        f = f + f_ext
    A = terms.phi.jac
    if concrete and A.shape[0] > 0 and checks.is_concrete(A):
        checks.independent_constraints(model, np.asarray(A), "forward_dynamics", at="q")
    if A.shape[0] == 0:  # no geometric constraints: M q'' = f
        return jnp.linalg.solve(terms.M, f), jnp.zeros((0,), q.dtype)
    return solve(terms.M, A, f, terms.b)
