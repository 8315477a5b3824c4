"""The options and the batch run shared by the subcommands of the command line."""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Optional

from ._common import EXIT_ERROR, UsageError, _nonneg_float, _nonneg_int, _positive_float, _positive_int, controller_class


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
    from .._batch.evaluate import DEFAULT_SETTLE_TOL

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

    from .._status import Status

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
    cls = controller_class(name)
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
        return cls.for_task(ex.model, servo, ex.q0, ex.qd0, 0.0, **kw)
    return cls(ex.model, servo, **{k: (float(v) if not isinstance(v, (tuple, int)) else v) for k, v in kw.items()})


def _run_batch(args, *, model_name: str, controller_name: str, task_form: Optional[str] = None) -> int:
    out = _writable_dir(args.out)
    from .._batch.results import check_overwrite
    from .._batch.checkpoint import checkpoint_run_id, remove_checkpoint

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
    from .._batch.evaluate import evaluate
    from .._options import LoopOptions
    from .._simulate import Plant
    from .._batch.tasks import TaskSet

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
            Plant(ex.model), controller, tasks, ts, substeps=args.substeps,
            options=LoopOptions(disturbance_std=disturbance, noise_std=noise), chunk_size=args.chunk_size, settle_tol=args.settle_tol, keep=keep, progress=not args.no_progress,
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
    `Trajectory` stores per sample: t, q, qd, u, lam, servo and constraint errors, status) would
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
