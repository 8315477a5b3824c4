"""`Trajectory`: the one result type of the time histories (`simulate`, `closed_loop`,
`inverse_dynamics`, `BatchResult.trajectory`), a frozen dataclass pytree with a compact repr and a
multi-line `Trajectory.summary`."""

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
        saturated: (N, l) bool, the inputs held at a bound by a bounded controller or method
            (`jaxctc.InputBounds`; all False without bounds; None from `simulate`).  Saturation
            is not a failure: a saturated step whose solve succeeded has status SUCCESS.  Not in
            `ARRAYS` (result files keep their format).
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
    saturated: Array = None
    stats: dict = dataclasses.field(default_factory=dict)

    @property
    def ok(self) -> Array:
        """True where every step so far succeeded."""
        return jnp.all(self.status == 0, axis=-1)

    def __repr__(self) -> str:
        """A shape summary (N, n, m, l, status counts, largest errors, stats keys), not the arrays."""
        return _trajectory_repr(self)

    def summary(self) -> str:
        """A multi-line plain-text summary of the history (or of a vmapped batch of them).

        Lines: the shape (N, n, m, l and the batch axes) and the time span; the step statuses by
        name with their counts (over every step of every history) and the first failing step
        with its time and status (for a batch: the earliest one, with its task index and the
        number of failed histories); the worst |servo residual| (`servo_error`) and |constraint
        residual| (`constraint_error`) with the time, step and component where each occurs (NaN
        counts as worst, reported with its first step); the share of samples each input spent
        at a bound when any did (`saturated`); the method and the reason for it when
        `stats` holds "method" / "method_reason" (as `inverse_dynamics` records them); the other
        stats keys.  Under a trace (`jax.jit`, `jax.vmap`) or for shapes only (`jax.eval_shape`)
        only what the shapes and the static stats tell.  Plain numpy on concrete arrays: call it
        outside jit.
        """
        return _trajectory_summary(self)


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


def _shape_line(tr: "Trajectory") -> str:
    """First line of `Trajectory.summary`: N, n, m, l and the batch axes, from the shapes alone."""

    def last(x):
        shape = getattr(x, "shape", ())
        return str(shape[-1]) if len(shape) else "?"

    batch = tuple(getattr(tr.t, "shape", ())[:-1])
    text = f"Trajectory: N={last(tr.t)} steps, n={last(tr.q)}, m={last(tr.lam)}, l={last(tr.u)}"
    return text + (f", batch={batch} ({int(np.prod(batch))} histories)" if batch else "")


def _where(index: tuple, t: np.ndarray, batch_ndim: int) -> str:
    """'t = ... s ([task i, ]step k[, component j])' of an index into a (batch..., N[, c]) array."""
    task, k, rest = index[:batch_ndim], index[batch_ndim], index[batch_ndim + 1:]
    at = t[task + (k,)] if t.ndim > 1 else t[k]  # t shared by the histories, or one row each
    text = f"t = {float(at):.6g} s ("
    text += (f"task {task if len(task) > 1 else task[0]}, " if task else "") + f"step {k}"
    return text + (f", component {rest[0]})" if rest else ")")


def _earliest(mask: np.ndarray, batch_ndim: int) -> tuple:
    """Index of the True entry of a (batch..., N[, c]) mask at the earliest step (then the first
    task and component in C order); the mask has a True entry."""
    axis = batch_ndim  # the step axis
    k = int(np.argmax(np.moveaxis(mask, axis, 0).reshape(mask.shape[axis], -1).any(axis=1)))
    at = np.take(mask, k, axis=axis)
    rest = np.unravel_index(int(np.argmax(at)), at.shape) if at.ndim else ()
    rest = tuple(int(i) for i in rest)
    return rest[:batch_ndim] + (k,) + rest[batch_ndim:]


def _worst(name: str, x, t: np.ndarray, batch_ndim: int) -> str:
    """'worst |<name>|: value at ...' of a (batch..., N, c) residual (NaN counts as worst)."""
    if x is None:
        return f"worst |{name}|: not recorded (None)"
    x = np.abs(np.asarray(x))
    if x.size == 0:
        return f"worst |{name}|: - (no components)"
    nan = np.isnan(x)
    if nan.any():
        return f"worst |{name}|: nan ({int(nan.sum())} entries), first at " + _where(_earliest(nan, batch_ndim), t, batch_ndim)
    index = tuple(int(i) for i in np.unravel_index(int(np.argmax(x)), x.shape))
    return f"worst |{name}|: {float(x[index]):.3e} at " + _where(index, t, batch_ndim)


def _stats_lines(tr: "Trajectory") -> list[str]:
    """The method / reason lines and the remaining stats keys of `Trajectory.summary`."""
    if not isinstance(tr.stats, dict):
        return ["stats: ?"]
    lines = []
    if "method" in tr.stats:
        reason = tr.stats.get("method_reason")
        lines.append(f"method: {tr.stats['method']}" + (f" ({reason})" if reason is not None else ""))
    rest = [str(k) for k in tr.stats if k not in ("method", "method_reason")]
    return lines + [f"stats: [{', '.join(rest)}]" if rest else "stats: -"]


def _trajectory_summary(tr: "Trajectory") -> str:
    """`Trajectory.summary` (its docstring)."""
    lines = [_shape_line(tr)]
    leaves = [x for x in (getattr(tr, name) for name in Trajectory.ARRAYS) if x is not None]
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return "\n".join(lines + ["values: traced (summary() outside jit gives statuses and residuals)"]
                         + _stats_lines(tr))
    if not all(isinstance(x, (np.ndarray, jax.Array)) for x in leaves):  # e.g. jax.ShapeDtypeStruct
        return "\n".join(lines + ["values: none (shapes only)"] + _stats_lines(tr))
    t, status = np.asarray(tr.t), np.asarray(tr.status)
    batch_ndim = status.ndim - 1
    if t.size:
        lines[0] += f"; t = {float(np.min(t)):.6g} .. {float(np.max(t)):.6g} s"
    codes, counts = np.unique(status.ravel(), return_counts=True)
    known = {int(s) for s in Status}
    name = lambda c: Status(int(c)).name if int(c) in known else f"code {int(c)}"  # noqa: E731
    lines.append("status: " + (", ".join(f"{name(c)} {k}" for c, k in zip(codes, counts)) if codes.size else "-"))
    bad = status != 0
    if bad.any():
        first = _earliest(bad, batch_ndim)
        text = f"first failure: {name(status[first])} at " + _where(first, t, batch_ndim)
        if batch_ndim:
            failed = int(np.sum(np.any(bad, axis=-1)))
            text += f"; {failed} of {int(np.prod(status.shape[:-1]))} histories failed"
        lines.append(text)
    else:
        lines.append("first failure: none")
    lines.append(_worst("servo residual", tr.servo_error, t, batch_ndim))
    lines.append(_worst("constraint residual", tr.constraint_error, t, batch_ndim))
    sat = None if tr.saturated is None else np.asarray(tr.saturated)
    if sat is not None and sat.size and sat.any():  # held inputs (not failures): share of samples per input
        share = sat.reshape(-1, sat.shape[-1]).mean(axis=0)
        lines.append("saturated (share of samples per input): " + ", ".join(f"u{i} {s:.1%}" for i, s in enumerate(share)))
    return "\n".join(lines + _stats_lines(tr))
