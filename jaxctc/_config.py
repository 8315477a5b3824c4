"""float64 and the XLA compile options of jaxctc's programs.

The direct-discretization Newton matrix is badly conditioned (cond ~ h^-5 for a relative-degree-4
output), and float32 gives wrong inputs, so jaxctc computes in float64.  Importing jaxctc changes
no JAX setting: switch JAX's x64 mode on once at the start of a program, before creating arrays,

    import jax
    jax.config.update("jax_enable_x64", True)

(or set ``JAX_ENABLE_X64=1`` in the environment).  A jaxctc entry point called with x64 off raises
`Float64Error` saying so.  To compute in float32 anyway (at your own risk: the discretization
methods then give wrong inputs), set ``JAXCTC_DISABLE_X64=1``.  The command line switches x64
on itself.
"""

import functools
import os
from typing import Callable, Optional

import jax
import numpy as np

ENV_VAR = "JAXCTC_DISABLE_X64"


class Float64Error(RuntimeError):
    """A jaxctc entry point was called while JAX's x64 mode is off."""


def float32_allowed() -> bool:
    """True when the user opted into float32 (``JAXCTC_DISABLE_X64=1``)."""
    return os.environ.get(ENV_VAR, "").strip().lower() in ("1", "true", "yes")


def require_x64(where: str) -> None:
    """Raise `Float64Error` when JAX's x64 mode is off and the user did not opt into float32."""
    if not jax.config.jax_enable_x64 and not float32_allowed():
        raise Float64Error(
            f"{where}: jaxctc computes in float64, but JAX's x64 mode is off (float32 gives wrong inputs "
            f"on badly conditioned problems). Switch it on once at the start of your program, before "
            f"creating arrays: jax.config.update(\"jax_enable_x64\", True), or set JAX_ENABLE_X64=1 in the "
            f"environment. To compute in float32 anyway, set {ENV_VAR}=1.")


# ------------------------------------------------------------------------------------------------
# XLA compile options of jaxctc's own programs

#: XLA options jaxctc compiles its own programs with (every jitted entry point: the eager
#: `closed_loop`, `inverse_dynamics`, `evaluate`, `tune`, the command line).  On CPU, XLA's
#: classic loop emitters instead of its newer MLIR fusion emitters: each of the ~100 fused kernels
#: of a control step costs less to generate (about a third less compile time, the same run time;
#: bench/NOTES.md), and results agree to round-off.  Pass them to a `jax.jit` of your own as
#: ``jax.jit(f, compiler_options=jaxctc.COMPILER_OPTIONS)``.  Options of another backend's compiler
#: are ignored there.  ``JAXCTC_XLA_DEFAULTS=1`` compiles with XLA's defaults; an option set in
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


_NESTED = "compiler_options` can only be passed to top-level"


def staging() -> bool:
    """True inside a trace that stages operations into a program (a caller's `jax.jit`): there an
    operation on constants gives a tracer.  False at top level, under `jax.vmap` / `jax.grad` of
    concrete values and under `jax.ensure_compile_time_eval`."""
    return isinstance(jax.lax.add(np.int32(0), np.int32(0)), jax.core.Tracer)


class _Jit:
    """`jax.jit(fun, **kwargs)` that compiles with `compiler_options()` when called at top level.
    JAX refuses compile options on a jit nested in a trace (a ValueError at trace time): there the
    plain jit is used and the caller's compile decides.  Both are built at their first use (the
    options need the backend, which must not start at import).  Other attributes (``lower``,
    ``trace``, ...) are those of the top-level one."""

    def __init__(self, fun: Callable, kwargs: dict):
        self._fun, self._kwargs, self._jitted = fun, kwargs, {}
        functools.update_wrapper(self, fun)

    def _get(self, top: bool = True):
        if top not in self._jitted:
            kwargs = dict(self._kwargs)
            if top:
                kwargs["compiler_options"] = kwargs.get("compiler_options", compiler_options() or None)
            self._jitted[top] = jax.jit(self._fun, **kwargs)
        return self._jitted[top]

    def __call__(self, *args, **kwargs):
        if not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((args, kwargs))):
            try:
                return self._get(True)(*args, **kwargs)
            except ValueError as e:  # inside a trace of the caller's with concrete arguments
                if _NESTED not in str(e):
                    raise
        return self._get(False)(*args, **kwargs)

    def __getattr__(self, name):
        if name.startswith("__") or name in ("_fun", "_kwargs", "_jitted"):
            raise AttributeError(name)
        return getattr(self._get(), name)


def jit(fun: Optional[Callable] = None, **kwargs) -> Callable:
    """`jax.jit` with jaxctc's `compiler_options` at top level (jaxctc's own entry points).
    ``@jit`` or ``@jit(static_argnames=...)``; an explicit ``compiler_options`` is used as given."""
    if fun is None:
        return functools.partial(jit, **kwargs)
    return _Jit(fun, kwargs)
