"""Task structure by autodiff: relative degrees, decoupling, derivative-array order, the
internal dimension of a task at one state and the eigenvalues of its linearised zero dynamics
(docs/theory.md, section 4D (derivative arrays) and section 8 (task structure, zero dynamics and
sampled stability))."""

from __future__ import annotations

import dataclasses
import warnings
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import _config
from ._numerics.arrays import _Layout, _array_residual, _cold_guess
from ._dynamics import forward_dynamics
from ._model import Model, ServoConstraint
from ._numerics.newton import _value_and_jacfwd, equilibrate
from ._numerics.taylor import (
    RELATIVE_DEGREE_RTOL,
    _first_appearance,
    _prepare,
    _sensitivities,
    _static_guess,
)
from ._numerics.gauss_newton import DETERMINED_TOL, _diagnostics, _Opts

__all__ = ["TaskStructure", "task_structure", "NonMinimumPhaseWarning", "MINIMUM_PHASE_TOL", "PHASES"]

#: An eigenvalue of the zero dynamics counts as ON the imaginary axis when |Re lambda| is at most
#: this times max(1 1/s, the largest eigenvalue magnitude): the tolerance is relative to the
#: eigenvalues' own scale (with a floor of 1 1/s for slow or zero eigenvalues), so that the
#: round-off real parts of undamped internal motions (~1e-15 |lambda|) are "marginal", while a
#: damping ratio above ~1e-6 is resolved.  Re lambda above it is unstable, below -it stable.
MINIMUM_PHASE_TOL = 1e-6

#: values of `TaskStructure.phase` (None: zero dynamics not computed)
PHASES = ("minimum", "marginal", "non-minimum", "none")


class NonMinimumPhaseWarning(UserWarning):
    """The task's linearised zero dynamics have an eigenvalue with positive real part: causal
    inversion (inverse dynamics, CTC) integrates an unstable internal motion."""


@dataclasses.dataclass(frozen=True)
class TaskStructure:
    """Structure of a task at one state (`task_structure`; docs/theory.md, section 4D).

    Fields:
        relative_degree: first-appearance relative degree per output (`relative_degree`).
        decoupling_rank: rank of the decoupling matrix (rows d sigma_i^(r_i) / du0, scaled).
        regular: decoupling_rank == l: the relative-degree vector is well defined.
        order: the smallest r for which the derivative array determines u^(0) from (q, q') (the
            null-space test of `_diagnostics`); = max r_i when regular.
        internal_dimension: dimension of the free (q, q') directions of the order-`order` array
            (internal / zero dynamics); = 2 (n - m) - sum r_i when regular.
        realisation: "orthogonal" (all r_i = 2 and regular: acceleration-level CTC applies),
            "tangential" (all r_i > 2), else "mixed".
        dims: (n, m, l).
        zero_dynamics_eigenvalues: (internal_dimension,) complex numpy array, the eigenvalues
            (1/s) of the linearised internal dynamics (sigma held at zero, on the constraint
            manifold) at the given state, sorted by decreasing real part; empty when
            internal_dimension is 0; None when the linearisation's decoupling matrix is singular
            (no relative-degree vector: not computed).
        minimum_phase: strictly minimum phase: True when phase is "minimum" or "none" (every
            eigenvalue has real part below -tol, or there are none), False when "marginal" or
            "non-minimum"; None when the eigenvalues are None.  (Before `phase` existed,
            marginal zero dynamics counted as minimum phase: True.)
        equilibrium_residual: max |q''| of the constrained motion under the least-squares static
            inputs plus max |q'| at the state: ~0 at an equilibrium of the task held constant,
            where the eigenvalues describe the internal motion (elsewhere they are those of the
            linearisation at a moving point).
        phase: which of `PHASES`, with tol = MINIMUM_PHASE_TOL x max(1 1/s, max |eig|):
            "non-minimum" (an eigenvalue with real part > tol: causal inversion integrates a
            motion growing like exp(lambda t); `NonMinimumPhaseWarning`), "marginal" (none above
            tol, at least one with |real part| <= tol: on the imaginary axis, e.g. an undamped
            internal swing: the inversion neither damps nor excites it exponentially; its
            stability is decided by Jordan blocks and nonlinear terms, not by the
            linearisation), "minimum" (all real parts < -tol: asymptotically stable zero
            dynamics), "none" (internal_dimension 0: nothing to be unstable); None when the
            eigenvalues are None.
    """

    relative_degree: tuple
    decoupling_rank: int
    regular: bool
    order: int
    internal_dimension: int
    realisation: str
    dims: tuple
    zero_dynamics_eigenvalues: Optional[np.ndarray] = None
    minimum_phase: Optional[bool] = None
    equilibrium_residual: float = float("nan")
    phase: Optional[str] = None

    @property
    def unstable_eigenvalues(self) -> np.ndarray:
        """The zero-dynamics eigenvalues with positive real part (beyond MINIMUM_PHASE_TOL)."""
        return _unstable(self.zero_dynamics_eigenvalues)

    @property
    def marginal_eigenvalues(self) -> np.ndarray:
        """The zero-dynamics eigenvalues on the imaginary axis (|real part| <= the tolerance of
        `phase`)."""
        ev = self.zero_dynamics_eigenvalues
        return np.zeros(0, complex) if ev is None or ev.size == 0 else ev[np.abs(ev.real) <= _tol(ev)]

    def __str__(self):
        n, m, l = self.dims
        ev = self.zero_dynamics_eigenvalues
        if ev is None:
            zd = "zero dynamics not computed (decoupling matrix of the linearisation singular)"
        elif ev.size == 0:
            zd = "no zero dynamics"
        else:
            zd = f"zero-dynamics eigenvalues [{_fmt(ev)}] 1/s: {_PHASE_TEXT[self.phase]}"
        return (
            f"TaskStructure(n={n}, m={m}, l={l}): relative degrees {self.relative_degree} "
            f"({'regular' if self.regular else f'decoupling matrix singular, rank {self.decoupling_rank} of {l}'}), "
            f"{self.realisation} realisation, derivative-array order {self.order}, "
            f"internal dimension {self.internal_dimension}; {zd}"
        )


