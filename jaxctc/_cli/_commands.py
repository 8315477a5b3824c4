"""The subcommands of the command line: demo, evaluate, models, tune, stability."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

from ._common import EXIT_USAGE, UsageError, _nonneg_int, _positive_float, _positive_int, _seed, controller_class
from ._batch import (CONTROLLERS, _Compiling, _add_run_options, _check_tune_size, _defaults_help, _run_batch,
                     _task_name, _writable_dir)
from ._user_model import MODEL_HELP, load_model


# ------------------------------------------------------------------------------------------------
# subcommands


def _demo_args(p):
    _add_run_options(p, tasks=256, horizon=3.5, dt=0.005, substeps=2, out=os.path.join("jaxctc-out", "demo"), keep=4)
    p.set_defaults(overwrite=True)  # the demo replaces its own earlier output (evaluate refuses without --overwrite)
    p.epilog = _defaults_help(["crane"])
    p.formatter_class = argparse.RawDescriptionHelpFormatter


def _demo_run(args) -> int:
    """Crane of the source text (Fig. 3.1) under LagrangeCTC, with a mismatched, disturbed plant."""
    return _run_batch(args, model="crane", controller_name="lagrange")


def _evaluate_args(p):
    p.add_argument("--model", required=True, help=MODEL_HELP)
    p.add_argument("--controller", default="auto", choices=CONTROLLERS,
                   help="controller (default auto, the rule of jaxctc.auto_controller: lagrange (LagrangeCTC) when "
                        "the task's realisation is orthogonal, derivative_array (DerivativeArrayCTC) otherwise, a "
                        "non-minimum-phase task refused; see 'jaxctc models')")
    p.add_argument("--task", default=None, help="task form of the model (default: its default task)")
    _add_run_options(p, tasks=64, horizon=None, dt=None, substeps=1, out=os.path.join("jaxctc-out", "evaluate"), keep=2)
    p.epilog = _defaults_help()
    p.formatter_class = argparse.RawDescriptionHelpFormatter


def _evaluate_run(args) -> int:
    return _run_batch(args, model=args.model, controller_name=args.controller, task_form=args.task)


def _models_args(p):
    pass


def _models_run(args) -> int:
    """The table of the shipped models and tasks from the metadata stored in each model's module
    (DIMS, DEFAULT_TASK, STRUCTURE; `Example.structure`): no model is built, nothing compiled."""
    import importlib
    import inspect

    import jaxctc.models
    from ..models._base import task_info

    head = (f"{'model':<15}{'n':>3}{'m':>3}{'l':>3}{'DoF':>5}  {'actuation':<15}{'t_final':>8}  {'task':<15}"
            f"{'realisation':<12}{'rel. degrees':<14}auto controller")
    print(head)
    print("-" * len(head))
    for name in jaxctc.models.available():
        mod = importlib.import_module(f"jaxctc.models.{name}")
        (n, m, l), dof = mod.DIMS, mod.DIMS[0] - mod.DIMS[1]
        t_final = inspect.signature(getattr(mod, name)).parameters["t_final"].default
        act = "underactuated" if l < dof else ("fully actuated" if dof == l else "overactuated")
        for j, (task, entry) in enumerate(mod.STRUCTURE.items()):
            info = task_info(entry)
            label = task + (" *" if task == mod.DEFAULT_TASK else "")
            rd = ",".join(str(r) for r in info["relative_degree"])
            left = f"{name:<15}{n:>3}{m:>3}{l:>3}{dof:>5}  {act:<15}{t_final:>8.2f}  " if j == 0 else " " * 56
            print(f"{left}{label:<15}{info['realisation']:<12}{rd:<14}{info['controller']}")
    print("* default task.  auto (the rule of jaxctc.auto_controller): LagrangeCTC for an orthogonal realisation, "
          "DerivativeArrayCTC for a tangential or mixed one (a relative degree > 2), a non-minimum-phase task "
          "refused (docs/theory.md, section 4)")
    return 0


def _structure_info(ex) -> dict:
    """`Example.task_info` of the default task: stored for the shipped models, else computed with
    `jaxctc.task_structure` at the example's start (a model of yours)."""
    from ..models._base import task_info

    if ex.default_task in ex.structure:
        return ex.task_info()
    from .._structure import task_structure

    st = task_structure(ex.model, ex.servo, ex.q0, ex.qd0, 0.0)
    return task_info({"relative_degree": tuple(st.relative_degree), "realisation": st.realisation})


