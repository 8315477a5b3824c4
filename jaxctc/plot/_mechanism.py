"""Mechanism drawings of natural-coordinate models for `jaxctc.plot`: `draw_mechanism`,
`plot_snapshots`, `animate` (GIF).  Re-exported by `jaxctc.plot`; see its docstring."""

from __future__ import annotations

import os
from typing import Optional

import numpy as np

from ._figure import _np, figure

__all__ = ["draw_mechanism", "plot_snapshots", "animate"]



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
    """A strip of n snapshots of the mechanism moving along a `Trajectory`.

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
