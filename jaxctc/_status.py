"""Solver status codes shared by every solver, and the `throw=True` machinery.

Inside `jax.jit` no Python `if` may look at a traced value, so every solver returns an integer
status array alongside its result.  `raise_on_failure` turns a failed status into a Python
exception: `SolverError` directly when the status is concrete (jaxctc's entry points called
eagerly), and through `jax.debug.callback` when it is traced (inside a `jax.jit` or `jax.vmap` of
the user's).  There the error is raised when the result is waited for (``block_until_ready``,
reading a value): XLA wraps it into `jax.errors.JaxRuntimeError`, whose message is the
`SolverError`'s (status, task, first failing step).  Dispatch stays asynchronous.
"""

from __future__ import annotations

import enum
from typing import Callable, Sequence

import jax
import numpy as np


__all__ = ["Status", "SolverError", "raise_on_failure"]


class Status(enum.IntEnum):
    """Per-step / per-trajectory solver outcome.  0 is success; larger is worse.

    Codes are ordered by severity: combining several steps with ``max`` gives the worst.
    DIVERGED is the worst: a run that blew up usually ends NONFINITE, and the divergence is the
    cause (its first step is the one `first_failure` and `SolverError` name).
    """

    SUCCESS = 0
    NOT_CONVERGED = 1  # Newton hit its iteration bound before the scaled residual tolerance
    SINGULAR = 2  # a linear system was (numerically) singular: redundant constraints, bad guess
    TANGENTIAL = 3  # acceleration-level CTC impossible: sigma_q N H singular (docs/theory.md, section 4A)
    INCONSISTENT = 4  # initial conditions violate, or could not be projected onto, phi = 0, phi' = 0
    NONFINITE = 5  # NaN or inf appeared in the state, the input or the residual
    ACCURACY_LOST = 6  # the estimated round-off-induced input error exceeds rtol (section 4B)
    DIVERGED = 7  # the state, servo error or constraint drift left its bound (`jaxctc.Divergence`)

    @property
    def explanation(self) -> str:
        return _EXPLANATIONS[self]


_EXPLANATIONS = {
    Status.SUCCESS: "success",
    Status.NOT_CONVERGED: (
        "Newton did not reach its scaled-residual tolerance within max_iter iterations; "
        "reduce the step, raise max_iter, or check that the task is reachable"
    ),
    Status.SINGULAR: (
        "a linear system was numerically singular (redundant constraints, a mass matrix M(q) that is "
        "singular or indefinite at that state, a degenerate configuration, or a first guess that leaves "
        "an unknown out of every equation)"
    ),
    Status.TANGENTIAL: (
        "the coupling matrix sigma_q N H is singular (tangential realisation): the "
        "acceleration-level method cannot produce the input; use method=jaxctc.DerivativeArray() "
        "(controller jaxctc.DerivativeArrayCTC) or method=jaxctc.Discretization() (controller "
        "jaxctc.DiscretizationCTC); unless the mass matrix M(q) became singular there (then N is not "
        "defined: check mass(q, params) at that state)"
    ),
    Status.INCONSISTENT: (
        "the initial state violates the geometric constraints phi = 0, phi' = 0 (a batch task's start "
        "beyond 1e-6), or could not be projected onto them; project it with "
        "jaxctc.consistent_initial_conditions"
    ),
    Status.NONFINITE: "a NaN or inf appeared in the state, input or residual",
    Status.ACCURACY_LOST: (
        "the estimated error of the inputs caused by round-off in the sampled task (amplified "
        "about 2^r / h^r by the discretisation, docs/theory.md section 4B) exceeds rtol; use a "
        "larger step, a smoother task function, or method=jaxctc.DerivativeArray() (controller "
        "jaxctc.DerivativeArrayCTC)"
    ),
    Status.DIVERGED: (
        "the run diverged: the state, the servo error or the geometric constraint drift left the "
        "bound derived from the task's scale (jaxctc.Divergence, docs/theory.md section 5); use a "
        "smaller sample time or more substeps, gentler gains, or pass options=LoopOptions(divergence=Divergence(...)) "
        "with other bounds (None disables the check)"
    ),
}


class SolverError(RuntimeError):
    """Raised by solvers called with `throw=True` when a step fails."""

    def __init__(self, message: str, status: Status, index: tuple[int, ...] | None = None):
        super().__init__(message)
        self.status = status
        self.index = index


def _message(status: np.ndarray, what: str, axis_names: Sequence[str], note=None) -> tuple[str, Status, tuple]:
    status = np.asarray(status)
    bad = np.argwhere(status != 0)
    first = tuple(int(i) for i in bad[0])
    code = Status(int(status[first]))
    where = ", ".join(f"{name} {i}" for name, i in zip(axis_names, first)) or "the solve"
    counts = {Status(int(c)).name: int(np.sum(status == c)) for c in np.unique(status[status != 0])}
    msg = (
        f"{what} failed at {where}: {code.name} ({code.explanation}). "
        f"Failed entries by status: {counts} of {status.size}. "
        f"Pass throw=False to get the result with per-step status codes instead."
    )
    if note is not None:
        msg += note(first)
    return msg, code, first


def raise_on_failure(status: jax.Array, what: str, axis_names: Sequence[str] = ("step",),
                     note: Callable | None = None) -> None:
    """Raise `SolverError` if any entry of `status` is not `Status.SUCCESS`.

    Arguments:
        status: integer status array (any shape; its axes are named by `axis_names`).
        what: the solver's name, used in the message.
        axis_names: names of the axes of `status`, e.g. ("task", "step").
        note: optional ``note(index) -> str`` appended to the message of a concrete status
            (index: the first failing entry), e.g. a diagnosis of the state there.
    """

    traced = isinstance(status, jax.core.Tracer)  # the note reads concrete states only

    def check(s):
        s = np.asarray(s)
        if np.any(s != 0):
            names = tuple(axis_names)
            extra = s.ndim - len(names)  # leading axes of the caller's vmap: the tasks
            if extra > 0:
                names = (("task",) if extra == 1 else tuple(f"task axis {i}" for i in range(extra))) + names
            msg, code, idx = _message(s, what, names, None if extra > 0 or traced else note)
            raise SolverError(msg, code, idx)

    if isinstance(status, jax.core.Tracer):

        _batched_callback(check)(status)
    else:
        check(status)


def _batched_callback(fn: Callable) -> Callable:
    """``s -> jax.debug.callback(fn, s)``, called once with the whole batch under `jax.vmap`
    (the batch as extra leading axes of s).  A plain debug callback is unrolled by vmap into
    one callback per batch member: B host calls per run, and B callback operations in the
    compiled program (slow to compile and to run for large batches; bench/NOTES.md)."""

    @jax.custom_batching.custom_vmap
    def call(s):
        jax.debug.callback(fn, s)
        return s

    @call.def_vmap
    def _rule(axis_size, in_batched, s):
        if not in_batched[0]:
            s = jax.numpy.broadcast_to(s, (axis_size,) + s.shape)
        call(s)  # batch axis first
        return s, True

    return call
