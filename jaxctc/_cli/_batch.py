"""The options and the batch run shared by the subcommands of the command line."""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from typing import Optional

from ._common import (EXIT_ERROR, UsageError, _nonneg_float, _nonneg_int, _positive_float, _positive_int, _seed,
                      controller_class)


# ------------------------------------------------------------------------------------------------
# shared pieces


CONTROLLERS = ("auto", "lagrange", "derivative_array", "discretization")

#: fallbacks of the per-model defaults (`jaxctc.models.Example.cli_defaults`)
FALLBACK_DEFAULTS = {"disturbance": 0.0, "noise": 0.0, "dt": 0.005}

#: From this many tasks on, a line before and after sampling them (about 10 s per million tasks).
SAMPLE_NOTICE = 100_000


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
    if model_names is None:
        d = FALLBACK_DEFAULTS
        lines.append(f"  a model of yours (--model FILE.py:FACTORY): its Example.cli_defaults, else --disturbance "
                     f"{d['disturbance']:g} --noise {d['noise']:g} --dt {d['dt']:g} --horizon t_final and the "
                     "controller's own gains; --controller auto computes jaxctc.task_structure at its start")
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
    p.add_argument("--seed", type=_seed, default=0, help="seed of the task sampler, in [0, 2**62] (default 0)")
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
    p.add_argument("--bounds", choices=("model", "none"), default="model",
                   help="input bounds of LagrangeCTC and DerivativeArrayCTC: 'model' (default: the model's "
                        "input_bounds, e.g. the crane's cables only pull) or 'none' (unbounded)")
    p.add_argument("--screen", action="store_true",
                   help="before the closed loop, screen the tasks against the model's input bounds (jaxctc.feasibility: "
                        "the unbounded open-loop inverse dynamics) and print how many need a slack cable")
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


def _make_controller(name: str, ex, servo, task: str, gains: dict, dt: float, say=print, bounds: str = "none"):
    """The controller `name` for the task; "auto": the shared rule of `jaxctc.auto_controller` and
    `inverse_dynamics` without method on the task's structure at the
    example's start."""
    import dataclasses

    from .._status import Status

    info = ex.task_info(task) if task in ex.structure else None
    if name == "auto":
        from .._auto import CLI_NAMES, choose

        try:
            _, chosen, why = choose(ex.model, servo, ex.q0, ex.qd0, 0.0, where="--controller auto")
        except ValueError as e:  # a non-minimum-phase task, or no structure found
            raise UsageError(str(e)) from None
        name = CLI_NAMES[chosen.__name__]
        say(f"controller: auto -> {name} ({ex.name}/{task}: {why})")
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
    if bounds == "model" and "bounds" in fields and getattr(ex.model, "input_bounds", None) is not None:
        kw["bounds"] = "model"  # --bounds model: the model's input limits (issue 36)
    if name == "derivative_array" and info is not None:
        kw["relative_degree"] = tuple(int(r) for r in info["relative_degree"])
    try:  # a bad --gain value (negative, zero where not allowed, not finite): a usage error, before any work
        if name == "derivative_array" and info is None:
            controller = cls.for_task(ex.model, servo, ex.q0, ex.qd0, 0.0, **kw)
        else:
            controller = cls(ex.model, servo, **{k: (float(v) if not isinstance(v, (tuple, int, str)) else v)
                                                 for k, v in kw.items()})
        from .. import _checks

        _checks.controller_gains(controller, cls.__name__)
    except (ValueError, TypeError) as e:
        bad = [k for k in gains if f"'{k}'" in str(e)]  # the user's --gain that the message names
        if not bad:
            raise
        raise UsageError(f"--gain {bad[0]}={gains[bad[0]]:g}: {' '.join(str(e).split())}") from None
    return controller