def _fmt(ev) -> str:
    return ", ".join(f"{z.real:.4g}{z.imag:+.4g}j" if abs(z.imag) > 0 else f"{z.real:.4g}" for z in ev)


#: what `TaskStructure.__str__` says of each phase
_PHASE_TEXT = {
    "minimum": "minimum phase",
    "marginal": ("MARGINAL (eigenvalues on the imaginary axis: an undamped internal motion, not "
                 "asymptotically stable; the inversion does not damp it)"),
    "non-minimum": "NON-MINIMUM PHASE",
}


def _tol(ev) -> float:
    """The imaginary-axis band of `MINIMUM_PHASE_TOL`, relative to the eigenvalues' scale."""
    return MINIMUM_PHASE_TOL * max(1.0, float(np.max(np.abs(ev))))


def _unstable(ev) -> np.ndarray:
    if ev is None or ev.size == 0:
        return np.zeros(0, complex)
    return ev[ev.real > _tol(ev)]


def _phase(ev) -> Optional[str]:
    """`TaskStructure.phase` of the eigenvalues (None when not computed)."""
    if ev is None:
        return None
    if ev.size == 0:
        return "none"
    tol = _tol(ev)
    if np.any(ev.real > tol):
        return "non-minimum"
    return "marginal" if np.any(ev.real >= -tol) else "minimum"


@_config.jit(static_argnames=("lay", "mode"))
def _array_diagnostics(model, servo, q, qd, t, lay, mode):
    z = _cold_guess(model, q, qd, t, lay, mode)
    F = _array_residual(lay, mode)
    J = jax.jacfwd(lambda z: F(z, (model, servo, t)))(z)
    r, c = equilibrate(J)
    return _diagnostics(r[:, None] * J * c[None, :], _Opts(0.0, 0, lay.u_cols, lay.state_cols))


