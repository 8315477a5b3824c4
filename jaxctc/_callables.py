"""User callables in messages: their names (`describe`), their signatures (`callable_signature`,
checked when a `Model` or `ServoConstraint` is built) and the exceptions they raise
(`callable_error`: re-raised chained, naming the callable, keeping the original text).  Shared by
`jaxctc._model` and `jaxctc._checks`; it imports neither (no import cycle)."""

from __future__ import annotations

import functools
import inspect
import os

import jax

__all__ = ["describe", "callable_signature", "callable_error", "MODEL_SIGNATURES", "servo_signature_hint",
           "describe_servo"]

#: The model's callables as `Model.__post_init__` checks them: (name, call form, number of arguments)
MODEL_SIGNATURES = (
    ("mass", "mass(q, params) -> (n, n)", 2),
    ("forces", "forces(q, qd, t, params) -> (n,)", 4),
    ("inputs", "inputs(q, params) -> (n, l)", 2),
    ("constraints", "constraints(q, t, params) -> (m,)", 3),
)


def describe(fn) -> str:
    """A user callable as messages name it: its qualified name and where it is defined, e.g.
    ``pendulum.<locals>.<lambda> (models.py:12)``."""
    if isinstance(fn, functools.partial):
        return f"functools.partial({describe(fn.func)})"
    try:
        target = inspect.unwrap(fn)
    except ValueError:  # a __wrapped__ cycle
        target = fn
    name = getattr(target, "__qualname__", None)
    code = getattr(target, "__code__", None)
    if not isinstance(name, str):  # a callable object
        name = f"{type(target).__qualname__} object"
        code = getattr(getattr(type(target), "__call__", None), "__code__", None)
    return f"{name} ({os.path.basename(code.co_filename)}:{code.co_firstlineno})" if code is not None else name


def callable_signature(fn, name: str, form: str, nargs: int, where: str, hint: str = "") -> None:
    """TypeError "<where>: argument '<name>' must be a callable <form>, got <fn> with signature
    (...)" when `inspect.signature` shows that `fn` cannot take `nargs` positional arguments.
    Only a clear message: a callable whose signature cannot be read, or that takes *args
    (functools.partial objects are read through), is accepted.  `hint`: text appended, or a
    function of the `inspect.Signature` giving it."""
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return
    try:
        sig.bind(*([None] * nargs))
    except TypeError:
        hint = hint(sig) if callable(hint) else hint
        raise TypeError(f"{where}: argument '{name}' must be a callable {form}, got {describe(fn)} with "
                        f"signature {sig}, which cannot be called with the {nargs} arguments of {form.split(' ->')[0]}"
                        f"{hint}") from None


def _tracer_errors() -> tuple:
    e = jax.errors
    return tuple(getattr(e, n) for n in ("ConcretizationTypeError", "TracerArrayConversionError",
                                         "TracerIntegerConversionError", "TracerBoolConversionError") if hasattr(e, n))


def callable_error(e: BaseException, where: str, what: str, call: str) -> Exception:
    """The exception to raise, chained (``raise callable_error(...) from e``), for an exception
    `e` raised by a user callable: of e's nearest built-in class (a JAX tracer error is a
    TypeError; its own class cannot be rebuilt from a message), its text naming `what` (the
    callable and its owner) and how it was called (`call`), with a hint for JAX's tracer
    errors, then e's class and message."""
    cls = next((c for c in type(e).__mro__ if c.__module__ == "builtins" and issubclass(c, Exception)), RuntimeError)
    if cls is KeyError:  # KeyError's str() is the repr of its message
        cls = LookupError
    hint = ""
    if isinstance(e, _tracer_errors()):
        hint = ("; jaxctc traces it with abstract arrays (no values), where Python's float(), int(), bool(), "
                ".item() or an `if` on an entry of q, qd, t or params cannot run: write it with jnp operations, "
                "jnp.where(q[0] > 0, a, b) or jax.lax.cond")
    msg = f"{where}: {what}, called as {call}, raised {type(e).__name__}{hint}.\n{type(e).__name__}: {e}"
    try:
        return cls(msg)
    except Exception:  # a built-in class that needs other arguments (UnicodeError, ...)
        return RuntimeError(msg)


def servo_signature_hint(sig) -> str:
    """The hint of a servo function whose signature does not fit fn(q, t, params)."""
    if any(name in ("qd", "qdot", "dq", "v") for name in sig.parameters):
        return ("; sigma(q, t) depends on the position and the time only, not on the velocities: the solvers "
                "differentiate it for sigma' and sigma''")
    return ""


def describe_servo(servo) -> str:
    """A `ServoConstraint`'s user callable(s) as messages name them: ``fn = <name> (file:line)``
    (``h = ..., p = ...`` for the output form, ``qc_ref = ...`` for the coordinate form)."""
    fn = servo.fn
    if servo.kind == "output" and hasattr(fn, "h") and hasattr(fn, "p"):
        return f"h = {describe(fn.h)}, p = {describe(fn.p)}"
    if servo.kind == "coordinates" and hasattr(fn, "qc_ref"):
        return f"qc_ref = {describe(fn.qc_ref)}"
    return f"fn = {describe(fn)}"
