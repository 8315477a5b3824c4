"""What `jaxctc demo` / `jaxctc evaluate` print and draw: the scenario paragraph, the metric table
(quantiles p0 .. p100 with units) and the plots, all read from the run's own objects (the
Example, the task set, the controller, the options), so that the text cannot drift from the run."""

from __future__ import annotations

import os
import textwrap
import numpy as np

__all__ = ["scenario", "summary_table", "write_plots", "QUANTILES", "servo_meta"]

#: the quantiles of the metric table, printed as p0, p50, p90, p99, p100 (percentiles)
QUANTILES = (0.0, 0.5, 0.9, 0.99, 1.0)

#: kept tasks drawn in the servo-output plot
OUTPUT_TASKS = 3
#: frames and resolution of the animation (a few seconds of writing at most)
GIF_FRAMES, GIF_DPI = 20, 50


def _shared_unit(units) -> str:
    """The one unit of a list of units, "" when they differ or none is given."""
    units = set(units)
    return units.pop() if len(units) == 1 else ""


def servo_meta(ex, servo) -> dict:
    """Names and units of the run's task rows and inputs, for the result's metadata (the plots of
    a loaded result read them)."""
    l = ex.dims.l
    return dict(servo_names=list(servo.name_of(l)), servo_units=list(servo.unit_of(l)),
                input_names=list(ex.model.name_of("u", l)), input_units=list(ex.model.unit_of("u", l)))


def _gains(controller) -> str:
    from .._batch.evaluate import _controller_meta

    meta = _controller_meta(controller)
    meta.pop("name")
    return ", ".join(f"{k} = {v:g}" for k, v in meta.items() if isinstance(v, (int, float)))


def scenario(ex, task: str, servo, controller, tasks, *, horizon: float, dt: float, substeps: int,
             disturbance: float, noise: float) -> str:
    """One paragraph: the model, the task and its outputs, the sampled mismatch, the disturbance,
    the noise and the controller, from the objects the run uses."""
    meta = dict(tasks.meta or ())
    l = ex.dims.l
    outputs = ", ".join(f"{n} [{u}]" if u else n for n, u in zip(servo.name_of(l), servo.unit_of(l)))
    dims = ex.dims
    first = ex.description.split(".  ")[0].rstrip(".") if ex.description else f"model {ex.name}"
    spread, keys = meta.get("param_spread", 0.0), list(meta.get("param_keys", ()))
    mismatch = (f"the plant's {', '.join(keys)} each scaled by a factor uniform in [{1 - spread:g}, {1 + spread:g}] "
                f"(±{spread:.0%}) while the controller keeps the nominal model" if spread and keys
                else "no model mismatch (the controller's model is the plant)")
    q_unit = _shared_unit(ex.model.unit_of("q", dims.n))
    radius = meta.get("target_radius")
    target = (f"reference targets drawn uniformly within {radius:g} (task units) of the default target"
              if radius else "the default reference")
    sizes = "" if "n = " in first else (f"; n = {dims.n}, m = {dims.m}, l = {l}, "
                                         + ("underactuated" if dims.underactuated else "fully actuated"))
    push = (f"a random generalised force of std {disturbance:g}{' N' if q_unit == 'm' else ''} on every coordinate, "
            "held for each sample" if disturbance else "none")
    text = (f"Scenario: {len(tasks)} tasks of {ex.name} ({first}{sizes}). Task {task!r}: the outputs "
            f"{outputs} follow a rest-to-rest reference, {target}. Mismatch: {mismatch}. Disturbance: {push}; "
            + (f"measurement noise of std {noise:g} on q and q'" if noise else "no measurement noise")
            + f". Controller {type(controller).__name__} ({_gains(controller)}){_limits(ex, controller)}, sampled "
            f"every {dt:g} s with {substeps} RK4 plant step(s) per sample, over {horizon:g} s.")
    return textwrap.fill(text, 110)


