"""The `jaxctc` command line: batch evaluation of example tasks, result files and plots.

    jaxctc demo [--out DIR] [--tasks N]          crane tasks under LagrangeCTC, summary, plots
    jaxctc evaluate --model NAME [--controller auto] --tasks N --seed S --out DIR [...]
    jaxctc models                                 the example models, their sizes and tasks
    jaxctc tune --model NAME --controller NAME --tasks N --steps K --out DIR   gradient gain tuning
    jaxctc stability --model NAME --grid NAME=a:b:n NAME=a:b:n                 spectral-radius chart

--model (evaluate, tune, stability) is a shipped model's name or a model of yours,
FILE.py:FACTORY or package.module:FACTORY: a function with no arguments that returns a
`jaxctc.models.Example` (`_user_model.load_model`; a missing file, attribute, a factory that
raises or returns something else: one line, exit 2).  Its names and units
(`Model(names=, units=)`, `ServoConstraint(names=, units=)`) label the tables and plots.
evaluate and demo print a scenario paragraph, a table of quantiles p0 .. p100 with units and
write result.npz and plots (servo outputs against their reference, mechanism snapshots, an
animated GIF): `_report`.

Every subcommand is one entry of `SUBCOMMANDS`: a help line, a function that adds its arguments
to an `argparse` parser and a function that runs it (returns the exit code).  To add one, write
those two functions and add a line to the table.

Plots are written to files: unless MPLBACKEND is set, `main` selects matplotlib's
non-interactive Agg backend before anything imports pyplot.

Errors print one line "jaxctc <cmd>: error: ..." on stderr.  Exit codes: 0 success; 1 a failed
run (a solver error, out of memory) or a batch in which every task failed; 2 every usage error
(`UsageError`: unknown model or task, bad values (a --gain out of range, a --horizon beyond
2**31 - 1 samples, a run whose memory estimate exceeds this machine's: `_batch._check_memory`),
a controller the task cannot use, an unwritable or occupied output folder; argparse's own
errors too).

`--controller auto` applies the rule of `jaxctc.auto_controller` to
`jaxctc.task_structure` at the example's start: LagrangeCTC for an orthogonal realisation,
DerivativeArrayCTC otherwise, a non-minimum-phase task refused (exit 2); `jaxctc models` shows
the same rule's choice from the structure stored with each example (`Example.structure`,
`Example.task_info`).  Model-dependent defaults come from `Example.cli_defaults`.  The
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
from typing import Callable, NamedTuple, Optional, Sequence

__all__ = ["main", "SUBCOMMANDS", "Subcommand", "build_parser", "UsageError", "cache_dir"]

from ._common import EXIT_ERROR, EXIT_USAGE, UsageError, _Parser
from ._invert import invert_args, invert_run
from ._commands import (
    _demo_args,
    _demo_run,
    _evaluate_args,
    _evaluate_run,
    _models_args,
    _models_run,
    _stability_args,
    _stability_run,
    _tune_args,
    _tune_run,
)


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
    "invert": Subcommand("open-loop inputs of one task (stable inversion where it is non-minimum phase)",
                         invert_args, invert_run),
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


def _float64() -> None:
    """The command line is a program, not a library: it switches JAX's x64 mode on (unless the
    user asked for float32 with JAXCTC_DISABLE_X64=1)."""
    import jax

    from .._config import float32_allowed

    if not float32_allowed():
        jax.config.update("jax_enable_x64", True)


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
    from .._version import __version__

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
    _float64()
    if args.command != "models":
        _enable_cache()
    try:
        from .._status import SolverError

        errors = (ValueError, TypeError, OSError, KeyError, MemoryError, SolverError)
    except Exception:  # pragma: no cover
        errors = (ValueError, TypeError, OSError, KeyError, MemoryError)
    from .._batch.results import ResultFileError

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
