"""The `jaxctc` command line: batch evaluation of example tasks, result files and plots.

    jaxctc demo [--out DIR] [--tasks N]          crane tasks under LagrangeCTC, summary, plots
    jaxctc evaluate --model NAME [--controller auto] --tasks N --seed S --out DIR [...]
    jaxctc models                                 the example models, their sizes and tasks
    jaxctc tune --model NAME --controller NAME --tasks N --steps K --out DIR   gradient gain tuning

Every subcommand is one entry of `SUBCOMMANDS`: a help line, a function that adds its arguments
to an `argparse` parser and a function that runs it (returns the exit code).  To add one, write
those two functions and add a line to the table.

Plots are written to files: unless MPLBACKEND is set, `main` selects matplotlib's
non-interactive Agg backend before anything imports pyplot.

Errors print one line "jaxctc <cmd>: error: ..." on stderr.  Exit codes: 0 success; 1 a failed
run (a solver error) or a batch in which every task failed; 2 every usage error (`UsageError`:
unknown model or task, bad values, a controller the task cannot use, an unwritable or occupied
output folder; argparse's own errors too).

`--controller auto` chooses from the task structure stored with each example
(`Example.structure`, `Example.task_info`): LagrangeCTC for an orthogonal realisation,
DerivativeArrayCTC otherwise.  Model-dependent defaults come from `Example.cli_defaults`.  The
command line (never `import jaxctc`) turns on JAX's persistent compilation cache in `cache_dir()`.

Several hosts: run the same `jaxctc evaluate ... --distributed` on every host (with
--coordinator/--num-processes/--process-id, or JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and
JAX_PROCESS_ID set, or under SLURM; gloo CPU collectives); the task axis is sharded over the
devices of all hosts and process 0 writes the files (tests/test_distributed.py).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Callable, NamedTuple, Optional, Sequence

__all__ = ["main", "SUBCOMMANDS", "Subcommand", "build_parser", "UsageError", "cache_dir"]

EXIT_ERROR = 1
EXIT_USAGE = 2


class _OneLineError(Exception):
    pass


class UsageError(ValueError):
    """A mistake in the arguments (unknown model or task, a controller the task cannot use, an
    unwritable output folder, ...): one line on stderr and exit code 2, as argparse's errors."""


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose usage errors are one line on stderr (no usage dump)."""

    def error(self, message):  # noqa: D401
        sys.stderr.write(f"{self.prog}: error: {message} (see '{self.prog} --help')\n")
        raise SystemExit(EXIT_USAGE)


def _number(cast, ok, expected: str):
    """An argparse type: cast the text, keep it if ok(value), else say what was expected."""

    def parse(text: str):
        try:
            v = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text}")
        return v

    return parse


_positive_int = _number(int, lambda v: v >= 1, "a positive integer")
_nonneg_int = _number(int, lambda v: v >= 0, "an integer >= 0")
_positive_float = _number(float, lambda v: 0 < v < float("inf"), "a positive number")
_nonneg_float = _number(float, lambda v: 0 <= v < float("inf"), "a number >= 0")


# ------------------------------------------------------------------------------------------------
# shared pieces


CONTROLLERS = ("auto", "lagrange", "derivative_array", "discretization")

#: fallbacks of the per-model defaults (`jaxctc.models.Example.cli_defaults`)
FALLBACK_DEFAULTS = {"disturbance": 0.0, "noise": 0.0, "dt": 0.005}


def _defaults_help(model_names=None) -> str:
    """The per-model defaults of evaluate (an epilog for --help), read from the stored examples'
    metadata without building any model."""
    import importlib

    import jaxctc.models

    lines = ["per-model defaults (used where the option is not given; 'jaxctc models' lists the tasks):"]
    for name in model_names or jaxctc.models.available():
        mod = importlib.import_module(f"jaxctc.models.{name}")
        d = dict(FALLBACK_DEFAULTS, **getattr(mod, "CLI_DEFAULTS", {}))
        gains = "; ".join(f"{c}: " + ", ".join(f"{k}={v:g}" for k, v in g.items())
                          for c, g in d.get("gains", {}).items())
        lines.append(f"  {name}: --disturbance {d['disturbance']:g} --noise {d['noise']:g} --dt {d['dt']:g}"
                     + (f" --horizon {d['horizon']:g}" if "horizon" in d else " --horizon t_final")
                     + (f"; gains {gains}" if gains else ""))
    return "\n".join(lines)


def _writable_dir(path: str) -> str:
    """Create `path` if needed and check that files can be written there (before any long run)."""
    try:
        os.makedirs(path, exist_ok=True)
        probe = os.path.join(path, f".jaxctc-write-test-{os.getpid()}")
        with open(probe, "w") as fh:
            fh.write("")
        os.unlink(probe)
    except OSError as e:
        raise UsageError(f"output folder {path!r} is not writable: {e.strerror or e}") from None
    return path


def _add_run_options(p: argparse.ArgumentParser, *, tasks: int, horizon: Optional[float], dt: float, substeps: int,
                     out: str, keep: int) -> None:
    p.add_argument("--tasks", type=_positive_int, default=tasks, help=f"number of sampled tasks (default {tasks})")
    p.add_argument("--seed", type=int, default=0, help="seed of the task sampler (default 0)")
    p.add_argument("--out", default=out, help=f"output folder (default {out})")
    p.add_argument("--horizon", type=_positive_float, default=horizon,
                   help="simulated time in s (default: " + ("the model's, below" if horizon is None else f"{horizon}") + ")")
    p.add_argument("--dt", type=_positive_float, default=dt,
                   help="control sample time in s (default: " + ("the model's, below" if dt is None else f"{dt}") + ")")
    p.add_argument("--substeps", type=_positive_int, default=substeps,
                   help=f"plant RK4 steps per sample (default {substeps})")
    p.add_argument("--chunk-size", type=_positive_int, default=None, help="tasks per jitted call (default 64)")
    p.add_argument("--target-radius", type=_nonneg_float, default=0.1,
                   help="radius of the random targets around the default target (default 0.1)")
    p.add_argument("--param-spread", type=_nonneg_float, default=0.1,
                   help="plant masses/inertias scaled by U[1-s, 1+s] (default 0.1)")
    p.add_argument("--disturbance", type=_nonneg_float, default=None,
                   help="std of the random generalised disturbance force, held per sample (default: the model's, below)")
    p.add_argument("--noise", type=_nonneg_float, default=None,
                   help="std of measurement noise on q, qd (default: the model's, below)")
    p.add_argument("--gain", action="append", type=_gain, default=[], metavar="NAME=VALUE",
                   help="a controller gain, e.g. k_alpha=30 (repeatable; default: the model's, below, else the "
                        "controller's own defaults)")
    from ._evaluate import DEFAULT_SETTLE_TOL

    p.add_argument("--settle-tol", type=_positive_float, default=DEFAULT_SETTLE_TOL,
                   help=f"settling threshold on |servo error| (default {DEFAULT_SETTLE_TOL:g}, task units; "
                        "jaxctc.DEFAULT_SETTLE_TOL)")
    p.add_argument("--keep", type=_nonneg_int, default=keep, help=f"tasks whose trajectories are stored (default {keep})")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run from OUT/checkpoint")
    p.add_argument("--overwrite", action="store_true", help="replace an OUT/result.npz written by another run")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plots", action="store_true", help="write no PNG plots")
    p.add_argument("--distributed", action="store_true", help="call jax.distributed.initialize() first (several hosts)")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="with --distributed: the coordinator's address (default: JAX_COORDINATOR_ADDRESS or cluster detection)")
    p.add_argument("--num-processes", type=_positive_int, default=None, help="with --distributed: number of processes")
    p.add_argument("--process-id", type=_nonneg_int, default=None, help="with --distributed: this process's index")


class _Compiling:
    """The "compiling ..." phase of a command: one line when it starts, one with the elapsed
    time when the first compiled call returned (the progress bar, labelled "compiling" meanwhile,
    shows the running time)."""

    _t0: Optional[float] = None

    @classmethod
    def start(cls, what: str) -> None:
        cls._t0 = time.perf_counter()
        print(f"{what} ...", flush=True)

    @classmethod
    def stop(cls) -> None:
        if cls._t0 is not None:
            from tqdm.auto import tqdm

            tqdm.write(f"  compiled and ran the first call in {time.perf_counter() - cls._t0:.1f} s", file=sys.stdout)
        cls._t0 = None


def _gain(text: str):
    """NAME=VALUE -> (NAME, float)."""
    name, eq, value = text.partition("=")
    try:
        if not eq or not name.isidentifier():
            raise ValueError
        return name, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE (e.g. k_alpha=30), got {text!r}") from None


def _make_controller(name: str, ex, servo, task: str, gains: dict, dt: float, say=print):
    """The controller `name` ("auto" chooses from the task's stored structure) for the task."""
    import dataclasses

    from ._derivative_array import DerivativeArrayCTC
    from ._discretization import DiscretizationCTC
    from ._multipliers import LagrangeCTC
    from ._status import Status

    info = ex.task_info(task) if task in ex.structure else None
    if name == "auto":
        if info is None:
            raise UsageError(f"--controller auto: model {ex.name!r} stores no structure of task {task!r}; "
                             f"name a controller")
        name = info["controller"]
        say(f"controller: auto -> {name} ({ex.name}/{task}: {info['why']})")
    if name == "lagrange" and info is not None and info["realisation"] != "orthogonal":
        raise UsageError(f"--controller lagrange cannot run task {task!r} of model {ex.name!r} ({info['realisation']} "
                         f"realisation, relative degrees {tuple(info['relative_degree'])}): TANGENTIAL: "
                         f"{Status.TANGENTIAL.explanation}; or use --controller auto")
    cls = {"lagrange": LagrangeCTC, "derivative_array": DerivativeArrayCTC, "discretization": DiscretizationCTC}[name]
    fields = {f.name for f in dataclasses.fields(cls)}
    kw = {k: v for k, v in dict(ex.cli_defaults.get("gains", {}).get(name, {})).items()}
    kw.update(gains)
    bad = [k for k in kw if k not in fields or k in ("model", "servo")]
    if bad:
        raise UsageError(f"--gain {', '.join(bad)}: not a gain of {cls.__name__}")
    if name == "discretization":
        kw["dt"] = dt
    if name == "derivative_array" and info is not None:
        kw["relative_degree"] = tuple(int(r) for r in info["relative_degree"])
    if name == "derivative_array" and info is None:
        return DerivativeArrayCTC.for_task(ex.model, servo, ex.q0, ex.qd0, 0.0, **kw)
    return cls(ex.model, servo, **{k: (float(v) if not isinstance(v, (tuple, int)) else v) for k, v in kw.items()})


def _run_batch(args, *, model_name: str, controller_name: str, task_form: Optional[str] = None) -> int:
    out = _writable_dir(args.out)
    from ._results import check_overwrite, checkpoint_run_id, remove_checkpoint

    result_path, ckdir = os.path.join(out, "result.npz"), os.path.join(out, "checkpoint")
    if not args.overwrite:  # before any work: a result of another run is in the way (a resumed run may replace its own)
        check_overwrite(result_path, checkpoint_run_id(ckdir) if args.resume else None, "--overwrite")
    if args.param_spread >= 1:
        raise UsageError(f"--param-spread must be < 1, got {args.param_spread}")
    import jax

    if args.distributed:
        _distributed_init(args)
    import jax.numpy as jnp

    import jaxctc
    import jaxctc.models
    from ._evaluate import evaluate
    from ._simulate import Plant
    from ._tasks import TaskSet

    ex = jaxctc.models.get(model_name)
    servo = ex.servo
    if task_form is not None:
        if task_form not in ex.tasks:
            raise UsageError(f"model {model_name!r} has no task {task_form!r}; tasks: {list(ex.tasks)}")
        servo = ex.tasks[task_form]
    task = _task_name(ex, servo)
    d = dict(FALLBACK_DEFAULTS, horizon=ex.t_final, **ex.cli_defaults)  # the model's defaults, then the options
    dt, horizon = (d["dt"] if args.dt is None else args.dt), (d["horizon"] if args.horizon is None else args.horizon)
    disturbance, noise = (d["disturbance"] if args.disturbance is None else args.disturbance,
                          d["noise"] if args.noise is None else args.noise)
    n_steps = int(round(horizon / dt))
    if n_steps < 2:
        raise UsageError(f"--horizon {horizon} with --dt {dt} gives fewer than 2 samples")
    _check_memory(n_steps + 1, min(args.tasks, args.chunk_size or 64), ex.dims, horizon, dt)
    say = print if jax.process_index() == 0 else (lambda *a: None)
    controller = _make_controller(controller_name, ex, servo, task, dict(args.gain), dt, say)
    say(f"model {ex.name}/{task}: {args.tasks} tasks, horizon {horizon:g} s, dt {dt:g} s, disturbance {disturbance:g}, "
        f"noise {noise:g}, settle_tol {args.settle_tol:g}")
    ts = jnp.arange(n_steps + 1, dtype=float) * dt  # (float: also under strict dtype promotion)
    t0 = time.perf_counter()
    tasks = TaskSet.sample(ex, args.tasks, args.seed, servo=servo, target_radius=args.target_radius,
                           param_spread=args.param_spread)
    keep = list(range(min(args.keep, args.tasks)))
    if jax.process_index() == 0:
        _Compiling.start(f"compiling the closed loop of {type(controller).__name__} on {ex.name} (first chunk)")
    try:
        result = evaluate(
            Plant(ex.model), controller, tasks, ts, substeps=args.substeps, disturbance_std=disturbance,
            noise_std=noise, chunk_size=args.chunk_size, settle_tol=args.settle_tol, keep=keep, progress=not args.no_progress,
            checkpoint=ckdir, resume=args.resume,
            metadata=dict(model=ex.name, task=task, seed=args.seed, command=" ".join(sys.argv[1:]) or None,
                          input_names=list(ex.model.name_of("u", ex.dims.l))),
            on_chunk=lambda i, n: _Compiling.stop())
    finally:
        _Compiling.stop()
    wall = time.perf_counter() - t0
    if jax.process_index() != 0:
        return 0
    path = result.save(result_path, overwrite=args.overwrite)
    remove_checkpoint(ckdir)  # the result is written: the chunks are no longer needed
    print(result.summary())
    print(f"wall time {wall:.1f} s for {len(result)} tasks ({result.meta['devices']} device(s), "
          f"chunk {result.meta['chunk_size']})")
    print(f"result: {path}")
    if not args.no_plots:
        for p in _plots(result, out):
            print(f"plot:   {p}")
    if not result.ok.any():
        sys.stderr.write(f"jaxctc: error: every task failed ({len(result)} of {len(result)}); see the status counts "
                         f"above\n")
        return EXIT_ERROR
    return 0


def _distributed_init(args) -> None:
    """jax.distributed.initialize from --coordinator/--num-processes/--process-id (else JAX's
    environment variables / cluster detection); on CPU with gloo collectives."""
    import jax

    if os.environ.get("JAXCTC_CPU_COLLECTIVES", "gloo") != "none":  # cross-process CPU arrays need collectives
        jax.config.update("jax_cpu_collectives_implementation", os.environ.get("JAXCTC_CPU_COLLECTIVES", "gloo"))
    kw = {}
    if args.coordinator is not None:
        kw["coordinator_address"] = args.coordinator
    if args.num_processes is not None:
        kw["num_processes"] = args.num_processes
    if args.process_id is not None:
        kw["process_id"] = args.process_id
    jax.distributed.initialize(**kw)


def _physical_memory() -> float:
    """Bytes of physical memory of this machine (16 GiB when the OS does not say)."""
    try:
        return float(os.sysconf("SC_PAGE_SIZE")) * float(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover
        return 16.0 * 2**30


def _check_memory(samples: int, tasks: int, dims, horizon: float, dt: float) -> None:
    """Refuse a run whose per-chunk rollouts (samples x tasks in a chunk x the float64 values a
    `Rollout` stores per sample: t, q, qd, u, lam, servo and constraint errors, status) would
    need more than half of the machine's memory, before anything is allocated."""
    per_sample = 2 * (dims.n + dims.m + dims.l + 1)
    need = float(samples) * tasks * per_sample * 8.0
    have = _physical_memory()
    if need > 0.5 * have:
        raise ValueError(
            f"--horizon {horizon:g} s at --dt {dt:g} s is {samples} samples: about {need / 1e9:.3g} GB for {tasks} "
            f"tasks per chunk (samples x tasks x {per_sample} float64 values per sample), more than half of this "
            f"machine's {have / 1e9:.3g} GB of memory; lower --horizon, raise --dt, or lower --chunk-size")


def _task_name(ex, servo) -> str:
    for k, v in ex.tasks.items():
        if v is servo:
            return k
    return "custom"


def _plots(result, out: str) -> list[str]:
    import matplotlib.pyplot as plt
    import numpy as np

    paths = []
    ok = result.ok
    fig, ax = plt.subplots(figsize=(6, 4))
    v = result["servo_rms"][ok]
    if v.size:
        ax.hist(v, bins=min(40, max(5, v.size // 5)), color="C0")
    ax.set_xlabel("RMS servo error |sigma| (task units)")
    ax.set_ylabel("tasks")
    ax.set_title(f"{result.meta.get('model')} / {result.meta['controller']['name']}: {int(ok.sum())} of {len(result)} ok")
    fig.tight_layout()
    paths.append(os.path.join(out, "servo_rms_hist.png"))
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)
    if result.kept.size:
        fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
        for j, task in enumerate(result.kept):
            r = result.trajectory(int(task))
            axes[0].semilogy(r.t, np.maximum(np.linalg.norm(r.servo_error, axis=-1), 1e-16), label=f"task {task}")
            axes[1].plot(r.t, r.u[:, 0], color=f"C{j % 10}")
        axes[0].axhline(result.meta["settle_tol"], color="k", ls=":", lw=0.8,
                        label=f"settling threshold {result.meta['settle_tol']:g}")
        axes[0].set_ylabel("|servo error|")
        axes[0].legend(fontsize=7)
        names = result.meta.get("input_names") or ["u0"]
        axes[1].set_ylabel(f"input {names[0]}")
        axes[1].set_xlabel("t (s)")
        fig.tight_layout()
        paths.append(os.path.join(out, "servo_error_kept.png"))
        fig.savefig(paths[-1], dpi=100)
        plt.close(fig)
    return paths


# ------------------------------------------------------------------------------------------------
# subcommands


def _demo_args(p):
    _add_run_options(p, tasks=256, horizon=3.5, dt=0.005, substeps=2, out=os.path.join("jaxctc-out", "demo"), keep=4)
    p.set_defaults(overwrite=True)  # the demo replaces its own earlier output (evaluate refuses without --overwrite)
    p.epilog = _defaults_help(["crane"])
    p.formatter_class = argparse.RawDescriptionHelpFormatter


def _demo_run(args) -> int:
    """Crane of the source text (Fig. 3.1) under LagrangeCTC, with a mismatched, disturbed plant."""
    return _run_batch(args, model_name="crane", controller_name="lagrange")


def _evaluate_args(p):
    p.add_argument("--model", required=True, help="example model (see 'jaxctc models')")
    p.add_argument("--controller", default="auto", choices=CONTROLLERS,
                   help="controller (default auto: lagrange (LagrangeCTC) when the task's realisation is "
                        "orthogonal, derivative_array (DerivativeArrayCTC) otherwise; see 'jaxctc models')")
    p.add_argument("--task", default=None, help="task form of the model (default: its default task)")
    _add_run_options(p, tasks=64, horizon=None, dt=None, substeps=1, out=os.path.join("jaxctc-out", "evaluate"), keep=2)
    p.epilog = _defaults_help()
    p.formatter_class = argparse.RawDescriptionHelpFormatter


def _evaluate_run(args) -> int:
    import jaxctc.models

    if args.model not in jaxctc.models.available():
        raise UsageError(f"unknown model {args.model!r}; available: {', '.join(jaxctc.models.available())}")
    return _run_batch(args, model_name=args.model, controller_name=args.controller, task_form=args.task)


def _models_args(p):
    pass


def _models_run(args) -> int:
    """The table of the shipped models and tasks from the metadata stored in each model's module
    (DIMS, DEFAULT_TASK, STRUCTURE; `Example.structure`): no model is built, nothing compiled."""
    import importlib
    import inspect

    import jaxctc.models
    from .models._base import task_info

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
    print("* default task.  auto: LagrangeCTC for an orthogonal realisation, DerivativeArrayCTC for a "
          "tangential or mixed one (a relative degree > 2; docs/theory.md, section 4D)")
    return 0


def _tune_args(p):
    p.add_argument("--model", default="crane", help="example model (see 'jaxctc models'; default crane)")
    p.add_argument("--controller", default="auto", choices=("auto", "lagrange", "discretization", "baumgarte"),
                   help="'lagrange' (K_alpha, K_beta), 'discretization' (K_P, K_D), or 'baumgarte' "
                        "(plant alpha, beta; crane only, tuning problem 1); default auto: lagrange for an orthogonal "
                        "default task, discretization otherwise")
    p.add_argument("--tasks", type=_positive_int, default=6,
                   help="number of train tasks (same number held out; default 6)")
    p.add_argument("--steps", type=_nonneg_int, default=30, help="optimiser steps (default 30)")
    p.add_argument("--lr", type=_positive_float, default=0.1, help="adam learning rate (on log gains; default 0.1)")
    p.add_argument("--t-final", type=_positive_float, default=1.5, help="rollout horizon in s (default 1.5)")
    p.add_argument("--seed", type=int, default=0, help="seed of the train/validation tasks (default 0)")
    p.add_argument("--checkpoint", action="store_true", help="jax.checkpoint the rollout scan body")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", default=os.path.join("jaxctc-out", "tune"),
                   help="output folder (default jaxctc-out/tune)")
    p.add_argument("--overwrite", action="store_true", help="replace the files of an earlier tuning run in OUT")


def _tune_run(args) -> int:
    """Gradient tuning (`jaxctc.tune`) of a shipped problem: gains.json, history.json, history.csv, loss.png."""
    import jaxctc.models

    if args.model not in jaxctc.models.available():
        raise UsageError(f"unknown model {args.model!r}; available: {', '.join(jaxctc.models.available())}")
    out = _writable_dir(args.out)  # checked (created, probe file written and removed) before any work
    if not args.overwrite:
        from ._results import ResultFileError

        for name in ("gains.json", "history.json"):
            if os.path.lexists(os.path.join(out, name)):
                raise ResultFileError(os.path.join(out, name), "holds the result of an earlier tuning run; pass "
                                                               "--overwrite to replace it, or use another --out")
    import json

    import numpy as np
    import optax

    from . import plot
    from .models import baumgarte_problem, servo_problem

    if args.controller == "auto":
        from .models._base import task_info

        mod = __import__(f"jaxctc.models.{args.model}", fromlist=["STRUCTURE"])
        info = task_info(mod.STRUCTURE[mod.DEFAULT_TASK])
        args.controller = "lagrange" if info["controller"] == "lagrange" else "discretization"
        print(f"controller: auto -> {args.controller} ({args.model}/{mod.DEFAULT_TASK}: {info['why']})")
    if args.controller == "baumgarte":
        if args.model != "crane":
            raise UsageError("--controller baumgarte is defined for --model crane only")
        prob = baumgarte_problem(n_train=args.tasks, n_val=args.tasks, t_final=args.t_final, seed=args.seed)
    else:
        prob = servo_problem(args.model, args.controller, n_train=args.tasks, n_val=args.tasks,
                             t_final=args.t_final, seed=args.seed)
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
        res = prob.run(steps=args.steps, optimizer=optax.adam(args.lr), checkpoint=bool(args.checkpoint),
                       val_every=max(1, args.steps // 10), callback=callback)
    finally:
        _Compiling.stop()
        bar.close()
    summary = dict(model=args.model, controller=args.controller, problem=prob.description,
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
    p.add_argument("--model", default="crane", help="example model (see 'jaxctc models'; default crane)")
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

    import jaxctc.models

    def usage(msg):  # a mistake in the arguments: one line, exit 2, as argparse does
        sys.stderr.write(f"jaxctc stability: error: {msg} (see 'jaxctc stability --help')\n")
        return EXIT_USAGE

    if args.model not in jaxctc.models.available():
        return usage(f"unknown model {args.model!r}; available: {', '.join(jaxctc.models.available())}")
    ex = jaxctc.models.get(args.model)
    if args.task is not None and args.task not in ex.tasks:
        return usage(f"model {args.model!r} has no task {args.task!r}; tasks: {', '.join(ex.tasks)}")
    names = [n for n, _ in args.grid]
    allowed = STABILITY_GAINS[args.controller] + ("dt",)
    if len(set(names)) != 2 or not set(names) <= set(allowed):
        return usage(f"--grid needs two different names among {', '.join(allowed)} for --controller "
                     f"{args.controller}, got {' '.join(names)}")
    out = _writable_dir(args.out)
    from . import plot
    from ._stability import stability_chart

    servo = ex.servo if args.task is None else ex.tasks[args.task]
    cls = jaxctc.LagrangeCTC if args.controller == "lagrange" else jaxctc.DiscretizationCTC
    make = functools.partial(_make_stability_controller, cls, ex.model, servo)
    t = time.perf_counter()
    chart = stability_chart(ex.model, make, ex.q0, ex.qd0, 0.0, args.dt, dict(args.grid), delay=args.delay,
                            substeps=args.substeps)
    wall = time.perf_counter() - t
    chart.save(os.path.join(out, "stability_chart.npz"))
    plot.plot_stability_chart(chart, title=f"{args.model}, {args.controller}, "
                                           + ("" if chart.dt is None else f"dt = {chart.dt:g} s, ")
                                           + f"delay {args.delay}").savefig(os.path.join(out, "stability_chart.png"),
                                                                            dpi=100)
    r = chart.spectral_radius
    print(f"jaxctc stability: {args.model} ({_task_name(ex, servo)}), {args.controller}, {r.size} grid points in "
          f"{wall:.1f} s: {int(chart.stable.sum())} stable (spectral radius < 1), radius {r.min():.4g} .. {r.max():.4g}")
    print(f"  wrote {out}/stability_chart.png, stability_chart.npz")
    return 0


class Subcommand(NamedTuple):
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


#: name -> Subcommand.  Add a subcommand with one line here.
SUBCOMMANDS: dict[str, Subcommand] = {
    "demo": Subcommand("evaluate a few hundred crane tasks (Fig. 3.1) under LagrangeCTC; summary, plots",
                       _demo_args, _demo_run),
    "evaluate": Subcommand("evaluate sampled tasks of an example model under a controller", _evaluate_args,
                           _evaluate_run),
    "models": Subcommand("list the example models with their sizes and tasks", _models_args, _models_run),
    "tune": Subcommand("gradient tuning of CTC servo gains or plant Baumgarte gains (optax)", _tune_args,
                       _tune_run),
    "stability": Subcommand("chart of the sampled closed loop's spectral radius over two gains or dt", _stability_args,
                            _stability_run),
}


def _file_backend() -> None:
    """matplotlib's non-interactive Agg backend (the command line only writes files), unless the
    user chose a backend with MPLBACKEND or pyplot is already imported."""
    if os.environ.get("MPLBACKEND") or "matplotlib.pyplot" in sys.modules:
        return
    import matplotlib

    matplotlib.use("Agg")


def cache_dir() -> Optional[str]:
    """The folder of JAX's persistent compilation cache the command line uses: $JAXCTC_CACHE_DIR,
    else $XDG_CACHE_HOME/jaxctc/jax (~/.cache/jaxctc/jax); None when JAXCTC_NO_CACHE=1."""
    if os.environ.get("JAXCTC_NO_CACHE", "") not in ("", "0"):
        return None
    if os.environ.get("JAXCTC_CACHE_DIR"):
        return os.environ["JAXCTC_CACHE_DIR"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxctc", "jax")


def _enable_cache() -> Optional[str]:
    """Turn on JAX's persistent compilation cache in `cache_dir()` (command line only: importing
    jaxctc never does); a second run of the same command loads its executables from disk."""
    path = cache_dir()
    if path is None:
        return None
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None  # no cache rather than no run
    import jax

    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # the small compiles add up
    return path


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser with one subparser per entry of `SUBCOMMANDS`."""
    parser = _Parser(prog="jaxctc", description="Computed torque control in redundant coordinates: batch tools.")
    from . import __version__

    parser.add_argument("--version", action="version", version=f"jaxctc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, cmd in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=cmd.help, description=cmd.help)
        cmd.add_arguments(p)
        p.set_defaults(_run=cmd.run)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the `jaxctc` command (``[project.scripts]``); returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    prog = f"jaxctc {args.command}"
    _file_backend()
    if args.command != "models":
        _enable_cache()
    try:
        from ._status import SolverError

        errors = (ValueError, TypeError, OSError, KeyError, SolverError)
    except Exception:  # pragma: no cover
        errors = (ValueError, TypeError, OSError, KeyError)
    from ._results import ResultFileError

    try:
        return int(args._run(args) or 0)
    except UsageError as e:  # a mistake in the arguments: as argparse's errors
        sys.stderr.write(f"{prog}: error: {' '.join(str(e).split())} (see '{prog} --help')\n")
        return EXIT_USAGE
    except ResultFileError as e:  # a bad or busy result/checkpoint file, or one in the way: one line, usage code
        sys.stderr.write(f"{prog}: error: {' '.join(str(e).split())}\n")
        return EXIT_USAGE
    except KeyboardInterrupt:
        out = getattr(args, "out", None)
        hint = f"; finished chunks are kept in {os.path.join(out, 'checkpoint')}, rerun with --resume" if out else ""
        sys.stderr.write(f"{prog}: interrupted{hint}\n")
        return 130
    except errors as e:
        msg = " ".join(str(e).split()) or type(e).__name__
        sys.stderr.write(f"{prog}: error: {msg}\n")
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
