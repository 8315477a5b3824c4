"""Plots of trajectories, errors, batch results and mechanism drawings (matplotlib).

Every function builds a `matplotlib.figure.Figure` with the object-oriented API (an Agg canvas,
no pyplot, no display needed, never ``plt.show()``) and returns it; in a notebook the returned
figure displays itself, elsewhere call ``fig.savefig(path)``.  `figure` gives such an empty
Figure for your own plots.  matplotlib is imported lazily, on the first call, so
``import jaxctc`` does not pay for it.

- time histories: `plot_trajectory` (q, q', u, lam, errors of a `Trajectory`, labelled with
  the model's coordinate, input and constraint names and units, `Model.names` / `Model.units`),
  `plot_errors` (servo error sigma (3.3), named after `ServoConstraint.names`, and constraint
  error phi (3.2) of a `Trajectory`, log scale), `plot_servo_outputs` (reference and actual
  servo outputs of one or more Trajectories);
- batch views of a `jaxctc.BatchResult`: `plot_error_distribution`, `plot_status_counts`,
  `plot_error_vs_parameter`; of a `jaxctc.TuneResult` (`jaxctc.tune`): `plot_tuning`;
- mechanism drawings of natural-coordinate models (`jaxctc.natural.Drawing`, from
  ``example.mechanism.drawing()``): `draw_mechanism`, `plot_snapshots`, `animate` (GIF).
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from .._names import with_unit
from ._figure import _np, figure
from ._mechanism import animate, draw_mechanism, plot_snapshots
from ._servo import plot_servo_outputs

__all__ = [
    "figure",
    "plot_trajectory",
    "plot_errors",
    "plot_servo_outputs",
    "plot_error_distribution",
    "plot_status_counts",
    "plot_error_vs_parameter",
    "plot_tuning",
    "plot_stability_chart",
    "draw_mechanism",
    "plot_snapshots",
    "animate",
    "ERROR_FLOOR",
]

#: Errors are plotted as max(|e|, ERROR_FLOOR) on log axes (exact zeros would vanish).
ERROR_FLOOR = 1e-16

_TITLES = {
    "q": ("q", "coordinates q"),
    "qd": ("q'", "velocities q'"),
    "u": ("u", "inputs u"),
    "lam": ("λ", "multipliers λ"),
    "servo_error": ("σ", "servo error σ"),
    "constraint_error": ("φ", "constraint error φ"),
}


def _model_of(model):
    """Accept a `Model` or a `jaxctc.models.Example` (uses its .model)."""
    return getattr(model, "model", model) if not hasattr(model, "name_of") else model


def _servo_of(model, servo):
    """The task whose names and units label the servo errors: `servo`, else an Example's default task."""
    return servo if servo is not None else getattr(model, "servo", None)


def _names(model, kind: str, count: int) -> tuple[str, ...]:
    if model is None:
        return tuple(f"{kind}{i}" for i in range(count))
    names = tuple(_model_of(model).name_of(kind, count))
    if len(names) != count:  # names metadata does not match the data: fall back to indices
        return tuple(f"{kind}{i}" for i in range(count))
    return names


def _units(model, kind: str, count: int) -> tuple[str, ...]:
    unit_of = getattr(_model_of(model), "unit_of", None) if model is not None else None
    return tuple(unit_of(kind, count)) if unit_of is not None else ("",) * count


def _series(model, which: str, count: int, servo=None) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(legend names, units) of the columns of field `which`, from the model's (and the task's) names
    and units."""
    if which in ("q", "u"):
        return _names(model, which, count), _units(model, which, count)
    if which == "qd":
        return (tuple(f"{n}'" for n in _names(model, "q", count)),
                tuple(f"{u}/s" if u else "" for u in _units(model, "q", count)))
    if which in ("lam", "constraint_error"):
        sym = "λ" if which == "lam" else "φ"
        units = _units(model, "phi", count) if which == "constraint_error" else ("",) * count
        return tuple(f"{sym}[{n}]" for n in _names(model, "phi", count)), units
    if which == "servo_error":
        servo = _servo_of(model, servo)
        if servo is None or not hasattr(servo, "name_of"):
            return tuple(f"σ{i + 1}" for i in range(count)), ("",) * count
        names = tuple(servo.name_of(count))
        return (tuple(f"σ{n[5:]}" if n.startswith("sigma") and n[5:].isdigit() else n for n in names),
                tuple(servo.unit_of(count)))
    raise ValueError(f"unknown field {which!r}")


def _labels(model, which: str, count: int, servo=None) -> tuple[str, ...]:
    """Legend labels of the columns of field `which`, from the model's names."""
    return _series(model, which, count, servo)[0]