def _run_batch(args, *, model: str, controller_name: str, task_form: Optional[str] = None) -> int:
    """Sample --tasks tasks of the `Example` that `model` names (`load_model`: a shipped name,
    FILE.py:FACTORY or module:FACTORY), evaluate them in closed loop, print the scenario and the
    summary, write result.npz and the plots (`_report.write_plots`); the exit code.  The model is
    built after `jax.distributed.initialize` (--distributed), which must come before any JAX
    computation."""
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
    from ._user_model import load_model

    ex = load_model(model)
    import jax.numpy as jnp

    from .._batch.evaluate import evaluate
    from .._options import LoopOptions
    from .._simulate import Plant
    from .._batch.tasks import TaskSet

    servo = ex.servo
    if task_form is not None:
        if task_form not in ex.tasks:
            raise UsageError(f"model {ex.name!r} has no task {task_form!r}; tasks: {list(ex.tasks)}")
        servo = ex.tasks[task_form]
    task = _task_name(ex, servo)
    d = dict(FALLBACK_DEFAULTS, horizon=ex.t_final, **ex.cli_defaults)  # the model's defaults, then the options
    dt, horizon = (d["dt"] if args.dt is None else args.dt), (d["horizon"] if args.horizon is None else args.horizon)
    disturbance, noise = (d["disturbance"] if args.disturbance is None else args.disturbance,
                          d["noise"] if args.noise is None else args.noise)
    samples = _samples(horizon, dt)
    # chunk: never more than the tasks (evaluate pads a chunk to its full size)
    chunk, n_keep = min(args.tasks, args.chunk_size or 64), min(args.keep, args.tasks)
    _check_memory(samples, args.tasks, chunk, n_keep, ex.dims, _task_bytes(ex, servo), horizon, dt)
    say = print if jax.process_index() == 0 else (lambda *a, **k: None)
    controller = _make_controller(controller_name, ex, servo, task, dict(args.gain), dt, say, bounds=args.bounds)
    say(f"model {ex.name}/{task}: {args.tasks} tasks, horizon {horizon:g} s, dt {dt:g} s, disturbance {disturbance:g}, "
        f"noise {noise:g}, settle_tol {args.settle_tol:g}")
    from . import _report
    ts = jnp.arange(samples, dtype=float) * dt  # (float: also under strict dtype promotion)
    t0 = time.perf_counter()
    if args.tasks >= SAMPLE_NOTICE:  # one compiled program over every task: say so before it runs
        say(f"sampling {args.tasks} tasks (reachability projections, one program over all of them) ...", flush=True)
    try:
        tasks = TaskSet.sample(ex, args.tasks, args.seed, servo=servo, target_radius=args.target_radius,
                               param_spread=args.param_spread)
    except ValueError as e:  # targets out of reach: --target-radius too large for the model
        if "reachable" not in str(e):
            raise
        raise UsageError(f"--target-radius {args.target_radius:g}: {' '.join(str(e).split())}") from None
    if args.tasks >= SAMPLE_NOTICE:
        say(f"  sampled in {time.perf_counter() - t0:.1f} s", flush=True)
    say(_report.scenario(ex, task, servo, controller, tasks, horizon=horizon, dt=dt, substeps=args.substeps,
                         disturbance=disturbance, noise=noise))
    if getattr(args, "screen", False):  # issue 36: which tasks need an input beyond its bounds
        if getattr(ex.model, "input_bounds", None) is None:
            say("screen: the model has no input bounds")
        else:
            from .._batch.feasibility import feasibility
            say("screen: " + feasibility(ex.model, servo, tasks, ts, chunk_size=chunk).summary())
    keep = list(range(n_keep))
    if jax.process_index() == 0:
        _Compiling.start(f"compiling the closed loop of {type(controller).__name__} on {ex.name} (first chunk)")
    try:
        result = evaluate(
            Plant(ex.model), controller, tasks, ts, substeps=args.substeps,
            options=LoopOptions(disturbance_std=disturbance, noise_std=noise), chunk_size=chunk, settle_tol=args.settle_tol, keep=keep, progress=not args.no_progress,
            checkpoint=ckdir, resume=args.resume,
            metadata=dict(model=ex.name, model_spec=getattr(args, "model", ex.name), task=task, seed=args.seed,
                          command=" ".join(sys.argv[1:]) or None, **_report.servo_meta(ex, servo)),
            on_chunk=lambda i, n: _Compiling.stop())
    finally:
        _Compiling.stop()
    wall = time.perf_counter() - t0
    if jax.process_index() != 0:
        return 0
    path = result.save(result_path, overwrite=args.overwrite)
    remove_checkpoint(ckdir)  # the result is written: the chunks are no longer needed
    print(_report.summary_table(result, ex, servo))
    print(f"wall time {wall:.1f} s for {len(result)} tasks ({result.meta['devices']} device(s), "
          f"chunk {result.meta['chunk_size']})")
    print(f"result: {path}")
    if not args.no_plots:
        for p in _report.write_plots(result, out, ex, servo, tasks):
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


# ------------------------------------------------------------------------------------------------
# memory guard: the run's size against the machine's memory, before anything is allocated or sampled