def _tune_args(p):
    p.add_argument("--model", default="crane", help=MODEL_HELP + " (default crane)")
    p.add_argument("--controller", default="auto", choices=("auto", "lagrange", "discretization", "baumgarte"),
                   help="'lagrange' (K_alpha, K_beta), 'discretization' (K_P, K_D), or 'baumgarte' "
                        "(plant alpha, beta; crane only, tuning problem 1); default auto: lagrange for an orthogonal "
                        "default task, discretization otherwise")
    p.add_argument("--tasks", type=_positive_int, default=6,
                   help="number of train tasks (same number held out; default 6)")
    p.add_argument("--steps", type=_nonneg_int, default=30, help="optimiser steps (default 30)")
    p.add_argument("--lr", type=_positive_float, default=0.1, help="adam learning rate (on log gains; default 0.1)")
    p.add_argument("--t-final", type=_positive_float, default=1.5, help="rollout horizon in s (default 1.5)")
    p.add_argument("--seed", type=_seed, default=0,
                   help="seed of the train/validation tasks, in [0, 2**62] (default 0)")
    p.add_argument("--checkpoint", action="store_true", help="jax.checkpoint the rollout scan body")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", default=os.path.join("jaxctc-out", "tune"),
                   help="output folder (default jaxctc-out/tune)")
    p.add_argument("--overwrite", action="store_true", help="replace the files of an earlier tuning run in OUT")


