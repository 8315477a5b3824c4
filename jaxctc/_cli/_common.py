"""Exit codes, usage errors and argument types of the command line."""

from __future__ import annotations

import argparse
import sys

EXIT_ERROR = 1
EXIT_USAGE = 2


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


def _integer(text: str) -> int:
    """An integer from its text: "100000000", or an exact integer in float notation ("1e8")."""
    try:
        return int(text)
    except ValueError:
        v = float(text)  # ValueError for anything else
        if not (v.is_integer() and abs(v) <= 2**53):  # 2.5, inf, nan, or beyond exact float integers
            raise ValueError(text) from None
        return int(v)


#: --seed: the task samplers take seeds in [0, MAX_SEED] (jax.random.PRNGKey takes 64-bit
#: integers, numpy's generators non-negative ones; the validation sets use seed + 1000).
MAX_SEED = 2**62

_positive_int = _number(_integer, lambda v: v >= 1, "a positive integer")
_nonneg_int = _number(_integer, lambda v: v >= 0, "an integer >= 0")
_seed = _number(_integer, lambda v: 0 <= v <= MAX_SEED, "an integer in [0, 2**62]")
_positive_float = _number(float, lambda v: 0 < v < float("inf"), "a positive number")
_nonneg_float = _number(float, lambda v: 0 <= v < float("inf"), "a number >= 0")


def controller_class(name: str):
    """The controller class the command line calls `name`: the one table from the command line's
    names (--controller, `Example.task_info`'s "controller", the per-model gain defaults) to the
    objects of the Python API, which takes no names."""
    from .._method.derivative_array import DerivativeArrayCTC
    from .._method.discretization_ctc import DiscretizationCTC
    from .._method.multipliers import LagrangeCTC

    return {"lagrange": LagrangeCTC, "derivative_array": DerivativeArrayCTC, "discretization": DiscretizationCTC}[name]
