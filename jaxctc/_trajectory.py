"""`Trajectory`: the one result type of the time histories (`simulate`, `closed_loop`,
`inverse_dynamics`, `BatchResult.trajectory`), a frozen dataclass pytree with a summary repr."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from ._status import Status

__all__ = ["Trajectory"]

Array = jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A time history on the grid t (N,): the one result type of `simulate`, `closed_loop` and
    `inverse_dynamics` (and of `BatchResult.trajectory`).

    Fields:
        t: (N,) times.
        q, qd: (N, n) coordinates and velocities at t[k] (the true plant state in a closed loop).
        u: (N, l) input acting at t[k] (zero-order hold: on [t[k], t[k+1])).
        lam: (N, m) Lagrange multipliers at t[k].
        status: (N,) int `jaxctc.Status` codes per step (0 = success).
        servo_error: (N, l) sigma(q[k], t[k]) of the task at the state of the history ((N, 0)
            from `simulate` without a task).
        constraint_error: (N, m) phi(q[k], t[k]) (3.2) at the state of the history.
        stats: dict of per-step diagnostics of the method that produced it (Newton iterations,
            condition estimates, ...; empty for `simulate` and `closed_loop`).

    Every producer fills every field; servo_error and constraint_error default to None only so
    that an `InverseDynamicsMethod.solve` may leave them to `inverse_dynamics`, which fills them.
    A batch (from `jax.vmap`) carries leading axes on every array.
    """

    #: The array fields, the names under which result files store a trajectory (not `stats`).
    ARRAYS: ClassVar[tuple[str, ...]] = ("t", "q", "qd", "u", "lam", "status", "servo_error", "constraint_error")

    t: Array
    q: Array
    qd: Array
    u: Array
    lam: Array
    status: Array
    servo_error: Array = None
    constraint_error: Array = None
    stats: dict = dataclasses.field(default_factory=dict)

    @property
    def ok(self) -> Array:
        """True where every step so far succeeded."""
        return jnp.all(self.status == 0, axis=-1)

    def __repr__(self) -> str:
        """A shape summary (N, n, m, l, status counts, largest errors, stats keys), not the arrays."""
        return _trajectory_repr(self)


def _trajectory_repr(tr: "Trajectory") -> str:
    """`Trajectory.__repr__`: sizes, and for concrete arrays the status counts and the largest
    errors (numpy); under a trace or for shapes only (`jax.eval_shape`) the sizes alone."""

    def dim(x, name):
        shape = getattr(x, "shape", ())
        return f"{name}={shape[-1]}" if len(shape) else f"{name}=?"

    batch = tuple(getattr(tr.t, "shape", ())[:-1])  # leading axes of a vmapped history
    parts = ([f"batch={batch}"] if batch else []) + [dim(tr.t, "N"), dim(tr.q, "n"), dim(tr.lam, "m"), dim(tr.u, "l")]
    stats = f"stats: [{', '.join(map(str, tr.stats))}]" if isinstance(tr.stats, dict) else "stats: ?"
    leaves = [x for x in (getattr(tr, name) for name in Trajectory.ARRAYS) if x is not None]
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return f"Trajectory({', '.join(parts)}, traced, {stats})"
    if not all(isinstance(x, (np.ndarray, jax.Array)) for x in leaves):  # e.g. jax.ShapeDtypeStruct
        return f"Trajectory({', '.join(parts)}, {stats})"
    codes, counts = np.unique(np.asarray(tr.status).ravel(), return_counts=True)
    known = {int(s) for s in Status}
    names = [f"{Status(int(c)).name if int(c) in known else int(c)} {k}" for c, k in zip(codes, counts)]
    parts.append("status: " + (", ".join(names) if names else "-"))
    for name in ("servo_error", "constraint_error"):
        x = getattr(tr, name)
        if x is None:
            parts.append(f"{name}: None")
        elif x.size:
            x = np.abs(np.asarray(x))
            worst = np.nan if np.isnan(x).any() else float(np.max(x))  # NaN shows as nan
            parts.append(f"max |{name}| {worst:.2g}")
    return f"Trajectory({', '.join(parts + [stats])})"
