"""Plots of trajectories, errors, batch results and mechanism drawings (matplotlib).

Every function builds a `matplotlib.figure.Figure` with the object-oriented API (an Agg canvas,
no pyplot, no display needed, never ``plt.show()``) and returns it; in a notebook the returned
figure displays itself, elsewhere call ``fig.savefig(path)``.  `figure` gives such an empty
Figure for your own plots.  matplotlib is imported lazily, on the first call, so
``import jaxctc`` does not pay for it.

- time histories: `plot_trajectory` (q, q', u, lam of a `Trajectory` or `Rollout`, labelled with
  the model's coordinate, input and constraint names), `plot_errors` (servo error sigma (3.3) and
  constraint error phi (3.2) of a `Rollout`, log scale);
- batch views of a `jaxctc.BatchResult`: `plot_error_distribution`, `plot_status_counts`,
  `plot_error_vs_parameter`; of a `jaxctc.TuneResult` (`jaxctc.tune`): `plot_tuning`;
- mechanism drawings of natural-coordinate models (`jaxctc.natural.Drawing`, from
  ``example.mechanism.drawing()``): `draw_mechanism`, `plot_snapshots`, `animate` (GIF).
"""

from __future__ import annotations

import os
from typing import Any, Optional, Sequence

import numpy as np