def _axis(long: str, names, units) -> tuple[str, list[str]]:
    """(y label, legend labels): one shared unit goes on the axis ("coordinates q [m]"), several
    on each legend entry ("x_C [m]", "alpha [rad]")."""
    shared = set(units)
    if len(shared) == 1:
        return with_unit(long, units[0] if units else ""), list(names)
    return long, [with_unit(n, u) for n, u in zip(names, units)]


def _require_trajectory(traj, where: str) -> None:
    if hasattr(traj, "trajectory") and hasattr(traj, "metrics"):
        raise TypeError(f"{where}: argument 'traj' must be a jaxctc.Trajectory, got a BatchResult; pass one of its "
                        "kept tasks, result.trajectory(i), or use the batch views (plot_error_distribution, ...)")
    if not hasattr(traj, "t") or not hasattr(traj, "q"):
        raise TypeError(f"{where}: argument 'traj' must be a jaxctc.Trajectory (simulate, closed_loop, "
                        f"inverse_dynamics, BatchResult.trajectory), got {type(traj).__name__}")


def _require_batch(result, where: str) -> None:
    if not hasattr(result, "metrics"):
        raise TypeError(f"{where}: argument 'result' must be a jaxctc.BatchResult (jaxctc.evaluate, jaxctc.load), "
                        f"got {type(result).__name__}" + ("; for one Trajectory use plot_errors / plot_trajectory"
                                                          if hasattr(result, "q") else ""))


def _result_unit(result) -> str:
    """The shared unit of a batch's servo errors (the command line stores "servo_units"), else ""."""
    units = set((getattr(result, "meta", None) or {}).get("servo_units") or ())
    return units.pop() if len(units) == 1 else ""


def _mark_failures(ax, t: np.ndarray, status) -> None:
    """Shade the samples whose status is not SUCCESS."""
    if status is None:
        return
    bad = np.asarray(status) != 0
    if not bad.any():
        return
    dt = np.diff(t).mean() if t.size > 1 else 1.0
    edges = np.flatnonzero(np.diff(np.concatenate([[0], bad.astype(int), [0]])))
    for a, b in zip(edges[::2], edges[1::2]):
        ax.axvspan(t[a], t[b - 1] + dt, color="tab:red", alpha=0.15, lw=0)
    ax.text(0.99, 0.02, f"{int(bad.sum())} failed steps", transform=ax.transAxes, ha="right",
            va="bottom", color="tab:red", fontsize=8)


def _finish(fig, axes, title):
    """Time axis label on the last of stacked axes, the title, a tight layout."""
    axes[-1].set_xlabel("time t [s]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_trajectory(traj, model=None, *, which: Sequence[str] = ("q", "u", "lam"), title: Optional[str] = None,
                    figsize=None, servo=None):
    """Time histories of a `jaxctc.Trajectory`, one panel per field.

    Arguments:
        traj: a `Trajectory` (of `simulate`, `closed_loop`, `inverse_dynamics` or
            `BatchResult.trajectory`).
        model: the `Model` (or `Example`) whose names label the curves: coordinates
            ``model.name_of("q", n)``, inputs ``name_of("u", l)``, multipliers after the
            constraints ``name_of("phi", m)``.  None: q0, q1, ...
        which: fields to plot, any of "q", "qd", "u", "lam", "servo_error", "constraint_error";
            fields with no columns (e.g. lam of an unconstrained model) are skipped.
        title: optional figure title.
        servo: the `ServoConstraint` whose names and units label "servo_error" (default: the
            Example's default task when `model` is an Example; else sigma1, ...).
    Returns:
        the `matplotlib.figure.Figure` (x axes: time t in s; legends: the model's names; the
        units of `Model.units` / `ServoConstraint.units` on the axis when shared, else on
        each legend entry, e.g. "x_tip [m]").
    """
    _require_trajectory(traj, "plot_trajectory")
    which = (which,) if isinstance(which, str) else tuple(which)
    t = _np(traj.t)
    panels = []
    for w in which:
        if w not in _TITLES:
            raise ValueError(f"plot_trajectory: unknown field {w!r}; choose from {list(_TITLES)}")
        if getattr(traj, w, None) is None:
            raise ValueError(f"plot_trajectory: {type(traj).__name__} has no field {w!r}")
        y = _np(getattr(traj, w))
        if y.ndim == 1:
            y = y[:, None]
        if y.shape[-1] > 0:
            panels.append((w, y))
    if not panels:
        raise ValueError(f"plot_trajectory: nothing to plot for which={which}")
    fig = figure(figsize or (7.5, 2.3 * len(panels) + 0.6))
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    status = getattr(traj, "status", None)
    for ax, (w, y) in zip(axes, panels):
        sym, long = _TITLES[w]
        ylabel, labels = _axis(long, *_series(model, w, y.shape[1], servo))
        for j, lab in enumerate(labels):
            ax.plot(t, y[:, j], label=lab, lw=1.4)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8, frameon=False)
        _mark_failures(ax, t, status)
    return _finish(fig, axes, title)


