"""jaxctc's programs kept across processes, next to JAX's persistent compilation cache (private).

JAX's persistent compilation cache keeps the XLA executables, but every new process still
traces each program (Python running the model, jaxpr) and lowers it (StableHLO) before it can
look the executable up: for the first `closed_loop` of a script about 1.5 s of the 1.7-2 s it
takes with a warm cache (bench/NOTES.md, round 13).  When that cache is on
(``jax_compilation_cache_dir`` set, as the command line does), a jaxctc entry point called at
top level with concrete arguments stores its lowered program (`jax.export`) under
``<cache dir>/jaxctc-programs/`` and a later process calls the stored program instead of tracing
and lowering it again; XLA's executable then comes from JAX's cache as before.

A stored program is reused only under the same key, a SHA-256 of everything its trace can
depend on that this module can see:

- the versions of Python, jax, jaxlib, NumPy and optax, the source files of jaxctc, the JAX settings
  (all but where caches and logs go, `_CONFIG_IGNORED`), the default backend;
- the entry point, the static arguments, the shapes and dtypes of the array arguments, and the
  structure of the pytree arguments with their static data: a model's functions and a
  controller's options.

A function is keyed by its code (bytecode, constants, names), the values of its closure
variables and defaults, and the values of the module globals its code names (recursively for
functions); a jaxctc function by its qualified name, the package source being in the key.
Arrays are keyed by their bytes, frozen dataclasses and plain containers by their contents,
modules of jax, NumPy and the standard library by name.  A value of any other kind (an object
of an unknown class, a module of the user's) makes the call uncacheable: it runs as a plain
`jax.jit` call, as it does under a transformation, with tracers among the arguments, or with an
argument placed on another device.  So editing a model function, a global constant it reads,
a parameter baked into a closure, or jaxctc itself, changes the key.  What the key cannot see:
a function that reads a file or an environment variable while it is traced; set
``JAXCTC_PROGRAM_CACHE=0`` to turn this cache off (a program that cannot be exported, for
example one with a host callback, is run the plain way and remembered as such).

Values are unchanged: the stored program is the one the plain call compiles (tests/
test_export_cache.py checks bitwise equality across processes).
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import functools
import hashlib
import inspect
import os
import pickle
import sys
import time
import types
from typing import Any, Callable

import jax
import numpy as np

ENV_VAR = "JAXCTC_PROGRAM_CACHE"
SUBFOLDER = "jaxctc-programs"

#: False: off in this process whatever the environment says (the test session's own processes,
#: whose tests count traces; the processes they start keep the default)
ENABLED = True

#: JAX settings left out of the key (where caches and logs go): every other one is in it
_CONFIG_IGNORED = ("compilation_cache", "persistent_cache", "log", "dump", "traceback", "pprint", "explain")

#: modules whose objects are keyed by their module name (their versions are in the key)
_KNOWN_MODULES = ("jax", "jaxlib", "numpy", "math", "functools", "operator", "itertools", "builtins",
                  "dataclasses", "typing", "collections", "warnings", "enum", "abc", "types", "optax")

#: key -> (jitted call of the stored program, output tree), None (not cacheable) or _PLAIN
_IN_PROCESS: dict = {}

#: (function, tree structure, static arguments, avals, options) -> key (`_key`)
_KEYS: dict = {}

#: a program that traces and lowers in less than this (s) is not stored: calling a stored
#: program costs a few tens of ms (and, once per process, JAX's LAPACK set-up, 0.16 s)
MIN_BUILD_S = 0.2

_PLAIN = "plain"  # the entry of such a program: the plain jit call

#: (what, entry point's name) -> count, what in "loaded", "stored", "plain" (the tests read it)
STATS: collections.Counter = collections.Counter()


class Uncacheable(Exception):
    """Raised by the fingerprint for a value whose identity it cannot establish."""


def folder() -> str | None:
    """The folder of stored programs, or None when the cache is off (JAX's persistent
    compilation cache is not on, ``JAXCTC_PROGRAM_CACHE=0``, or jit is disabled)."""
    base = jax.config.jax_compilation_cache_dir
    if not ENABLED or not base or jax.config.jax_disable_jit:
        return None
    if os.environ.get(ENV_VAR, "").strip().lower() in ("0", "false", "no", "off"):
        return None
    return os.path.join(base, SUBFOLDER)


@functools.cache
def _package_digest() -> str:
    """SHA-256 of the jaxctc package's Python sources (relative paths and contents)."""
    root = os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256()
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
        for name in sorted(filenames):
            if name.endswith(".py"):
                path = os.path.join(dirpath, name)
                h.update(os.path.relpath(path, root).encode())
                with open(path, "rb") as f:
                    h.update(f.read())
    return h.hexdigest()