def task_structure(model: Model, servo: ServoConstraint, q, qd, t=0.0, *, max_order: int = 8,
                   mode: str = "jet") -> TaskStructure:
    """Relative degrees, decoupling, derivative-array order and internal dimension at a state
    (eager, concrete values; docs/theory.md, section 4D (derivative arrays); (3.1)-(3.3)).

    The relative degrees are the first appearances of `relative_degree`; the decoupling matrix has
    the rows d sigma_i^(r_i) / du0 (each scaled by its path magnitude), its rank decides
    `regular`.  For a MIMO task whose decoupling matrix is singular at the first appearances
    (e.g. the trolley crane with the cable inclined: both outputs see only the tension at order 2)
    the relative-degree vector is not defined; the derivative array does not need it: `order` is
    the smallest r >= max r_i for which the array determines u^(0) given (q, q') (null-space test
    on the equilibrated Jacobian at the motion under the static inputs), and
    `internal_dimension` the number of free (q, q') directions of that array.

    Arguments:
        model, servo: the `Model` (3.1)-(3.2) and the task (3.3).
        q, qd, t: a concrete state.
        max_order: highest derivative examined (relative degree and array order).
        mode: Taylor mode, "jet" or "jvp".

    The zero dynamics (docs/theory.md, section 8) come from `zero_dynamics`: the linearisation
    of the exact constrained motion at the state, restricted to the tangent space of
    {phi = 0, phi' = 0}, under the inputs that keep sigma^(r_i) = 0, on the subspace where
    sigma^(j) = 0 for j < r_i.  Give an equilibrium of the task held constant (e.g. the start of
    a rest-to-rest move); `equilibrium_residual` says how far the state is from one.  `phase`
    classifies them: minimum, marginal (on the imaginary axis within `MINIMUM_PHASE_TOL`
    relative to max(1, max |eig|)), non-minimum, or none.

    Returns:
        `TaskStructure`.

    Raises:
        ValueError naming the servo-constraint that no input reaches up to `max_order`, or when
        no array of order <= max_order determines u^(0).
    """
    _config.require_x64("task_structure")
    q, qd, t = _prepare(q, qd, t)
    D, scale = _sensitivities(model, servo, q, qd, t, max_order, None, mode)
    if mode == "jet" and not (np.all(np.isfinite(np.asarray(D))) and np.all(np.isfinite(np.asarray(scale)))):
        # some of JAX's Taylor rules give NaN where the function is smooth (arctan2 at x = 0):
        # nested jvp differentiates the same function without them
        mode = "jvp"
        D, scale = _sensitivities(model, servo, q, qd, t, max_order, None, mode)
    if not (np.all(np.isfinite(np.asarray(D))) and np.all(np.isfinite(np.asarray(scale)))):
        raise ValueError("task_structure: the derivatives of the task along the motion are not finite at the start "
                         "(a servo-constraint or a model callable not smooth there)")
    rd = _first_appearance(D, scale)
    if np.any(rd < 0):
        bad = [int(i) for i in np.flatnonzero(rd < 0)]
        raise ValueError(f"task_structure: servo-constraint(s) {bad} see no input up to order {max_order}")
    l = rd.shape[0]
    Dm = np.stack([D[rd[i], i] / scale[rd[i], i] for i in range(l)])
    sv = np.linalg.svd(Dm, compute_uv=False)
    rank = int(np.sum(sv > RELATIVE_DEGREE_RTOL * max(sv[0], 1e-300)))
    dims = model.dims(q)
    for r in range(max(2, int(rd.max())), max_order + 1):
        lay = _Layout(dims.n, dims.m, dims.l, r)
        _, und, internal = _array_diagnostics(model, servo, q, qd, t, lay, mode)
        if float(und) <= DETERMINED_TOL:
            break
    else:
        raise ValueError(f"task_structure: no derivative array of order <= {max_order} determines u^(0) "
                         f"(relative degrees {tuple(int(x) for x in rd)})")
    real = "orthogonal" if (np.all(rd == 2) and rank == l) else ("tangential" if np.all(rd > 2) else "mixed")
    regular = rank == l
    if regular:
        internal = 2 * (dims.n - dims.m) - int(rd.sum())
    ev, resid = zero_dynamics(model, servo, q, qd, t)
    phase = _phase(ev)
    mp = None if phase is None else phase in ("minimum", "none")
    return TaskStructure(tuple(int(x) for x in rd), rank, regular, r, int(internal), real,
                         (dims.n, dims.m, dims.l), ev, mp, resid, phase)


# ------------------------------------------------------------------------------------------------
# Zero dynamics of the linearisation (docs/theory.md, section 8)


@_config.jit
def _linearisation(model, q, qd, t):
    """Jacobians at (q, q', u0) of the exact (unstabilised) constrained vector field
    f(x, u) = (q', q''(q, q', t, u)) of (3.1)-(3.2) and of the constraint levels g = (phi, phi'),
    with u0 the least-squares static inputs; and f(x, u0).  A program per model, shared by its
    tasks (the output's Jacobian is `_output_jacobian`)."""
    n = q.shape[0]
    u0 = _static_guess(model, q, qd, t)[1]

    def f(x, u):
        return jnp.concatenate([x[n:], forward_dynamics(model, x[:n], x[n:], t, u)[0]])

    def g(x):
        phi = lambda q_: model.phi(q_, t)  # noqa: E731
        return jnp.concatenate([phi(x[:n]), jax.jvp(phi, (x[:n],), (x[n:],))[1]])

    x = jnp.concatenate([q, qd])
    f0, (Fx, Fu) = _value_and_jacfwd(f, argnums=(0, 1))(x, u0)  # one trace of f
    G = jax.jacfwd(g)(x).reshape(-1, 2 * n)
    return Fx, Fu, G, f0


@_config.jit
def _output_jacobian(servo, q, t):
    """d sigma / d(q, q') (l, 2 n) at q: the output matrix of the linearisation."""
    Jq = jax.jacfwd(lambda q_: servo(q_, t))(q)
    return jnp.concatenate([Jq, jnp.zeros_like(Jq)], axis=1)


