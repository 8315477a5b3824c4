"""Reference against actual servo outputs for `jaxctc.plot`: `plot_servo_outputs`.  Re-exported by
`jaxctc.plot`; see its docstring."""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from .._names import with_unit
from ._figure import _np, figure

__all__ = ["plot_servo_outputs"]


def _curves(s, tj, qj):
    """(reference, actual) (N, l) of servo `s` along (t, q); see `_outputs`."""
    import jax

    fn = s.fn
    if s.kind == "output" and hasattr(fn, "h"):
        return jax.vmap(lambda tt: fn.p(tt, s.params))(tj), jax.vmap(lambda qq: fn.h(qq, s.params))(qj)
    if s.kind == "coordinates" and s.Sc is not None:
        return jax.vmap(lambda tt: fn.qc_ref(tt, s.params))(tj), qj @ s.Sc
    sig = jax.vmap(s)(qj, tj)
    shift = s(qj[0], tj[0]) - jax.vmap(lambda tt: s(qj[0], tt))(tj)
    return shift, shift + sig


_CURVES = None  # jax.jit(_curves), made on first use (importing jaxctc.plot does not import jax)


def _outputs(servo, params, t: np.ndarray, q: np.ndarray):
    """(reference (N, l), actual (N, l), absolute?) along one trajectory, one compiled program per
    servo and shapes (every kept task of a batch shares it).

    Output form sigma = h(q) - p(t): p(t) and h(q(t)).  Coordinate form: qc_ref(t) and Sc^T q(t).
    General form: the change from the start, p(t) - p(0) = sigma(q0, 0) - sigma(q0, t) and
    p(t) - p(0) + sigma(q(t), t) (exact for every sigma of the form h(q) - p(t))."""
    global _CURVES
    import jax

    if _CURVES is None:
        _CURVES = jax.jit(_curves)
    s = servo.replace(params=params) if params is not None else servo
    ref, act = _CURVES(s, t, q)
    absolute = (s.kind == "output" and hasattr(s.fn, "h")) or (s.kind == "coordinates" and s.Sc is not None)
    return np.asarray(ref), np.asarray(act), absolute


def plot_servo_outputs(trajs, servo, params=None, *, labels: Optional[Sequence[str]] = None,
                       title: Optional[str] = None, figsize=None):
    """Reference (dashed) and actual (solid) servo outputs over time, one panel per
    servo-constraint, for one or more trajectories.

    Arguments:
        trajs: a `jaxctc.Trajectory` (simulate, closed_loop, inverse_dynamics,
            `BatchResult.trajectory(i)`) or a sequence of them.
        servo: the task (`jaxctc.ServoConstraint`) they follow; its `names` / `units` label the
            panels ("x_tip [m]", default sigma1, ...).
        params: the servo params of each trajectory (a sequence as long as `trajs`, e.g. the
            sampled tasks' ``tasks.task(i)["servo_params"]``), or one params for all, or None
            (the servo's own).
        labels: legend names of the trajectories (default "task 0", ...).
    Returns:
        the Figure.  Output form: p(t) and h(q(t)); coordinate form: q_c^d(t) and Sc^T q(t);
        a general sigma(q, t): the change of the reference from its start, p(t) - p(0) =
        sigma(q(0), 0) - sigma(q(0), t), and of the output, the same plus sigma(q(t), t)
        (exact for every sigma of the form h(q) - p(t)).
    """
    if hasattr(trajs, "t"):
        trajs = [trajs]
    trajs = list(trajs)
    if not trajs or not all(hasattr(r, "t") and hasattr(r, "q") for r in trajs):
        raise TypeError("plot_servo_outputs: argument 'trajs' must be a jaxctc.Trajectory or a non-empty sequence of "
                        f"them, got {trajs!r:.80}")
    if not (isinstance(params, (list, tuple)) and len(params) == len(trajs)):
        params = [params] * len(trajs)
    labels = list(labels) if labels is not None else [f"task {i}" for i in range(len(trajs))]
    curves = [_outputs(servo, p, _np(r.t), _np(r.q)) for r, p in zip(trajs, params)]
    l = curves[0][0].shape[1]
    names, units = servo.name_of(l), servo.unit_of(l)
    fig = figure(figsize or (7.5, 1.9 * l + 0.9))
    axes = fig.subplots(l, 1, sharex=True, squeeze=False)[:, 0]
    for k, (r, (ref, act, absolute), lab) in enumerate(zip(trajs, curves, labels)):
        t = _np(r.t)
        for i, ax in enumerate(axes):
            ax.plot(t, ref[:, i], ls="--", lw=1.0, color=f"C{k % 10}", label=f"{lab} reference" if i == 0 else None)
            ax.plot(t, act[:, i], lw=1.4, color=f"C{k % 10}", alpha=0.8, label=f"{lab} actual" if i == 0 else None)
    for i, ax in enumerate(axes):
        name = names[i] if curves[0][2] else f"Δ{names[i]}"
        ax.set_ylabel(with_unit(name, units[i]), fontsize=9)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2, loc="best")
    axes[-1].set_xlabel("time t [s]")
    fig.suptitle(title or ("servo outputs: reference (dashed) and actual (solid)" if curves[0][2] else
                           "servo outputs, change from t = 0: reference (dashed) and actual (solid)"), fontsize=10)
    fig.tight_layout()
    return fig