def _environment() -> tuple:
    import jaxlib
    import optax

    return (sys.version, jax.__version__, jaxlib.__version__, np.__version__, optax.__version__, _package_digest(),
            jax.default_backend(), tuple(sorted((k, repr(v)) for k, v in jax.config.values.items()
                                                if not any(part in k for part in _CONFIG_IGNORED))))


def _known_module(name: str) -> bool:
    root = name.split(".")[0]
    return root in _KNOWN_MODULES or root == "jaxctc" or root in sys.stdlib_module_names


class _Fingerprint:
    """A SHA-256 over a stream of values (see the module docstring for what each kind adds)."""

    def __init__(self):
        self._h = hashlib.sha256()
        self._seen: dict[int, int] = {}  # id -> position: cycles (recursive functions) and repeats
        self._keep: list = []  # the objects behind the ids, alive while hashing

    def digest(self) -> str:
        return self._h.hexdigest()

    def _tag(self, *parts) -> None:
        self._h.update(repr(parts).encode())
        self._h.update(b"\0")

    def add(self, x: Any) -> None:  # noqa: C901 - one dispatch over the kinds of values
        if x is None or isinstance(x, (bool, int, float, complex, str, bytes)):
            self._tag(type(x).__name__, x)
            return
        if isinstance(x, jax.core.Tracer):
            raise Uncacheable("a tracer")
        if isinstance(x, (np.ndarray, np.generic, jax.Array)):
            a = np.asarray(x)
            if a.dtype == object:
                raise Uncacheable("an object array")
            self._tag("array", a.dtype.str, a.shape, getattr(x, "weak_type", False))
            self._h.update(np.ascontiguousarray(a).tobytes())
            return
        if isinstance(x, np.dtype):
            self._tag("dtype", x.str)
            return
        key = id(x)
        if key in self._seen:
            self._tag("seen", self._seen[key])
            return
        self._seen[key] = len(self._seen)
        self._keep.append(x)
        if isinstance(x, enum.Enum):
            self._type(type(x))
            self._tag("enum", x.name)
        elif isinstance(x, (tuple, list, frozenset, set)):
            self._tag(type(x).__name__, len(x))
            items = sorted(x, key=repr) if isinstance(x, (set, frozenset)) else x
            for v in items:
                self.add(v)
            if type(x) not in (tuple, list, set, frozenset):  # a namedtuple
                self._type(type(x))
        elif isinstance(x, dict):
            self._tag("dict", len(x))
            for k in sorted(x, key=repr):
                self.add(k)
                self.add(x[k])
        elif isinstance(x, type):
            self._type(x)
        elif isinstance(x, types.ModuleType):
            if not _known_module(x.__name__):
                raise Uncacheable(f"module {x.__name__}")
            self._tag("module", x.__name__)
        elif isinstance(x, functools.partial):
            self._tag("partial")
            self._type(type(x))
            self.add(x.func)
            self.add(x.args)
            self.add(x.keywords)
        elif isinstance(x, types.MethodType):
            self._tag("method")
            self.add(x.__func__)
            self.add(x.__self__)
        elif isinstance(x, types.FunctionType):
            self._function(x)
        elif isinstance(x, np.ufunc):
            self._tag("ufunc", x.__name__)
        elif isinstance(x, types.BuiltinFunctionType):
            if not _known_module(getattr(x, "__module__", None) or "builtins"):
                raise Uncacheable(f"builtin {x!r}")
            self._tag("builtin", x.__module__, x.__qualname__)
        elif isinstance(x, (jax.custom_jvp, jax.custom_vjp)):
            self._tag(type(x).__name__)
            self.add(x.fun)
            for name in ("jvp", "fwd", "bwd", "nondiff_argnums", "symbolic_zeros"):
                self.add(getattr(x, name, None))
        elif hasattr(x, "__wrapped__") and type(x).__module__.split(".")[0] in ("jax", "jaxlib"):
            self._tag("wrapped", type(x).__name__)  # a jax.jit-ed function (custom_jvp/vjp: above)
            self.add(x.__wrapped__)
        elif dataclasses.is_dataclass(x) or type(x).__module__.split(".")[0] == "jaxctc":
            # every attribute (a dataclass may set more than its fields), or the fields of a
            # slotted one; not _config._Jit's compiled functions (its function and options are in)
            self._type(type(x))
            state = getattr(x, "__dict__", None)
            if state is None and not dataclasses.is_dataclass(x):
                raise Uncacheable(f"{type(x).__name__} without a __dict__")
            if state is None:
                state = {f.name: getattr(x, f.name) for f in dataclasses.fields(x)}
            self.add({k: v for k, v in state.items() if k != "_jitted"})
        else:
            raise Uncacheable(f"a {type(x).__module__}.{type(x).__qualname__}")

    def _type(self, t: type) -> None:
        """A class: by name where its module is known, else with every attribute of its own
        classes in the MRO: methods by code (dunder methods such as __call__ too), other
        attributes by value (but the data dunders: __dict__, __doc__, dataclass fields, ...)."""
        self._tag("type", t.__module__, t.__qualname__)
        if _known_module(t.__module__):
            return
        for klass in t.__mro__:
            if _known_module(klass.__module__):
                continue
            for name in sorted(vars(klass)):
                v = vars(klass)[name]
                v = v.__func__ if isinstance(v, (staticmethod, classmethod)) else v
                if name.startswith("__") and not isinstance(v, (types.FunctionType, property)) or name == "_abc_impl":
                    continue
                self._tag("attr", klass.__qualname__, name)
                self.add((v.fget, v.fset, v.fdel) if isinstance(v, property) else v)

    def _function(self, fn: types.FunctionType) -> None:
        module = fn.__module__ or ""
        self._tag("function", module, fn.__qualname__)
        if _known_module(module):
            pass  # the code and the module globals: the package digest or the library's version
        else:
            self._code(fn.__code__)
            for name in sorted(_global_names(fn.__code__)):
                if name in fn.__globals__:
                    self._tag("global", name)
                    self.add(fn.__globals__[name])
        self.add(fn.__defaults__)
        self.add(fn.__kwdefaults__)
        for cell in fn.__closure__ or ():
            try:
                value = cell.cell_contents
            except ValueError:  # an empty cell
                value = None
            self.add(value)

    def _code(self, code: types.CodeType) -> None:
        self._tag("code", code.co_argcount, code.co_kwonlyargcount, code.co_flags, code.co_names,
                  code.co_varnames, code.co_freevars, code.co_cellvars)
        self._h.update(code.co_code)
        for c in code.co_consts:
            if isinstance(c, types.CodeType):
                self._code(c)
            else:
                self.add(c)


