"""`--model` of the command line: a shipped model name, or a model of yours, FILE.py:FACTORY or
package.module:FACTORY (`load_model`, shared by evaluate, tune and stability)."""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
from typing import Any

from ._common import UsageError

__all__ = ["load_model", "MODEL_HELP", "is_user_model"]

#: the --help text of --model (evaluate, tune, stability)
MODEL_HELP = ("a shipped model (see 'jaxctc models'), or one of yours: FILE.py:FACTORY or package.module:FACTORY, a "
              "function with no arguments returning a jaxctc.models.Example (jaxctc.models.example(...))")

#: examples built from FILE.py:FACTORY per (path, modification time, size, factory): a second
#: command in the same process reuses the same functions (and so jit's compilations)
_LOADED: dict[tuple, Any] = {}


def is_user_model(spec: str) -> bool:
    """True for FILE.py:FACTORY / package.module:FACTORY (not a shipped model's name)."""
    return ":" in spec


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def _module(source: str, spec: str):
    """The module of FILE.py or package.module (UsageError naming `spec` when it cannot be had)."""
    is_file = source.endswith(".py") or os.sep in source or (os.altsep is not None and os.altsep in source)
    if is_file:
        path = os.path.abspath(os.path.expanduser(source))
        if not os.path.isfile(path):
            raise UsageError(f"--model {spec}: file {source!r} not found"
                             + (" (it is a folder)" if os.path.isdir(path) else ""))
        st = os.stat(path)
        key = (path, st.st_mtime_ns, st.st_size)
        if key in _LOADED:
            return _LOADED[key]
        name = f"_jaxctc_user_model_{abs(hash(key)):x}"
        loader_spec = importlib.util.spec_from_file_location(name, path)
        if loader_spec is None or loader_spec.loader is None:
            raise UsageError(f"--model {spec}: {source!r} is not a Python file that can be imported")
        module = importlib.util.module_from_spec(loader_spec)
        sys.modules[name] = module  # dataclasses and pickling look modules up by name
        try:
            loader_spec.loader.exec_module(module)
        except Exception as e:  # the user's module raised while importing (a SyntaxError too)
            sys.modules.pop(name, None)
            raise UsageError(f"--model {spec}: importing {source} raised {_one_line(e)}") from None
        _LOADED[key] = module
        return module
    try:
        return importlib.import_module(source)
    except ModuleNotFoundError as e:
        raise UsageError(f"--model {spec}: no module named {e.name or source!r} (give FILE.py:FACTORY for a file, "
                         "or a module importable from here)") from None
    except Exception as e:
        raise UsageError(f"--model {spec}: importing {source} raised {_one_line(e)}") from None


def load_model(spec: str):
    """The `jaxctc.models.Example` that `--model spec` names.

    Arguments:
        spec: a shipped model's name (``jaxctc.models.available()``), or ``FILE.py:FACTORY`` /
            ``package.module:FACTORY``: FACTORY is a callable of the file or module that takes no
            arguments and returns a `jaxctc.models.Example` (built with
            ``jaxctc.models.example(model, servo, q0, qd0, t_final, ...)``).
    Returns:
        the Example (the same object for the same spec and unchanged file within one process).
    Raises:
        UsageError (one line, exit code 2), naming `spec`: an unknown model name, a file or
        module that is missing or raises on import, no such attribute, a factory that is not
        callable, that raises (its exception's type and message) or that returns something
        other than an Example (its type).
    """
    import jaxctc.models
    from ..models._base import Example

    if not is_user_model(spec):
        if spec not in jaxctc.models.available():
            raise UsageError(f"unknown model {spec!r}; available: {', '.join(jaxctc.models.available())}, or a model "
                             "of yours as FILE.py:FACTORY or package.module:FACTORY")
        return jaxctc.models.get(spec)
    source, _, attr = spec.rpartition(":")
    if not source or not attr.isidentifier():
        raise UsageError(f"--model {spec}: expected FILE.py:FACTORY or package.module:FACTORY (FACTORY a Python "
                         f"name), got {spec!r}")
    module = _module(source, spec)
    key = (getattr(module, "__file__", None) or module.__name__, id(module), attr)
    if key in _LOADED:
        return _LOADED[key]
    if not hasattr(module, attr):
        public = sorted(k for k, v in vars(module).items() if callable(v) and not k.startswith("_")
                        and getattr(v, "__module__", None) == module.__name__)
        raise UsageError(f"--model {spec}: {source} has no attribute {attr!r}"
                         + (f"; its functions: {', '.join(public)}" if public else ""))
    factory = getattr(module, attr)
    if not callable(factory):
        raise UsageError(f"--model {spec}: {attr} is a {type(factory).__name__}, not a function returning a "
                         "jaxctc.models.Example")
    try:
        ex = factory()
    except Exception as e:  # whatever the user's factory raises: one line, with its type and message
        raise UsageError(f"--model {spec}: {attr}() raised {_one_line(e)}") from None
    if not isinstance(ex, Example):
        kind = type(ex).__qualname__ if type(ex).__module__ == "builtins" else f"{type(ex).__module__}.{type(ex).__qualname__}"
        raise UsageError(f"--model {spec}: {attr}() returned {kind}, expected "
                         "a jaxctc.models.Example (build it with jaxctc.models.example(model, servo, q0, qd0, "
                         "t_final))")
    _LOADED[key] = ex
    return ex
