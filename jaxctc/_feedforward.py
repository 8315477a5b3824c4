"""`FeedforwardCTC`: the stable-inversion feedforward with a stabilising state feedback around it
(docs/theory.md, section "Stable inversion" and section 5).

The reference (q_ref, qd_ref, u_ref on the extended grid of `stable_inversion`) is followed by

    u(t) = u_ref(t + dt/2) - K (x - x_ref(t)),   x = (q, q'),

u_ref at the middle of the hold interval (the zero-order hold's mean to O(dt^2)), x_ref linearly
interpolated.  K is constant: the continuous-time LQR gain of the linearisation at the final rest
state of the reference, on the tangent space of {phi = 0, phi' = 0} (section 8), from the stable
invariant subspace of the Hamiltonian matrix (numpy, at construction).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._controller import Controller, ControlOutput
from ._model import Model, ServoConstraint
from ._status import Status
from ._structure import _linearisation, _orth_null
from ._trajectory import Trajectory

__all__ = ["FeedforwardCTC", "lqr_gains"]

Array = jax.Array


def lqr_gains(model: Model, q, t, *, q_weight=1.0, r_weight=1.0) -> np.ndarray:
    """(l, 2 n) constant state-feedback gains K at the rest state (q, 0, t): the continuous-time
    LQR of x' = A x + B u linearised there (as `jaxctc.task_structure` does), reduced to an
    orthonormal basis T of the tangent space of {phi = 0, phi' = 0}, with the cost
    int xi^T (q_weight I) xi + u^T (r_weight I) u dt; P from the stable invariant subspace
    [X1; X2] of the Hamiltonian [[A, -B R^-1 B^T], [-Q, -A^T]], P = X2 X1^-1; K = R^-1 B^T P T^T."""
    q = jnp.asarray(q)
    Fx, Fu, G, _ = (np.asarray(x) for x in _linearisation(model, q, jnp.zeros_like(q), t))
    n = q.shape[0]
    T = _orth_null(G, 2 * n - G.shape[0]) if G.shape[0] else np.eye(2 * n)
    A, B = T.T @ Fx @ T, T.T @ Fu
    k, l = A.shape[0], B.shape[1]
    Q, Ri = q_weight * np.eye(k), np.eye(l) / r_weight
    Hm = np.block([[A, -B @ Ri @ B.T], [-Q, -A.T]])
    w, V = np.linalg.eig(Hm)
    X = V[:, w.real < 0]
    if X.shape[1] != k:
        raise ValueError("FeedforwardCTC: the linearisation at the final rest state is not stabilisable "
                         "(the Hamiltonian has eigenvalues on the imaginary axis)")
    P = np.real(X[k:] @ np.linalg.inv(X[:k]))
    return Ri @ B.T @ (0.5 * (P + P.T)) @ T.T


def _interp(t, ts, x):
    """x (N, c) linearly interpolated at t on the uniform grid ts (held outside)."""
    h = ts[1] - ts[0]
    s = jnp.clip((t - ts[0]) / h, 0.0, ts.shape[0] - 1.0)
    k = jnp.minimum(jnp.floor(s).astype(jnp.int32), ts.shape[0] - 2)
    f = s - k.astype(s.dtype)
    return (1.0 - f) * x[k] + f * x[k + 1]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FeedforwardCTC(Controller):
    """Stable-inversion feedforward plus constant LQR feedback (docs/theory.md, "Stable inversion").

    Arguments:
        model: the controller's model (for the gains; may differ from the plant's).
        servo: the task (what `closed_loop` records as servo_error).
        reference: the `Trajectory` of `jaxctc.stable_inversion` (its t, q, qd, u are used; run the
            closed loop on reference.t, from reference.q[0], reference.qd[0]).
        gains: (l, 2 n) feedback matrix K on x - x_ref, x = (q, q'); None (default): `lqr_gains` at
            the reference's final rest state with unit weights (computed here, eagerly).

    Step: u = u_ref(t + dt/2) - K (x - x_ref(t)); status NONFINITE where u is not finite.
    """

    model: Model
    servo: ServoConstraint
    reference: Trajectory
    gains: Any = None

    def __post_init__(self):
        ref = self.reference
        if isinstance(ref, Trajectory) and ref.stats:  # only t, q, qd, u travel with the controller
            object.__setattr__(self, "reference", Trajectory(t=ref.t, q=ref.q, qd=ref.qd, u=ref.u, lam=ref.lam,
                                                             status=ref.status))
        ref = self.reference
        q_ref = getattr(ref, "q", None)
        if self.gains is None and isinstance(q_ref, (np.ndarray, jax.Array)) and not isinstance(q_ref, jax.core.Tracer):
            object.__setattr__(self, "gains", jnp.asarray(lqr_gains(self.model, ref.q[-1], ref.t[-1])))

    def init(self, q0: Array, qd0: Array, t0) -> Any:
        return ()

    def step(self, state, q: Array, qd: Array, t, dt) -> ControlOutput:
        ref = self.reference
        x_ref = _interp(t, ref.t, jnp.concatenate([ref.q, ref.qd], axis=1))
        u = _interp(t + 0.5 * dt, ref.t, ref.u) - self.gains @ (jnp.concatenate([q, qd]) - x_ref)
        status = jnp.where(jnp.all(jnp.isfinite(u)), Status.SUCCESS, Status.NONFINITE).astype(jnp.int32)
        return ControlOutput(u, state, status)

    def check(self, q0, qd0=None, t0=0.0, dt=None) -> None:
        n, l = self.reference.q.shape[-1], self.reference.u.shape[-1]
        if np.shape(self.gains) != (l, 2 * n):
            raise ValueError(f"FeedforwardCTC: 'gains' must have shape ({l}, {2 * n}) (l, 2 n), got {np.shape(self.gains)}")
        if np.shape(q0) != (n,):
            raise ValueError(f"FeedforwardCTC: q0 must have shape ({n},) as the reference, got {np.shape(q0)}")