def _orth_null(G, k):
    """Orthonormal basis (columns) of the null space of G, the last k right singular vectors."""
    if G.shape[0] == 0:
        return np.eye(G.shape[1])
    _, _, Vt = np.linalg.svd(G)
    return Vt[Vt.shape[0] - k:].T


MARKOV_RTOL = 1e-9


def _linear_zero_dynamics(A, B, C):
    """Zero dynamics of x' = A x + B u, y = C x (square, l outputs): the relative degree r_i of
    output i is 1 + the first j with c_i A^j B != 0 (relative to |c_i| |A|^j |B|); with the
    decoupling matrix D (rows c_i A^(r_i - 1) B) nonsingular, u = -D^-1 C* x (rows of C*:
    c_i A^(r_i)) keeps every y_i^(r_i) = 0, and the zero dynamics are A - B D^-1 C* on the
    subspace where y_i^(j) = c_i A^j x = 0 for j < r_i (invariant under it).

    Returns (eigenvalues or None if D is singular / an output never sees an input, r)."""
    N, l = B.shape
    nA, nB = max(np.linalg.norm(A, 2), 1e-300), max(np.linalg.norm(B, 2), 1e-300)
    rows, Drows, Crows, r = [], [], [], []
    for i in range(l):
        c = C[i]
        nc = max(np.linalg.norm(c), 1e-300)
        for j in range(N):
            if np.linalg.norm(c @ B) > MARKOV_RTOL * nc * nA ** j * nB:
                break
            rows.append(c)
            c = c @ A
        else:
            return None, None
        rows.append(c)
        Drows.append(c @ B)
        Crows.append(c @ A)
        r.append(j + 1)
    D = np.stack(Drows)
    sv = np.linalg.svd(D / np.linalg.norm(D, axis=1, keepdims=True), compute_uv=False)
    k = N - sum(r)
    if sv[-1] <= MARKOV_RTOL * sv[0] or k < 0:
        return None, r
    if k == 0:
        return np.zeros(0, complex), r
    Az = A - B @ np.linalg.solve(D, np.stack(Crows))
    Z = _orth_null(np.stack(rows), k)
    ev = np.linalg.eigvals(Z.T @ Az @ Z)
    return ev[np.lexsort((-ev.imag, -ev.real))], r


def zero_dynamics(model: Model, servo: ServoConstraint, q, qd, t=0.0):
    """Eigenvalues of the linearised zero dynamics of the task at a state (docs/theory.md,
    section 8): the exact constrained vector field in (q, q') linearised by `jax.jacfwd` at the
    least-squares static inputs, restricted to an orthonormal basis of the tangent space of
    {phi = 0, phi' = 0} (2 (n - m) coordinates), then `_linear_zero_dynamics`.

    Returns:
        (eigenvalues or None, equilibrium_residual), numpy.
    """
    q, qd, t = _prepare(q, qd, t)
    Fx, Fu, G, f0 = (np.asarray(x) for x in _linearisation(model, q, qd, t))
    Cy = np.asarray(_output_jacobian(servo, q, t))
    n = q.shape[0]
    resid = float(np.max(np.abs(f0))) if f0.size else 0.0
    T = _orth_null(G, 2 * n - G.shape[0]) if G.shape[0] else np.eye(2 * n)
    ev, _ = _linear_zero_dynamics(T.T @ Fx @ T, T.T @ Fu, Cy @ T)
    return ev, resid


def warn_if_non_minimum_phase(model, servo, q, qd, t, where: str) -> None:
    """Warn (`NonMinimumPhaseWarning`, naming the unstable eigenvalues) when the task's
    linearised zero dynamics at the state are unstable; once, eagerly, on concrete values only
    (nothing under a trace).  Called by `inverse_dynamics` and `closed_loop` before a run."""
    leaves = jax.tree_util.tree_leaves((q, qd, t, model, servo))
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return
    try:
        ev, _ = zero_dynamics(model, servo, q, qd, t)
    except Exception:  # the analysis is advisory: a model it cannot linearise runs as before
        return
    bad = _unstable(ev)
    if bad.size:
        warnings.warn(
            f"{where}: the task is non-minimum phase at the start: its zero dynamics (the internal "
            f"motion with sigma = 0) have unstable eigenvalue(s) [{_fmt(bad)}] 1/s, so causal "
            f"inversion integrates a diverging internal motion (jaxctc.task_structure; "
            f"docs/theory.md, section 8). Change the task (output) or plan it non-causally.",
            NonMinimumPhaseWarning, stacklevel=3,
        )