def plot_errors(rollout, model=None, *, title: Optional[str] = None, figsize=(7.5, 5.0), servo=None):
    """Servo error |sigma_i(q, t)| (3.3) and constraint error |phi_j(q, t)| (3.2) on a log scale.

    Arguments:
        rollout: a `Trajectory` (servo_error (N, l), constraint_error (N, m)); one of `simulate`
            without a task has no servo error columns.
        model: the `Model` / `Example` for the constraint names (None: phi0, ...).
        servo: the `ServoConstraint` whose names and units label the servo errors (default: an
            Example's default task; else sigma1, ...).
    Returns:
        the Figure: |error| floored at `ERROR_FLOOR`, time in s; failed steps shaded; legends
        the servo's and constraints' names, units on the axis (shared) or each entry.
    """
    _require_trajectory(rollout, "plot_errors")
    t = _np(rollout.t)
    se = np.abs(_np(rollout.servo_error)).reshape(t.shape[0], -1)
    ce = np.abs(_np(rollout.constraint_error)).reshape(t.shape[0], -1)
    fig = figure(figsize)
    axes = fig.subplots(2, 1, sharex=True)
    status = getattr(rollout, "status", None)
    for ax, e, w, long in ((axes[0], se, "servo_error", "|σ| servo error"),
                           (axes[1], ce, "constraint_error", "|φ| constraint error")):
        names, units = _series(model, w, e.shape[1], servo)
        ylabel, labels = _axis(long, [f"|{n}|" for n in names], units)
        for j, lab in enumerate(labels):
            ax.semilogy(t, np.maximum(np.where(np.isfinite(e[:, j]), e[:, j], np.nan), ERROR_FLOOR),
                        label=lab, lw=1.2)
        if e.shape[1] == 0:
            ax.text(0.5, 0.5, "no task" if w == "servo_error" else "no constraints", transform=ax.transAxes,
                    ha="center")
        else:
            ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8, frameon=False)
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
        _mark_failures(ax, t, status)
    return _finish(fig, axes, title)


# ------------------------------------------------------------------------------------------------
# Batch results


def _status_names():
    from .._status import Status

    return Status


def _log_bins(v: np.ndarray, bins: int) -> np.ndarray:
    v = v[np.isfinite(v) & (v > 0)]
    if v.size == 0:
        return np.logspace(-16, 0, bins + 1)
    lo, hi = np.log10(v.min()), np.log10(v.max())
    if hi - lo < 1e-6:
        lo, hi = lo - 0.5, hi + 0.5
    return np.logspace(lo, hi, bins + 1)


def plot_error_distribution(result, *, metrics: Sequence[str] = ("servo_rms", "servo_max"), bins: int = 30,
                            title: Optional[str] = None, figsize=(7.0, 3.6)):
    """Histograms (log-spaced bins) of per-task servo error metrics of a `jaxctc.BatchResult`.

    Arguments:
        result: a `BatchResult` (``jaxctc.evaluate``); only tasks whose status is SUCCESS enter
            the histogram, the failed ones are counted in the legend.
        metrics: metric names (default RMS and max over time of |sigma|, in the task's units).
        bins: number of bins.
    Returns:
        the Figure.
    """
    _require_batch(result, "plot_error_distribution")
    metrics = [m for m in ((metrics,) if isinstance(metrics, str) else metrics) if m in result.metrics]
    if not metrics:
        raise ValueError(f"plot_error_distribution: none of the metrics is in the result ({sorted(result.metrics)})")
    ok = np.asarray(result.ok)
    values = [np.asarray(result.metrics[m], np.float64)[ok] for m in metrics]
    edges = _log_bins(np.concatenate(values) if values else np.zeros(0), bins)
    fig = figure(figsize)
    ax = fig.subplots()
    for m, v in zip(metrics, values):
        v = np.maximum(v[np.isfinite(v)], ERROR_FLOOR)
        med = np.median(v) if v.size else np.nan
        ax.hist(v, bins=edges, alpha=0.55, label=f"{m} (median {med:.2e})")
    ax.set_xscale("log")
    ax.set_xlabel(with_unit("servo error |σ|", _result_unit(result)) if _result_unit(result)
                  else "servo error |σ| (task units)")
    ax.set_ylabel("number of tasks")
    n_bad = int((~ok).sum())
    ax.set_title(title or f"{len(result)} tasks, {ok.sum()} successful" + (f", {n_bad} failed (not shown)" if n_bad else ""))
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    return fig