def _tune_run(args) -> int:
    """Gradient tuning (`jaxctc.tune`) of a shipped problem: gains.json, history.json, history.csv, loss.png."""
    out = _writable_dir(args.out)  # checked (created, probe file written and removed) before any work
    if not args.overwrite:
        from .._batch.results import ResultFileError

        for name in ("gains.json", "history.json"):
            if os.path.lexists(os.path.join(out, name)):
                raise ResultFileError(os.path.join(out, name), "holds the result of an earlier tuning run; pass "
                                                               "--overwrite to replace it, or use another --out")
    ex = load_model(args.model)
    import json

    import numpy as np
    import optax

    from .. import plot
    from ..models import baumgarte_problem, servo_problem

    if args.controller == "auto":
        info = _structure_info(ex)
        args.controller = "lagrange" if info["controller"] == "lagrange" else "discretization"
        print(f"controller: auto -> {args.controller} ({ex.name}/{ex.default_task}: {info['why']})")
    if args.controller == "baumgarte" and args.model != "crane":
        raise UsageError("--controller baumgarte is defined for --model crane only")
    _check_tune_size(args, baumgarte_problem if args.controller == "baumgarte" else servo_problem, ex)  # exit 2
    if args.controller == "baumgarte":
        prob = baumgarte_problem(n_train=args.tasks, n_val=args.tasks, t_final=args.t_final, seed=args.seed)
    else:
        try:
            prob = servo_problem(ex, controller_class(args.controller), n_train=args.tasks, n_val=args.tasks,
                                 t_final=args.t_final, seed=args.seed)
        except ValueError as e:  # a model of yours whose default task TaskSet.sample cannot perturb
            if "TaskSet.sample" not in str(e):
                raise
            raise UsageError(f"--model {args.model}: {' '.join(str(e).split())}") from None
    from tqdm.auto import tqdm

    _Compiling.start("tune: compiling (validation forward pass, then the gradient step)")
    bar = tqdm(total=args.steps, unit="step", desc="tune (compiling)", disable=args.no_progress, leave=False)

    def callback(k, loss, gains, masked):
        if k == 0:
            _Compiling.stop()
            bar.set_description_str("tune", refresh=False)
        bar.set_postfix(loss=f"{loss:.4g}", masked=masked, refresh=False)
        bar.update(1)

    try:
        options = dataclasses.replace(prob.kwargs()["options"], remat=bool(args.checkpoint))
        res = prob.run(steps=args.steps, optimizer=optax.adam(args.lr), options=options,
                       val_every=max(1, args.steps // 10), callback=callback)
    finally:
        _Compiling.stop()
        bar.close()
    summary = dict(model=ex.name, model_spec=args.model, controller=args.controller, problem=prob.description,
                   params_to_tune=list(prob.params_to_tune), loss=repr(prob.loss), **res.to_dict())
    with open(os.path.join(out, "gains.json"), "w") as f:
        json.dump(dict(gains=summary["gains"], initial_gains=summary["initial_gains"]), f, indent=2)
    with open(os.path.join(out, "history.json"), "w") as f:
        json.dump(summary, f, indent=2)
    with open(os.path.join(out, "history.csv"), "w") as f:
        f.write("step,train_loss,masked,val_loss\n")  # val_loss: at the same gains, every val_every steps
        val = dict(zip(res.val_steps.tolist(), res.val_history.tolist()))
        for k, (v, m) in enumerate(zip(res.loss_history, res.masked)):
            f.write(f"{k},{v:.12e},{m}," + (f"{val[k]:.12e}" if k in val else "") + "\n")
    plot.plot_tuning(res, title=prob.description).savefig(os.path.join(out, "loss.png"), dpi=100)
    print(f"jaxctc tune: {prob.description}")
    for k, v in res.gains.items():
        print(f"  {k}: {np.asarray(res.initial_gains[k]).tolist()} -> {np.asarray(v).tolist()}")
    print(f"  train loss {res.loss_history[0] if res.loss_history.size else res.final_loss:.4g} -> {res.final_loss:.4g}"
          + (f", validation {res.val_initial:.4g} -> {res.val_final:.4g} (x{res.val_factor:.2f})"
             if res.val_history.size else "")
          + f", masked tasks (max per step) {int(res.masked.max()) if res.masked.size else 0}, {res.wall_time:.1f} s "
          f"(of which compilation and first runs {res.compile_time:.1f} s)")
    print(f"  wrote {out}/gains.json, history.json, history.csv, loss.png")
    return 0


# ------------------------------------------------------------------------------------------------
# jaxctc stability: a chart of the sampled closed loop's spectral radius (docs/theory.md, section 8)

#: gain names a chart may span, per controller (besides "dt")
STABILITY_GAINS = {"lagrange": ("k_alpha", "k_beta", "alpha", "beta"), "discretization": ("kp", "kd")}


def _grid_axis(text: str):
    """NAME=a:b:n -> (NAME, numpy linspace(a, b, n))."""
    import numpy as np

    name, eq, rng = text.partition("=")
    parts = rng.split(":")
    try:
        if not eq or not name or len(parts) != 3:
            raise ValueError
        a, b, n = float(parts[0]), float(parts[1]), int(parts[2])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NAME=a:b:n (e.g. k_alpha=1:60:40), got {text!r}") from None
    if n < 2 or not (np.isfinite(a) and np.isfinite(b)) or a == b:
        raise argparse.ArgumentTypeError(f"expected a != b finite and n >= 2 in NAME=a:b:n, got {text!r}")
    return name, np.linspace(a, b, n)


def _stability_args(p):
    p.add_argument("--model", default="crane", help=MODEL_HELP + " (default crane)")
    p.add_argument("--controller", default="lagrange", choices=tuple(STABILITY_GAINS), help="controller (default lagrange)")
    p.add_argument("--task", default=None, help="task form of the model (default: its default task)")
    p.add_argument("--grid", nargs=2, type=_grid_axis, metavar="NAME=a:b:n",
                   default=[_grid_axis("k_alpha=1:80:40"), _grid_axis("k_beta=1:1600:40")],
                   help="the two chart axes: gain names of the controller or dt (default k_alpha=1:80:40 "
                        "k_beta=1:1600:40)")
    p.add_argument("--dt", type=_positive_float, default=0.01, help="control sample time in s (default 0.01)")
    p.add_argument("--delay", type=int, choices=(0, 1), default=0, help="computational delay in samples (default 0)")
    p.add_argument("--substeps", type=_positive_int, default=1, help="plant RK4 steps per sample (default 1)")
    p.add_argument("--out", default=os.path.join("jaxctc-out", "stability"),
                   help="output folder (default jaxctc-out/stability)")


def _make_stability_controller(cls, model, servo, **gains):
    return cls(model, servo, **gains)


def _stability_run(args) -> int:
    """Spectral-radius chart (`jaxctc.stability_chart`) of an example model at rest on its task:
    stability_chart.png and stability_chart.npz in OUT."""
    import functools

    def usage(msg):  # a mistake in the arguments: one line, exit 2, as argparse does
        sys.stderr.write(f"jaxctc stability: error: {msg} (see 'jaxctc stability --help')\n")
        return EXIT_USAGE

    ex = load_model(args.model)
    if args.task is not None and args.task not in ex.tasks:
        return usage(f"model {ex.name!r} has no task {args.task!r}; tasks: {', '.join(ex.tasks)}")
    names = [n for n, _ in args.grid]
    allowed = STABILITY_GAINS[args.controller] + ("dt",)
    if len(set(names)) != 2 or not set(names) <= set(allowed):
        return usage(f"--grid needs two different names among {', '.join(allowed)} for --controller "
                     f"{args.controller}, got {' '.join(names)}")
    for name, values in args.grid:
        if name == "dt" and not values.min() > 0:
            return usage(f"--grid dt={values[0]:g}:{values[-1]:g}:{values.size}: expected sample times > 0, got "
                         f"min {values.min():g}")
    out = _writable_dir(args.out)
    from .. import plot
    from .._options import LoopOptions
    from .._stability import stability_chart

    servo = ex.servo if args.task is None else ex.tasks[args.task]
    make = functools.partial(_make_stability_controller, controller_class(args.controller), ex.model, servo)
    t = time.perf_counter()
    chart = stability_chart(ex.model, make, ex.q0, ex.qd0, 0.0, args.dt, dict(args.grid), options=LoopOptions(delay=args.delay),
                            substeps=args.substeps)
    wall = time.perf_counter() - t
    chart.save(os.path.join(out, "stability_chart.npz"))
    plot.plot_stability_chart(chart, title=f"{ex.name}, {args.controller}, "
                                           + ("" if chart.dt is None else f"dt = {chart.dt:g} s, ")
                                           + f"delay {args.delay}").savefig(os.path.join(out, "stability_chart.png"),
                                                                            dpi=100)
    r = chart.spectral_radius
    print(f"jaxctc stability: {ex.name} ({_task_name(ex, servo)}), {args.controller}, {r.size} grid points in "
          f"{wall:.1f} s: {int(chart.stable.sum())} stable (spectral radius < 1), radius {r.min():.4g} .. {r.max():.4g}")
    print(f"  wrote {out}/stability_chart.png, stability_chart.npz")
    return 0