def _limits(ex, controller) -> str:
    """", inputs bounded: F12 >= 0, ..." when the controller applies input bounds (--bounds model)."""
    from .._bounds import resolve_bounds

    bounds = resolve_bounds(getattr(controller, "bounds", None), ex.model)
    if bounds is None:
        return ""
    l = ex.dims.l
    lo, hi = (np.asarray(a, float) for a in bounds.arrays(l))
    names, units = ex.model.name_of("u", l), ex.model.unit_of("u", l)
    parts = []
    for name, unit, a, b in zip(names, units, lo, hi):
        u = f" {unit}" if unit else ""
        if np.isfinite(a) and np.isfinite(b):
            parts.append(f"{a:g}{u} <= {name} <= {b:g}{u}")
        elif np.isfinite(a):
            parts.append(f"{name} >= {a:g}{u}")
        elif np.isfinite(b):
            parts.append(f"{name} <= {b:g}{u}")
    return f", inputs bounded ({', '.join(parts)}; a held input counts as saturated)" if parts else ""


def _row(name: str, unit: str, v: np.ndarray) -> str:
    v = v[np.isfinite(v)] if v.size else v
    cells = ("".join(f"{x:>11.3e}" for x in np.quantile(v, QUANTILES, method="nearest")) if v.size
             else "   (no successful task)")
    return f"{name:<22}{unit:<8}{cells}"


def summary_table(result, ex, servo) -> str:
    """Status counts and the quantiles p0 .. p100 over the successful tasks of the servo error
    (with the task's unit), the constraint drift (the constraints' unit) and the input peaks (each
    input's unit).  The settling time is left out: on a disturbed, mismatched plant whose error
    stays near the threshold it reads inf for a fraction of the tasks that depends on the
    threshold more than on the controller (it stays in the result file)."""
    dims = ex.dims
    ok = result.ok
    # the lines of `BatchResult.summary` above its quantile table (tasks, statuses, failures)
    lines = result.summary().split("\nmetric (ok tasks)")[0].splitlines()
    head = f"{'metric (ok tasks)':<22}{'unit':<8}" + "".join(f"{'p' + format(100 * q, 'g'):>11}" for q in QUANTILES)
    lines += [head, "-" * len(head)]
    s_unit = _shared_unit(servo.unit_of(dims.l)) or "task"
    phi_unit = _shared_unit(ex.model.unit_of("phi", dims.m)) if dims.m else ""
    for name, unit in (("servo_rms", s_unit), ("servo_max", s_unit), ("servo_final", s_unit),
                       ("constraint_max", phi_unit)):
        if name in result.metrics:
            lines.append(_row(name, unit, np.asarray(result.metrics[name], np.float64)[ok]))
    if "servo_rms_components" in result.metrics and dims.l > 1:
        comp = np.asarray(result.metrics["servo_rms_components"], np.float64)[ok]
        for i, (n, u) in enumerate(zip(servo.name_of(dims.l), servo.unit_of(dims.l))):
            lines.append(_row(f"  rms {n}", u, comp[:, i] if comp.size else comp))
    if "u_peak" in result.metrics and ok.any():
        up = np.asarray(result.metrics["u_peak"], np.float64)[ok]
        for i, (n, u) in enumerate(zip(ex.model.name_of("u", dims.l), ex.model.unit_of("u", dims.l))):
            lines.append(_row(f"|{n}| peak", u, up[:, i]))
    lines += _saturation_rows(result, ex, s_unit, ok)
    return "\n".join(lines)


def _saturation_rows(result, ex, s_unit: str, ok) -> list[str]:
    """With input bounds (issue 36): per bounded input the share of samples held at a bound and its
    minimum (the smallest cable tension), and the servo error while an input is held; nothing
    when the run applied no bounds."""
    bounds = getattr(ex.model, "input_bounds", None)
    if bounds is None or "saturated_share" not in result.metrics or not ok.any():
        return []
    l = ex.dims.l
    lo, hi = (np.asarray(a, float) for a in bounds.arrays(l))
    share = np.asarray(result.metrics["saturated_share"], np.float64)[ok]
    rows = []
    for i, (n, u) in enumerate(zip(ex.model.name_of("u", l), ex.model.unit_of("u", l))):
        if np.isfinite(lo[i]) or np.isfinite(hi[i]):
            rows.append(_row(f"{n} held (share)", "-", share[:, i]))
            if "u_min" in result.metrics:
                rows.append(_row(f"min {n}", u, np.asarray(result.metrics["u_min"], np.float64)[ok][:, i]))
    if "servo_max_saturated" in result.metrics and share.any():
        rows.append(_row("servo_max while held", s_unit,
                         np.asarray(result.metrics["servo_max_saturated"], np.float64)[ok]))
    return rows