def plot_status_counts(result, *, title: Optional[str] = None, figsize=(7.0, 3.2)):
    """Bar chart of the number of tasks per worst-step status (every `jaxctc.Status` name shown).

    Arguments:
        result: a `BatchResult` (or a (B,) array of status codes).
    Returns:
        the Figure.
    """
    Status = _status_names()
    status = np.asarray(result.status if hasattr(result, "status") else result)
    names = [s.name for s in Status]
    counts = [int(np.sum(status == int(s))) for s in Status]
    fig = figure(figsize)
    ax = fig.subplots()
    colors = ["tab:green" if s == Status.SUCCESS else "tab:red" for s in Status]
    bars = ax.bar(range(len(names)), counts, color=colors)
    for b, c in zip(bars, counts):
        ax.text(b.get_x() + b.get_width() / 2, b.get_height(), str(c), ha="center", va="bottom", fontsize=9)
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels(names, rotation=20, fontsize=8)
    ax.set_ylabel("number of tasks")
    ax.set_title(title or f"status of {status.size} tasks")
    ax.set_ylim(0, max(counts + [1]) * 1.15)
    fig.tight_layout()
    return fig


def plot_error_vs_parameter(result, values, name: str, *, metric: str = "servo_rms", values2=None,
                            name2: Optional[str] = None, bins: int = 10, title: Optional[str] = None,
                            figsize=None):
    """Per-task error against a task parameter: a scatter, or with `values2` a 2-D heat map.

    Arguments:
        result: a `BatchResult`.
        values: (B,) the parameter of each task (e.g. ``tasks.servo_params["target"][:, 0]``).
        name: its label (with units).
        metric: the metric on the y axis (log scale; default "servo_rms").
        values2, name2: optional second parameter: then a second panel shows the median metric
            over a bins x bins grid of (values, values2) (empty cells blank) with the tasks on top.
        bins: heat-map bins per axis.
    Returns:
        the Figure; failed tasks are drawn as red crosses at the top of the scatter.
    """
    _require_batch(result, "plot_error_vs_parameter")
    x = np.asarray(values, np.float64).reshape(-1)
    y = np.asarray(result.metrics[metric], np.float64).reshape(len(result), -1)
    y = np.sqrt(np.sum(y**2, axis=1)) if y.shape[1] > 1 else y[:, 0]
    if x.shape[0] != y.shape[0]:
        raise ValueError(f"plot_error_vs_parameter: {x.shape[0]} values for {y.shape[0]} tasks")
    ok = np.asarray(result.ok) & np.isfinite(y)
    two = values2 is not None
    fig = figure(figsize or ((11.0, 4.0) if two else (6.5, 4.0)))
    axes = fig.subplots(1, 2 if two else 1, squeeze=False)[0]
    ax = axes[0]
    yy = np.maximum(y, ERROR_FLOOR)
    ax.scatter(x[ok], yy[ok], s=14, alpha=0.7, label="successful")
    if (~ok).any():
        top = yy[ok].max() * 3 if ok.any() else 1.0
        ax.scatter(x[~ok], np.full((~ok).sum(), top), marker="x", color="tab:red", label="failed")
        ax.legend(fontsize=8)
    ax.set_yscale("log")
    ax.set_xlabel(name)
    ax.set_ylabel(with_unit(metric, _result_unit(result)) if metric.startswith("servo_") else metric)
    ax.grid(True, which="both", alpha=0.3)
    if two:
        x2 = np.asarray(values2, np.float64).reshape(-1)
        ax2 = axes[1]
        ex = np.linspace(x.min(), x.max(), bins + 1)
        ey = np.linspace(x2.min(), x2.max(), bins + 1)
        grid = np.full((bins, bins), np.nan)
        ix = np.clip(np.searchsorted(ex, x, side="right") - 1, 0, bins - 1)
        iy = np.clip(np.searchsorted(ey, x2, side="right") - 1, 0, bins - 1)
        for a in range(bins):
            for b in range(bins):
                sel = ok & (ix == a) & (iy == b)
                if sel.any():
                    grid[b, a] = np.log10(np.median(yy[sel]))
        im = ax2.pcolormesh(ex, ey, np.ma.masked_invalid(grid), cmap="viridis", shading="flat")
        fig.colorbar(im, ax=ax2, label=f"log10 median {metric}")
        ax2.scatter(x[ok], x2[ok], s=4, color="k", alpha=0.4)
        if (~ok).any():
            ax2.scatter(x[~ok], x2[~ok], marker="x", color="tab:red", s=20)
        ax2.set_xlabel(name)
        ax2.set_ylabel(name2 or "parameter 2")
    fig.suptitle(title or f"{metric} of {len(result)} tasks")
    fig.tight_layout()
    return fig


