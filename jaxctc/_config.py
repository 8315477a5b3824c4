"""float64 by default, and the XLA compile options of jaxctc's programs.

The direct-discretization Newton matrix is badly conditioned (cond ~ h^-5 for a relative-degree-4
output), and float32 gives wrong inputs, so jaxctc enables `jax_enable_x64` when imported.  Set
the environment variable ``JAXCTC_DISABLE_X64=1`` before importing jaxctc to keep JAX's float32
default (at your own risk).
"""

import functools
import os
from typing import Callable, Optional

import jax

ENV_VAR = "JAXCTC_DISABLE_X64"


def enable_x64() -> bool:
    """Enable float64 unless the user opted out; return whether x64 is on."""
    if os.environ.get(ENV_VAR, "").strip().lower() not in ("1", "true", "yes"):
        jax.config.update("jax_enable_x64", True)
    return bool(jax.config.jax_enable_x64)


# ------------------------------------------------------------------------------------------------
# XLA compile options of jaxctc's own programs

#: XLA options jaxctc compiles its own programs with (`jaxctc.jit` and every jitted entry point:
#: the eager `closed_loop`, `inverse_dynamics`, `evaluate`, `tune`, the command line).  On CPU,
#: XLA's classic loop emitters instead of its newer MLIR fusion emitters: each of the ~100 fused
#: kernels of a control step then costs less to generate, about 35 % less XLA compile time for a
#: closed-loop configuration and 35 % less CPU time over the CTC and reliability tests (bench/NOTES.md,
#: round 8), with the same run time (the benchmark has used them since round 4, -15 % W1 CPU time).
#: The results agree to round-off (the emitters order a few operations differently: 1 ulp).
#: Options of another backend's compiler are ignored there.  Set the environment variable
#: ``JAXCTC_XLA_DEFAULTS=1`` to compile with XLA's defaults; an option the user sets in
#: ``XLA_FLAGS`` wins; an option this XLA does not know is dropped (checked once per process).
COMPILER_OPTIONS: dict = {"xla_cpu_use_fusion_emitters": False}

XLA_DEFAULTS_ENV_VAR = "JAXCTC_XLA_DEFAULTS"

def compiler_options() -> dict:
    """The `COMPILER_OPTIONS` in force in this process: without those the user set in XLA_FLAGS
    and those this XLA does not know (one trivial compile, once, at the first call: the backend
    is not initialised at import); {} with JAXCTC_XLA_DEFAULTS=1."""
    return dict(_options_in_force())


@functools.cache
def _options_in_force() -> tuple:
    if os.environ.get(XLA_DEFAULTS_ENV_VAR, "").strip().lower() in ("1", "true", "yes"):
        return ()
    user = os.environ.get("XLA_FLAGS", "")
    opts = []
    for name, value in COMPILER_OPTIONS.items():
        if f"--{name}" in user:
            continue
        try:
            jax.jit(lambda: 0, compiler_options={name: value}).lower().compile()
        except Exception:  # noqa: BLE001 - an XLA without this option: compile without it
            continue
        opts.append((name, value))
    return tuple(opts)


def add_xla_flags(options: dict) -> None:
    """Append ``--name=value`` for each option to the environment's XLA_FLAGS (an option already
    there wins): the options for every program of a process (the test session, the benchmark);
    call it before JAX starts its backend."""
    flags = os.environ.get("XLA_FLAGS", "")
    for name, value in options.items():
        if f"--{name}" not in flags:
            flags += f" --{name}={str(value).lower() if isinstance(value, bool) else value}"
    os.environ["XLA_FLAGS"] = flags.strip()


def _top_level() -> bool:
    """True outside every JAX transformation (JAX accepts compile options only on a top-level
    jit); False where that cannot be told."""
    try:
        from jax._src import core

        return bool(core.trace_state_clean())
    except Exception:  # noqa: BLE001 - a JAX without this internal: the plain jit, always valid
        return False


class _Jit:
    """`jax.jit(fun, **kwargs)` that compiles with `compiler_options()` when called at top level
    (JAX refuses compile options on a jit nested in a trace: there the caller's compile decides);
    both jitted functions are built at their first use (the options need the backend, which
    must not start at import).  Other attributes (``lower``, ``trace``, ``_cache_size``, ...) are
    those of the top-level one."""

    def __init__(self, fun: Callable, kwargs: dict, keep: bool = True):
        self._fun, self._kwargs, self._jitted, self._keep = fun, kwargs, {}, keep
        functools.update_wrapper(self, fun)

    def _options(self):
        """The compile options of a top-level call: the explicit ones, else `compiler_options()`."""
        return self._kwargs.get("compiler_options", compiler_options() or None)

    def _get(self, top: bool = True):
        if top not in self._jitted:
            kwargs = dict(self._kwargs)
            if top:
                kwargs["compiler_options"] = self._options()
            self._jitted[top] = jax.jit(self._fun, **kwargs)
        return self._jitted[top]

    def __call__(self, *args, **kwargs):
        top = _top_level()
        if top and self._keep:  # a program stored by an earlier process (`_export_cache`)
            from . import _export_cache

            base = _export_cache.folder()
            if base is not None:
                out = _export_cache.call(self._fun, self._kwargs, self._options(), base, args, kwargs)
                if out is not NotImplemented:
                    return out
        return self._get(top)(*args, **kwargs)

    def __getattr__(self, name):
        if name.startswith("__") or name in ("_fun", "_kwargs", "_jitted", "_keep"):
            raise AttributeError(name)
        return getattr(self._get(), name)


def jit(fun: Optional[Callable] = None, *, keep: bool = True, **kwargs) -> Callable:
    """`jax.jit` with jaxctc's `compiler_options` (private: jaxctc's own programs; the public
    `jaxctc.jit` adds the `SolverError` re-raise).  ``@jit`` or ``@jit(static_argnames=...)``;
    an explicit ``compiler_options`` is used as given.  keep: a top-level call goes through the
    stored programs of `_export_cache` when JAX's persistent compilation cache is on."""
    if fun is None:
        return functools.partial(jit, keep=keep, **kwargs)
    return _Jit(fun, kwargs, keep)