def _save(fig, path: str, paths: list) -> None:
    fig.savefig(path, dpi=100)
    paths.append(path)


def write_plots(result, out: str, ex, servo, tasks, *, animation: bool = True) -> list[str]:
    """The plots of a run in `out`: servo_rms_hist.png, servo_error_kept.png, servo_outputs.png
    (reference and actual outputs of up to `OUTPUT_TASKS` kept tasks) and, for a model built
    from a `jaxctc.natural.Mechanism`, snapshots.png and animation.gif (the first kept task);
    labelled with the task's and the model's names and units.  Returns the paths."""
    from .. import plot

    paths: list[str] = []
    dims = ex.dims
    ok = result.ok
    s_unit = _shared_unit(servo.unit_of(dims.l))
    fig = plot.figure((6, 4))
    ax = fig.subplots()
    v = np.asarray(result["servo_rms"])[ok]
    if v.size:
        ax.hist(v, bins=min(40, max(5, v.size // 5)), color="C0")
    ax.set_xlabel(f"RMS servo error |σ| [{s_unit}]" if s_unit else "RMS servo error |σ| (task units)")
    ax.set_ylabel("tasks")
    ax.set_title(f"{result.meta.get('model')} / {result.meta['controller']['name']}: {int(ok.sum())} of {len(result)} ok")
    fig.tight_layout()
    _save(fig, os.path.join(out, "servo_rms_hist.png"), paths)
    kept = [int(k) for k in result.kept]
    if not kept:
        return paths
    trajs = [result.trajectory(k) for k in kept]
    fig = plot.figure((7, 6))
    axes = fig.subplots(2, 1, sharex=True)
    u_names, u_units = ex.model.name_of("u", dims.l), ex.model.unit_of("u", dims.l)
    for j, (task, r) in enumerate(zip(kept, trajs)):
        axes[0].semilogy(r.t, np.maximum(np.linalg.norm(r.servo_error, axis=-1), 1e-16), label=f"task {task}")
        axes[1].plot(r.t, r.u[:, 0], color=f"C{j % 10}")
    axes[0].axhline(result.meta["settle_tol"], color="k", ls=":", lw=0.8,
                    label=f"settling threshold {result.meta['settle_tol']:g}")
    axes[0].set_ylabel(f"|servo error| [{s_unit}]" if s_unit else "|servo error|")
    axes[0].legend(fontsize=7)
    axes[1].set_ylabel(f"input {u_names[0]}" + (f" [{u_units[0]}]" if u_units[0] else ""))
    axes[1].set_xlabel("time t [s]")
    fig.tight_layout()
    _save(fig, os.path.join(out, "servo_error_kept.png"), paths)
    some = kept[:OUTPUT_TASKS]
    params = [tasks.task(k)["servo_params"] for k in some]
    fig = plot.plot_servo_outputs(trajs[: len(some)], servo, params, labels=[f"task {k}" for k in some],
                                  title=f"{ex.name}: servo outputs, reference (dashed) and actual (solid)")
    _save(fig, os.path.join(out, "servo_outputs.png"), paths)
    if ex.mechanism is not None:
        drawing = ex.mechanism.drawing()
        plant_params = tasks.task(kept[0])["plant_params"]
        fig = plot.plot_snapshots(drawing, trajs[0], plant_params, n=5, title=f"{ex.name}, task {kept[0]}")
        _save(fig, os.path.join(out, "snapshots.png"), paths)
        if animation:
            path = os.path.join(out, "animation.gif")
            plot.animate(drawing, trajs[0], plant_params, path, max_frames=GIF_FRAMES, dpi=GIF_DPI, labels=False)
            paths.append(path)
    return paths