def plot_tuning(result, *, title: Optional[str] = None, figsize=(7.0, 3.6)):
    """Loss curves of a `jaxctc.TuneResult` (`jaxctc.tune`): train loss per step and validation loss.

    Arguments:
        result: a `TuneResult` (loss_history, val_steps, val_history, gains, initial_gains).
    Returns:
        the Figure (log y axis; the title lists the initial and tuned gains).
    """
    fig = figure(figsize)
    ax = fig.subplots()
    lh = np.asarray(result.loss_history, np.float64)
    ax.semilogy(np.arange(lh.size), np.maximum(lh, ERROR_FLOOR), "o-", ms=3, label="train (batch mean)")
    vs, vh = np.asarray(result.val_steps), np.asarray(result.val_history, np.float64)
    if vh.size:
        ax.semilogy(vs, np.maximum(vh, ERROR_FLOOR), "s--", ms=6, label="validation (held out)")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("loss")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)

    def fmt(d):
        return ", ".join(f"{k.split('.')[-1]} {np.asarray(v).ravel()[0]:.3g}" for k, v in d.items())

    ax.set_title(title or f"{fmt(result.initial_gains)}  ->  {fmt(result.gains)}", fontsize=9)
    fig.tight_layout()
    return fig




def plot_stability_chart(chart, *, ax=None, points=None, title: Optional[str] = None, vmax: float = 2.0,
                         figsize=(5.6, 4.4)):
    """Filled contours of the spectral radius of a `jaxctc.StabilityChart` (`jaxctc.stability_chart`)
    with the stable region (radius < 1) hatched and its boundary (radius = 1) drawn; colours
    diverge at radius 1 (blue below, red above, each side scaled to its own range).

    Arguments:
        chart: a `StabilityChart`; rows (first grid name) on the x axis, columns on the y axis.
        ax: draw into these axes (then the figure is ax.figure); default a new figure.
        points: optional {label: (x, y)} markers (e.g. a tuned gain pair).
        vmax: colour scale clipped at this radius.
    Returns:
        the Figure.
    """
    if ax is None:
        fig = figure(figsize)
        ax = fig.subplots()
    else:
        fig = ax.figure
    from matplotlib.colors import TwoSlopeNorm

    x, y = (np.asarray(a, np.float64) for a in chart.axes)
    r = np.asarray(chart.spectral_radius, np.float64).T  # (len(y), len(x))
    # diverging colours centred at radius 1 (blue: stable, red: unstable), each side on its own
    # range, so a nearly marginal chart (undamped zero dynamics) still shows its structure
    lo = min(float(np.nanmin(r)), 1.0 - 1e-9)
    hi = max(min(float(np.nanmax(r)), vmax), 1.0 + 1e-9)
    levels = np.unique(np.concatenate([np.linspace(lo, 1.0, 11), np.linspace(1.0, hi, 11)]))
    cs = ax.contourf(x, y, np.clip(r, lo, hi), levels=levels, cmap="RdBu_r", norm=TwoSlopeNorm(1.0, lo, hi))
    cb = fig.colorbar(cs, ax=ax, label="spectral radius of the one-sample map")
    cb.set_ticks([lo, 1.0, hi])
    if np.any(r < 1.0):
        ax.contourf(x, y, (r < 1.0).astype(float), levels=[0.5, 1.5], colors="none", hatches=["//"])
    if np.nanmin(r) < 1.0 < np.nanmax(r):
        ax.contour(x, y, r, levels=[1.0], colors="k", linewidths=1.5)
    for i, (label, (px, py)) in enumerate((points or {}).items()):
        ax.plot([px], [py], ("o", "*", "s", "D")[i % 4], color=("k", "r", "m", "c")[i % 4], ms=9 if i % 4 else 7,
                mec="w", label=label)
    if points:
        ax.legend(fontsize=8, loc="upper right")
    ax.set_xlabel(chart.names[0])
    ax.set_ylabel(chart.names[1])
    dt = "" if chart.dt is None else f"dt = {chart.dt:g} s, "
    ax.set_title(title or f"{dt}delay {chart.delay}: stable where hatched (radius < 1)", fontsize=9)
    fig.tight_layout()
    return fig