#: Most samples (horizon / dt + 1) of one rollout: the step indices (`first_failure`) are int32.
MAX_SAMPLES = 2**31 - 1
#: XLA's temporaries (RK4 stages, solves, the metrics' reductions) over a chunk's stored rollouts.
ROLLOUT_FACTOR = 2
#: Copies of the kept trajectories held at once: the finished chunks', the gathered result's, and
#: the plots' (a fraction of one).
KEPT_COPIES = 3
#: Peak memory of `TaskSet.sample` per task, in multiples of one task's stored arrays (the
#: vmapped Newton projections at t = 0 and t = T; measured 6 to 9 for the shipped models).
SAMPLER_FACTOR = 10
#: `jaxctc tune`: the train and validation rollouts with the forward-mode tangents of its two
#: tuned gains (1 + 2 trajectories), times ROLLOUT_FACTOR.
TUNE_FACTOR = 3 * ROLLOUT_FACTOR


def _cgroup_limit() -> Optional[float]:
    """The memory limit of this process's cgroup (v2 memory.max or v1 memory.limit_in_bytes), if any."""
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(path) as fh:
                text = fh.read().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < 2**60:  # "max" or a huge number: no limit
            return float(text)
    return None


def _physical_memory() -> float:
    """Bytes of memory this process may use: the machine's physical memory (16 GiB when the OS
    does not say), or less where a cgroup memory limit or an address-space limit (ulimit -v) is set."""
    try:
        have = float(os.sysconf("SC_PAGE_SIZE")) * float(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover
        have = 16.0 * 2**30
    limits = [_cgroup_limit()]
    try:
        import resource

        limits += [float(resource.getrlimit(r)[0]) for r in (resource.RLIMIT_AS, resource.RLIMIT_DATA)
                   if resource.getrlimit(r)[0] != resource.RLIM_INFINITY]
    except (ImportError, ValueError, OSError):  # pragma: no cover
        pass
    return min([have] + [x for x in limits if x is not None and x > 0])


def _samples(horizon: float, dt: float, names=("--horizon", "--dt")) -> int:
    """horizon / dt + 1 control samples: UsageError beyond `MAX_SAMPLES` (or not finite), or below 2."""
    ratio = horizon / dt
    if not math.isfinite(ratio) or ratio + 1 > MAX_SAMPLES:
        raise UsageError(f"{names[0]} {horizon:g} s at {names[1]} {dt:g} s: expected at most {MAX_SAMPLES} samples "
                         f"(2**31 - 1: step indices are int32), got {ratio + 1:.4g} samples")
    n_steps = int(round(ratio))
    if n_steps < 2:
        raise UsageError(f"{names[0]} {horizon} with {names[1]} {dt} gives fewer than 2 samples")
    return n_steps + 1


def _task_bytes(ex, servo) -> int:
    """Bytes of one sampled task's arrays in float64: q0, qd0, the servo and plant params, the key."""
    import jax
    import numpy as np

    leaves = jax.tree_util.tree_leaves((servo.params, ex.model.params))
    return 8 * (2 * ex.dims.n + sum(int(np.size(x)) for x in leaves)) + 8


def _gb(x: float) -> str:
    return f"{x / 1e9:.3g} GB"


def _check_memory(samples: int, tasks: int, chunk: int, keep: int, dims, task_bytes: int, horizon: float,
                  dt: float) -> None:
    """Refuse (`UsageError`, exit 2) a run whose estimated memory exceeds this machine's
    (`_physical_memory`), before anything is allocated or sampled.  The estimate, in float64:

    - rollouts of a chunk: samples x chunk x (t, q, qd, u, lam, servo and constraint errors,
      status: 2 (n + m + l + 1) values) per sample, times `ROLLOUT_FACTOR` for XLA's temporaries;
    - kept trajectories (--keep K): K full trajectories of the same size, `KEPT_COPIES` copies;
    - task arrays (--tasks B): B x (`SAMPLER_FACTOR` x one task's arrays, the sampler's peak, plus
      the per-task metrics).

    The message (one line) names the option that tips the estimate over: --keep when the rollouts
    and the task arrays alone fit, else --tasks when the task arrays are the larger part, else
    --horizon / --dt (the samples); with the largest value of it that fits with the others as
    given, and the value asked for."""
    per_sample = 8 * 2 * (dims.n + dims.m + dims.l + 1)
    per_task = SAMPLER_FACTOR * task_bytes + 2 * 8 * (7 + 2 * dims.l)
    parts = dict(rollouts=ROLLOUT_FACTOR * float(samples) * chunk * per_sample,
                 kept=KEPT_COPIES * float(samples) * keep * per_sample, tasks=float(tasks) * per_task)
    need, have = sum(parts.values()), _physical_memory()
    if need <= have:
        return
    values = per_sample // 8
    detail = (f"memory estimate {_gb(need)}, more than the {_gb(have)} of memory available to this process: "
              "rollouts of a chunk "
              f"{_gb(parts['rollouts'])} ({chunk} tasks x {samples} samples x {values} float64, x{ROLLOUT_FACTOR} for "
              f"XLA's temporaries), kept trajectories {_gb(parts['kept'])} ({keep} x {samples} samples x {values} "
              f"float64, x{KEPT_COPIES} copies), task arrays {_gb(parts['tasks'])} ({tasks} tasks x {per_task} bytes "
              "while sampling)")
    if parts["rollouts"] + parts["tasks"] <= have:  # the kept trajectories tip it over: --keep
        most = int((have - parts["rollouts"] - parts["tasks"]) // (KEPT_COPIES * samples * per_sample))
        raise UsageError(f"--keep {keep}: expected at most {most} kept trajectories of {samples} samples on this "
                         f"machine, got {keep} ({detail}); lower --keep, or --horizon, or raise --dt")
    if parts["tasks"] > parts["rollouts"]:  # the task arrays: --tasks
        most = int((have - parts["rollouts"] - parts["kept"]) // per_task)
        raise UsageError(f"--tasks {tasks}: expected at most {max(most, 0)} tasks on this machine, got {tasks} "
                         f"({detail}); lower --tasks (several runs with other --seed values add up)")
    # the rollouts of a chunk (and with them the kept trajectories): the samples, --horizon / --dt
    most = int((have - parts["tasks"]) // ((ROLLOUT_FACTOR * chunk + KEPT_COPIES * keep) * per_sample))
    bound = f"at most {max(most, 0)} samples" + (f" (--horizon <= {(most - 1) * dt:.4g} s at this --dt)"
                                                 if most >= 2 else "")
    raise UsageError(f"--horizon {horizon:g} s at --dt {dt:g} s: expected {bound} with {chunk} tasks per chunk and "
                     f"--keep {keep} on this machine, got {samples} samples ({detail}); lower --horizon, raise --dt, "
                     "or lower --chunk-size or --keep")


def _check_tune_size(args, problem, ex) -> None:
    """`jaxctc tune`'s --t-final and --tasks against `MAX_SAMPLES` and the memory (`_check_tune_memory`)
    before the tuning problem (`problem`: `servo_problem` or `baumgarte_problem`, at its default dt)
    is built or sampled; `ex`: the `Example` of --model."""
    import inspect

    dt = getattr(inspect.signature(problem).parameters.get("dt"), "default", None)
    if not isinstance(dt, float):  # not a shipped problem (a stand-in): nothing to estimate
        return
    samples = _samples(args.t_final, dt, ("--t-final", "dt"))
    _check_tune_memory(samples, args.tasks, ex.dims, _task_bytes(ex, ex.servo), args.t_final, dt)


def _check_tune_memory(samples: int, tasks: int, dims, task_bytes: int, t_final: float, dt: float) -> None:
    """`jaxctc tune`: refuse (`UsageError`) when the train and validation rollouts (2 x --tasks
    tasks at once, with forward-mode tangents: `TUNE_FACTOR`) and their sampling exceed this
    machine's memory."""
    per_sample = 8 * 2 * (dims.n + dims.m + dims.l + 1)
    per_task = TUNE_FACTOR * float(samples) * per_sample + SAMPLER_FACTOR * task_bytes
    need, have = 2 * tasks * per_task, _physical_memory()
    if need <= have:
        return
    most_tasks = int(have // (2 * per_task))
    most_samples = int((have / (2 * tasks) - SAMPLER_FACTOR * task_bytes) // (TUNE_FACTOR * per_sample))
    other = f", or --t-final <= {(most_samples - 1) * dt:.4g} s with {tasks} tasks" if most_samples >= 2 else ""
    raise UsageError(
        f"--tasks {tasks} with --t-final {t_final:g} s ({samples} samples at dt {dt:g} s): expected at most "
        f"{max(most_tasks, 0)} tasks at this --t-final{other}, on this machine (memory estimate {_gb(need)} for {2 * tasks} train and validation rollouts of "
        f"{samples} samples x {per_sample // 8} float64, x{TUNE_FACTOR} for the gradient's tangents and XLA's "
        f"temporaries, more than the {_gb(have)} of memory available to this process); lower --tasks or --t-final")


def _task_name(ex, servo) -> str:
    for k, v in ex.tasks.items():
        if v is servo:
            return k
    return "custom"