__all__ = [
    "figure",
    "plot_trajectory",
    "plot_errors",
    "plot_error_distribution",
    "plot_status_counts",
    "plot_error_vs_parameter",
    "plot_tuning",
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


def figure(figsize=(7.0, 4.0), **kwargs):
    """An empty `matplotlib.figure.Figure` with an Agg canvas attached, without pyplot: savefig,
    animation and notebook display all work.  Keyword arguments go to `Figure`; add axes with
    ``fig.subplots()``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, **kwargs)
    FigureCanvasAgg(fig)
    return fig


def _model_of(model):
    """Accept a `Model` or a `jaxctc.models.Example` (uses its .model)."""
    return getattr(model, "model", model) if not hasattr(model, "name_of") else model


def _names(model, kind: str, count: int) -> tuple[str, ...]:
    if model is None:
        return tuple(f"{kind}{i}" for i in range(count))
    names = tuple(_model_of(model).name_of(kind, count))
    if len(names) != count:  # names metadata does not match the data: fall back to indices
        return tuple(f"{kind}{i}" for i in range(count))
    return names


def _labels(model, which: str, count: int) -> tuple[str, ...]:
    """Legend labels of the columns of field `which`, from the model's names."""
    if which == "q":
        return _names(model, "q", count)
    if which == "qd":
        return tuple(f"{n}'" for n in _names(model, "q", count))
    if which == "u":
        return _names(model, "u", count)
    if which in ("lam", "constraint_error"):
        sym = "λ" if which == "lam" else "φ"
        return tuple(f"{sym}[{n}]" for n in _names(model, "phi", count))
    if which == "servo_error":
        # one servo-constraint per input: name them after the input they are paired with
        return tuple(f"σ{i + 1}" for i in range(count))
    raise ValueError(f"unknown field {which!r}")


def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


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


def plot_trajectory(traj, model=None, *, which: Sequence[str] = ("q", "u", "lam"), title: Optional[str] = None,
                    figsize=None):
    """Time histories of a `jaxctc.Trajectory` or `jaxctc.Rollout`, one panel per field.

    Arguments:
        traj: a `Trajectory` (t, q, qd, u, lam, status) or `Rollout` (also servo_error,
            constraint_error).
        model: the `Model` (or `Example`) whose names label the curves: coordinates
            ``model.name_of("q", n)``, inputs ``name_of("u", l)``, multipliers after the
            constraints ``name_of("phi", m)``.  None: q0, q1, ...
        which: fields to plot, any of "q", "qd", "u", "lam", "servo_error", "constraint_error";
            fields with no columns (e.g. lam of an unconstrained model) are skipped.
        title: optional figure title.
    Returns:
        the `matplotlib.figure.Figure` (x axes: time t in s; legends: the model's names).
    """
    which = (which,) if isinstance(which, str) else tuple(which)
    t = _np(traj.t)
    panels = []
    for w in which:
        if w not in _TITLES:
            raise ValueError(f"plot_trajectory: unknown field {w!r}; choose from {list(_TITLES)}")
        if not hasattr(traj, w):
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
        for j, lab in enumerate(_labels(model, w, y.shape[1])):
            ax.plot(t, y[:, j], label=lab, lw=1.4)
        ax.set_ylabel(long)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8, frameon=False)
        _mark_failures(ax, t, status)
    axes[-1].set_xlabel("time t [s]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_errors(rollout, model=None, *, title: Optional[str] = None, figsize=(7.5, 5.0)):
    """Servo error |sigma_i(q, t)| (3.3) and constraint error |phi_j(q, t)| (3.2) on a log scale.

    Arguments:
        rollout: a `Rollout` (servo_error (N, l), constraint_error (N, m)); a `Trajectory` has no
            error fields (compute them with the servo and model yourself).
        model: the `Model` / `Example` for the constraint names (None: phi0, ...).
    Returns:
        the Figure: |error| floored at `ERROR_FLOOR`, time in s; failed steps shaded.
    """
    t = _np(rollout.t)
    se = np.abs(_np(rollout.servo_error)).reshape(t.shape[0], -1)
    ce = np.abs(_np(rollout.constraint_error)).reshape(t.shape[0], -1)
    fig = figure(figsize)
    axes = fig.subplots(2, 1, sharex=True)
    status = getattr(rollout, "status", None)
    for ax, e, w, long in ((axes[0], se, "servo_error", "|σ| servo error"),
                           (axes[1], ce, "constraint_error", "|φ| constraint error")):
        for j, lab in enumerate(_labels(model, w, e.shape[1])):
            ax.semilogy(t, np.maximum(np.where(np.isfinite(e[:, j]), e[:, j], np.nan), ERROR_FLOOR),
                        label=f"|{lab}|", lw=1.2)
        if e.shape[1] == 0:
            ax.text(0.5, 0.5, "no constraints", transform=ax.transAxes, ha="center")
        else:
            ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8, frameon=False)
        ax.set_ylabel(long)
        ax.grid(True, which="both", alpha=0.3)
        _mark_failures(ax, t, status)
    axes[-1].set_xlabel("time t [s]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


# ------------------------------------------------------------------------------------------------
# Batch results


def _status_names():
    from ._status import Status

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
    ax.set_xlabel("servo error |σ| (task units)")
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
    ax.set_ylabel(metric)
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


# ------------------------------------------------------------------------------------------------
# Mechanism drawings (natural-coordinate models)


def _positions(drawing, q, params) -> dict[str, np.ndarray]:
    return {k: _np(v) for k, v in drawing.positions(np.asarray(q), params).items()}


def _extent(drawing, qs: np.ndarray, params, margin: float = 0.15):
    """Axis limits covering every point over all configurations qs (K, n)."""
    qs = np.asarray(qs, np.float64).reshape(-1, np.shape(qs)[-1])
    P = np.concatenate([np.broadcast_to(_np(v), (qs.shape[0], 2))
                        for v in drawing.positions(qs, params).values()], axis=0)
    lo, hi = P.min(axis=0), P.max(axis=0)
    span = max(float((hi - lo).max()), 1e-3)
    c = 0.5 * (lo + hi)
    half = 0.5 * span + margin * span
    return (c[0] - half, c[0] + half), (c[1] - half, c[1] + half)


def _input_value(u, i):
    if u is None:
        return None
    u = np.asarray(u, np.float64).reshape(-1)
    return float(u[i]) if i < u.size else None


def draw_mechanism(ax, drawing, q, params, *, u=None, force_scale: Optional[float] = None, labels: bool = True,
                   limits=None, trace: Optional[np.ndarray] = None, title: Optional[str] = None):
    """Draw a natural-coordinate mechanism at configuration q.

    Points as dots (fixed points as black squares, point masses larger), bars as thick lines,
    massless rigid links as medium lines, cables as thin lines (their line width grows with the
    tension when u is given), springs dotted, sliders as dashed rails, thrusters / point forces as
    arrows (length proportional to the input when u is given), torques as a circular marker.

    Arguments:
        ax: a matplotlib Axes, or None (a new Figure with one Axes).
        drawing: a `jaxctc.natural.Drawing` (``example.mechanism.drawing()``).
        q: (n,) configuration; params: the model params (fixed points, force directions).
        u: optional (l,) inputs (scales the force arrows and cable widths).
        force_scale: metres of arrow per unit of input (default: a fixed fraction of the drawing
            size when u is None, else chosen from |u|).
        labels: write the point names.
        limits: ((xmin, xmax), (zmin, zmax)); default from q.
        trace: optional (K, n) configurations: the paths of the free points are drawn faintly.
    Returns:
        the Figure holding ax.
    """
    if ax is None:
        fig = figure((5.0, 5.0))
        ax = fig.subplots()
    q = np.asarray(q, np.float64)
    pos = _positions(drawing, q, params)
    (x0, x1), (z0, z1) = limits if limits is not None else _extent(drawing, q[None], params)
    size = max(x1 - x0, z1 - z0)
    if trace is not None:
        tr = np.asarray(trace, np.float64)
        for p in drawing.points:
            if p.index is not None:
                ax.plot(tr[:, p.index], tr[:, p.index + 1], color="0.7", lw=0.8, zorder=1)
    for s in drawing.sliders:
        ax_ = _np(params[f"axis_{s.name}"])
        ax_ = ax_ / np.linalg.norm(ax_)
        o = _np(params[f"origin_{s.name}"])
        a = np.array([o - 10 * size * ax_, o + 10 * size * ax_])
        ax.plot(a[:, 0], a[:, 1], "--", color="0.4", lw=1.0, zorder=1)
    for b in drawing.bars:
        r1, r2 = pos[b.p1], pos[b.p2]
        ax.plot([r1[0], r2[0]], [r1[1], r2[1]], "-", color="tab:blue", lw=6, solid_capstyle="round", zorder=3)
    for dspec in drawing.distances:
        r1, r2 = pos[dspec.p1], pos[dspec.p2]
        ax.plot([r1[0], r2[0]], [r1[1], r2[1]], "-", color="tab:gray", lw=2.5, zorder=2)
    for s in drawing.springs:
        r1, r2 = pos[s.p1], pos[s.p2]
        ax.plot([r1[0], r2[0]], [r1[1], r2[1]], ":", color="tab:green", lw=2, zorder=2)
    for dm in drawing.dampers:
        r1, r2 = pos[dm.p1], pos[dm.p2]
        ax.plot([r1[0], r2[0]], [r1[1], r2[1]], "-.", color="tab:olive", lw=1.5, zorder=2)
    uu = None if u is None else np.asarray(u, np.float64).reshape(-1)
    umax = float(np.max(np.abs(uu))) if uu is not None and uu.size and np.all(np.isfinite(uu)) else 0.0
    for c in drawing.cables:
        r1, r2 = pos[c.p1], pos[c.p2]
        val = _input_value(uu, c.input_index)
        lw = 1.0 if val is None or umax == 0 else 0.6 + 2.0 * abs(val) / umax
        ax.plot([r1[0], r2[0]], [r1[1], r2[1]], "-", color="tab:brown", lw=lw, zorder=2,
                label=None)
    for f in drawing.forces:
        rp, d = (_np(v) for v in drawing.force_geometry(f.name, q, params))
        val = _input_value(uu, f.input_index)
        if val is None:
            length = 0.15 * size if force_scale is None else force_scale
        else:
            scale = force_scale if force_scale is not None else (0.25 * size / umax if umax > 0 else 0.0)
            length = val * scale
        if abs(length) > 1e-9 * size:
            ax.annotate("", xy=rp + length * d, xytext=rp, zorder=5,
                        arrowprops=dict(arrowstyle="-|>", color="tab:red", lw=1.8))
        if labels:
            ax.text(*(rp + 0.5 * length * d + 0.03 * size), f.name, color="tab:red", fontsize=7)
    for tq in drawing.torques:
        b = next(bb for bb in drawing.bars if bb.name == tq.bar)
        r = pos[b.p1]
        ax.plot([r[0]], [r[1]], marker=r"$\circlearrowleft$", ms=16, color="tab:purple", zorder=5)
    for p in drawing.points:
        r = pos[p.name]
        if p.index is None:
            ax.plot([r[0]], [r[1]], "s", color="k", ms=8, zorder=6)
        else:
            big = p.name in drawing.point_masses
            ax.plot([r[0]], [r[1]], "o", color="tab:orange" if big else "w", mec="k", ms=9 if big else 6, zorder=6)
        if labels:
            ax.text(r[0] + 0.02 * size, r[1] + 0.02 * size, p.name, fontsize=7, zorder=7)
    ax.set_xlim(x0, x1)
    ax.set_ylim(z0, z1)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    if title:
        ax.set_title(title, fontsize=9)
    return ax.figure


def _frames(traj, n: int) -> np.ndarray:
    N = np.asarray(traj.t).shape[0]
    return np.unique(np.linspace(0, N - 1, max(int(n), 1)).round().astype(int))


def plot_snapshots(drawing, traj, params, n: int = 6, *, labels: bool = False, show_inputs: bool = True,
                   title: Optional[str] = None, figsize=None):
    """A strip of n snapshots of the mechanism moving along a `Trajectory` / `Rollout`.

    Arguments:
        drawing: `jaxctc.natural.Drawing`; traj: anything with t (N,), q (N, n) and optionally
            u (N, l); params: the model params.
        n: number of snapshots, evenly spaced in time (first and last included).
        labels: point names on the drawings; show_inputs: scale force arrows and cable widths by u.
    Returns:
        the Figure (common axis limits; the paths of the free points drawn faintly).
    """
    q = _np(traj.q)
    t = _np(traj.t)
    u = _np(traj.u) if show_inputs and getattr(traj, "u", None) is not None else None
    idx = _frames(traj, n)
    lim = _extent(drawing, q, params)
    fs = None
    if u is not None and u.size:
        umax = np.nanmax(np.abs(u))
        span = max(lim[0][1] - lim[0][0], lim[1][1] - lim[1][0])
        fs = 0.25 * span / umax if np.isfinite(umax) and umax > 0 else None
    fig = figure(figsize or (2.4 * len(idx), 2.9))
    axes = fig.subplots(1, len(idx), squeeze=False, sharey=True)[0]
    for j, (ax, k) in enumerate(zip(axes, idx)):
        draw_mechanism(ax, drawing, q[k], params, u=None if u is None else u[k], force_scale=fs, labels=labels,
                       limits=lim, trace=q, title=f"t = {t[k]:.2f} s")
        if j > 0:
            ax.set_ylabel("")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def animate(drawing, traj, params, path, *, fps: int = 20, max_frames: int = 120, dpi: int = 80,
            labels: bool = True, show_inputs: bool = True, figsize=(4.5, 4.5)):
    """Save an animated GIF of the mechanism moving along a trajectory (PillowWriter).

    Arguments:
        drawing, traj, params: as in `plot_snapshots`.
        path: output file (".gif"); its folder is created.
        fps: frames per second of the GIF; the trajectory is subsampled to at most `max_frames`
            frames (real time when the trajectory is short enough).
        dpi: resolution.
    Returns:
        the Figure showing the last frame (the GIF is written to `path`).
    """
    from matplotlib.animation import FuncAnimation, PillowWriter

    q = _np(traj.q)
    t = _np(traj.t)
    u = _np(traj.u) if show_inputs and getattr(traj, "u", None) is not None else None
    N = t.shape[0]
    dt = float(np.mean(np.diff(t))) if N > 1 else 1.0
    stride = max(1, int(round(1.0 / (fps * dt))), int(np.ceil(N / max_frames)))
    idx = np.arange(0, N, stride)
    if idx[-1] != N - 1:
        idx = np.append(idx, N - 1)
    lim = _extent(drawing, q[idx], params)
    fs = None
    if u is not None and u.size:
        umax = np.nanmax(np.abs(u))
        span = max(lim[0][1] - lim[0][0], lim[1][1] - lim[1][0])
        fs = 0.25 * span / umax if np.isfinite(umax) and umax > 0 else None
    fig = figure(figsize)
    ax = fig.subplots()

    def frame(j):
        k = idx[j]
        ax.clear()
        draw_mechanism(ax, drawing, q[k], params, u=None if u is None else u[k], force_scale=fs, labels=labels,
                       limits=lim, trace=q[: k + 1], title=f"t = {t[k]:.2f} s")
        return []

    anim = FuncAnimation(fig, frame, frames=len(idx), blit=False)
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    anim.save(path, writer=PillowWriter(fps=fps), dpi=dpi)
    return fig