def _global_names(code: types.CodeType) -> set:
    names = set(code.co_names)
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            names |= _global_names(c)
    return names


def _tree_static(fp: _Fingerprint, treedef) -> None:
    """Add a pytree structure with the static data of its nodes."""
    data = treedef.node_data()
    if data is None:
        fp._tag("leaf" if treedef.num_leaves == 1 else "none")
        return
    node_type, aux = data
    fp._type(node_type)
    fp.add(aux)
    children = treedef.children()
    fp._tag("children", len(children))
    for child in children:
        _tree_static(fp, child)


def _leaf_spec(x) -> tuple:
    if isinstance(x, jax.core.Tracer):
        raise Uncacheable("a tracer")
    if isinstance(x, jax.Array):
        devices = x.sharding.device_set
        if len(devices) != 1 or next(iter(devices)) != jax.devices()[0]:
            raise Uncacheable("an array placed on another device")
        return (x.shape, x.dtype.str, x.weak_type)
    if isinstance(x, (np.ndarray, np.generic)):
        return (x.shape, x.dtype.str, False)
    if isinstance(x, (bool, int, float, complex)):
        return ((), type(x).__name__, True)
    raise Uncacheable(f"an argument of type {type(x).__name__}")


@functools.lru_cache(maxsize=256)
def _signature(fun: Callable) -> inspect.Signature:
    return inspect.signature(fun)


