"""`LoopOptions`: the closed loop's less common choices, in one validated object.

`closed_loop`, `evaluate`, `tune`, `tuning_objective`, `sampled_stability` and `stability_chart`
take ``options=LoopOptions(...)``; the keywords users reach for first (``substeps``, ``throw``)
stay plain keywords of those functions.  The loop itself is docs/theory.md, section 5.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional

import jax
import numpy as np

from ._stepping import DEFAULT_DIVERGENCE, Divergence

__all__ = ["LoopOptions"]


def _concrete_number(x) -> bool:
    return not isinstance(x, jax.core.Tracer) and isinstance(x, (int, float, np.ndarray, np.generic, jax.Array))


@dataclasses.dataclass(frozen=True)
class LoopOptions:
    """Less common choices of the closed loop (docs/theory.md, section 5).

    Arguments:
        disturbance: optional deterministic generalised force d(t) -> (n,) on the plant.
        disturbance_std: standard deviation of a random generalised force, drawn per sample and
            held; scalar or (n,).  Nonzero needs a ``key`` (`closed_loop`) or per-task keys
            (`TaskSet.keys`).
        noise_std: standard deviation of measurement noise on q and qd (scalar or (n,)).
        divergence: the `Divergence` bounds on the state, the servo error and the constraint
            drift (default: derived from the start and the reference); a step beyond them is
            DIVERGED.  None: no test.
        delay: computational delay in samples, 0 or 1 (docs/theory.md, section 8): with 1 the
            input computed from the measurement at t[k] acts on [t[k+1], t[k+2]).
        unroll: control steps per iteration of the scan's loop (`jax.lax.scan(unroll=...)`):
            more lets XLA fuse across steps at a longer compile time; same results.
        remat: rematerialise each control step (`jax.checkpoint`): reverse-mode gradients then
            store only the carry per step, so gradient memory grows with the horizon by the carry
            size only; same results, the backward pass recomputes.
        save: "all" (every sample) or "final" (only the last sample, with the worst status of
            the run; no (N, ...) output memory).  `closed_loop` only.

    Raises:
        ValueError / TypeError naming the field, at construction.
    """

    disturbance: Optional[Callable] = None
    disturbance_std: Any = 0.0
    noise_std: Any = 0.0
    divergence: Optional[Divergence] = DEFAULT_DIVERGENCE
    delay: int = 0
    unroll: int = 1
    remat: bool = False
    save: str = "all"

    def __post_init__(self):
        where = "LoopOptions"
        if self.disturbance is not None and not callable(self.disturbance):
            raise TypeError(f"{where}: 'disturbance' must be a function d(t) -> (n,) or None, "
                            f"got {type(self.disturbance).__name__}")
        for name in ("disturbance_std", "noise_std"):
            v = getattr(self, name)
            if _concrete_number(v) and not (np.all(np.isfinite(np.asarray(v))) and np.all(np.asarray(v) >= 0)):
                raise ValueError(f"{where}: '{name}' must be finite and >= 0, got {v!r}")
        Divergence.of(self.divergence, where)
        if isinstance(self.delay, bool) or not isinstance(self.delay, (int, np.integer)) or int(self.delay) not in (0, 1):
            raise ValueError(f"{where}: 'delay' must be 0 or 1 (samples), got {self.delay!r}")
        if isinstance(self.unroll, bool) or not isinstance(self.unroll, (int, np.integer)) or int(self.unroll) < 1:
            raise ValueError(f"{where}: 'unroll' must be a positive integer, got {self.unroll!r}")
        if not isinstance(self.remat, (bool, np.bool_)):
            raise TypeError(f"{where}: 'remat' must be True or False, got {self.remat!r}")
        if self.save not in ("all", "final"):
            raise ValueError(f"{where}: 'save' must be 'all' or 'final', got {self.save!r}")

    @staticmethod
    def of(options: "LoopOptions | None", where: str) -> "LoopOptions":
        """`options` itself, `LoopOptions()` for None; TypeError naming `where` otherwise."""
        if options is None:
            return LoopOptions()
        if not isinstance(options, LoopOptions):
            raise TypeError(f"{where}: argument 'options' must be a jaxctc.LoopOptions, got {type(options).__name__}")
        return options

    @property
    def random(self) -> bool:
        """Whether the loop draws random numbers (a nonzero disturbance_std or noise_std; a traced
        value counts as nonzero)."""
        return not (_is_zero(self.disturbance_std) and _is_zero(self.noise_std))

    def only(self, allowed: tuple, where: str) -> "LoopOptions":
        """Self, after checking that every field outside `allowed` has its default (ValueError
        naming the field otherwise): for functions that use part of the options."""
        default = LoopOptions()
        for f in dataclasses.fields(self):
            if f.name not in allowed and not _same(getattr(self, f.name), getattr(default, f.name)):
                raise ValueError(f"{where}: LoopOptions.{f.name} is not used here (it takes only "
                                 f"{', '.join(allowed)}); leave it at its default")
        return self


def _is_zero(x) -> bool:
    return _concrete_number(x) and bool(np.all(np.asarray(x) == 0))


def _same(a, b) -> bool:
    if a is b:
        return True
    if _concrete_number(a) and _concrete_number(b):
        return np.shape(a) == np.shape(b) and bool(np.all(np.asarray(a) == np.asarray(b)))
    try:
        return bool(a == b)
    except Exception:  # noqa: BLE001 - arrays of another shape, tracers: not the default
        return False