def call(fun: Callable, jit_kwargs: dict, compiler_options: dict | None, base: str,
         args: tuple, kwargs: dict):
    """Call `fun` (a jaxctc entry point compiled as ``jax.jit(fun, **jit_kwargs)``) through the
    stored program, storing it first if there is none.  Returns `NotImplemented` when the call
    cannot use the cache (the caller then calls its plain jitted function)."""
    try:
        sig = _signature(fun)
        bound = sig.bind(*args, **kwargs)
    except (TypeError, ValueError):
        return NotImplemented
    names = list(sig.parameters)
    static = set(jit_kwargs.get("static_argnames", ()) or ())
    static_nums = jit_kwargs.get("static_argnums", ()) or ()
    static |= {names[i] for i in ([static_nums] if isinstance(static_nums, int) else static_nums)}
    if any(p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD) for p in sig.parameters.values()):
        return NotImplemented
    if set(jit_kwargs) - {"static_argnames", "static_argnums", "compiler_options"}:
        return NotImplemented  # donation, shardings, ...: the plain jit
    dynamic = {k: v for k, v in bound.arguments.items() if k not in static}
    statics = {k: v for k, v in bound.arguments.items() if k in static}
    leaves, treedef = jax.tree_util.tree_flatten(dynamic)
    try:
        specs = tuple(_leaf_spec(x) for x in leaves)
        key = _key(fun, treedef, statics, specs, compiler_options)
    except Exception:  # noqa: BLE001 - Uncacheable, or anything else: the cache never breaks a call
        return NotImplemented
    entry = _IN_PROCESS.get(key, False)
    first = entry is False
    if first:
        entry = _load(base, key, compiler_options)
        what = "loaded"
        if entry is None:
            entry, what = _store(base, key, fun, bound, treedef, statics, leaves, specs, compiler_options), "stored"
        _IN_PROCESS[key] = entry
        STATS[(what if isinstance(entry, tuple) else "plain", fun.__qualname__)] += 1
    if not isinstance(entry, tuple):
        return NotImplemented
    run, out_tree = entry
    try:
        out = run(*leaves)
    except Exception:  # noqa: BLE001
        if not first:
            raise
        # the first call of a stored program failed: the plain call decides (it raises the same
        # error if the error is the computation's own) and this process does not use it again
        _IN_PROCESS[key] = None
        return NotImplemented
    return jax.tree_util.tree_unflatten(out_tree, out)


def _key(fun, treedef, statics, specs, compiler_options) -> str:
    """The key of a call (module docstring), kept per structure in this process (`_KEYS`): what
    `jax.jit` itself caches on (the function, the tree structure with its static data, the
    static arguments, the avals), so a repeated call costs a dictionary look-up; a global a
    function reads and that changes later is seen by the next process, as jax.jit sees it."""
    options = tuple(sorted((compiler_options or {}).items()))
    try:
        memo = (fun, treedef, tuple(sorted(statics.items())), specs, options)
        hash(memo)
    except TypeError:
        memo = None
    if memo is not None and memo in _KEYS:
        return _KEYS[memo]
    fp = _Fingerprint()
    fp._tag("jaxctc program v1", _environment(), specs, options)
    fp.add(fun)
    fp.add(statics)
    _tree_static(fp, treedef)
    key = fp.digest()
    if memo is not None:
        if len(_KEYS) >= 512:  # the oldest first: a sweep that builds a model per call stays bounded
            del _KEYS[next(iter(_KEYS))]
        _KEYS[memo] = key
    return key


def _path(base: str, key: str) -> str:
    return os.path.join(base, key[:2], key + ".pkl")


def _load(base: str, key: str, compiler_options):
    try:
        with open(_path(base, key), "rb") as f:
            stored = pickle.load(f)
        if stored.get("plain"):
            return _PLAIN
        exported, out_tree = stored["exported"], stored["out_tree"]
    except Exception:  # noqa: BLE001 - absent, partial or from another JAX: store anew
        return None
    return jax.jit(exported.call, compiler_options=compiler_options), out_tree


def _store(base, key, fun, bound, treedef, statics, leaves, specs, compiler_options):
    box = {}

    def flat(*xs):
        arguments = dict(bound.arguments)
        arguments.update(jax.tree_util.tree_unflatten(treedef, xs))
        arguments.update(statics)
        out = fun(**arguments)
        out_leaves, box["out_tree"] = jax.tree_util.tree_flatten(out)
        return out_leaves

    avals = [jax.ShapeDtypeStruct(np.shape(x), jax.dtypes.result_type(x), weak_type=spec[2]) for x, spec in zip(leaves, specs)]
    t0 = time.perf_counter()
    try:
        exported = jax.export.export(jax.jit(flat))(*avals)
    except Exception:  # noqa: BLE001 - not exportable (a host callback, ...): the plain jit decides
        return None
    plain = time.perf_counter() - t0 < MIN_BUILD_S
    stored = dict(plain=True) if plain else dict(exported=dataclasses.replace(exported, _get_vjp=None),
                                                 out_tree=box["out_tree"])
    try:
        data = pickle.dumps(stored, protocol=pickle.HIGHEST_PROTOCOL)  # before any file exists
        path = _path(base, key)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)  # whole or not at all, also with processes storing side by side
    except Exception:  # noqa: BLE001 - not picklable, a read-only or full folder: this process only
        pass
    return _PLAIN if plain else (jax.jit(exported.call, compiler_options=compiler_options), box["out_tree"])
