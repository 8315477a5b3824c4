"""`InputBounds`: box limits lower <= u <= upper on the l inputs (docs/theory.md, section
"Input bounds: saturation as temporary underactuation"): cables that only pull (lower 0),
actuators that saturate.  A frozen dataclass pytree whose two arrays are leaves (they batch with
`jax.vmap` and differentiate with `jax.grad`)."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["InputBounds", "resolve_bounds"]

Array = jax.Array


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer) and isinstance(x, (np.ndarray, jax.Array, float, int, np.number))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class InputBounds:
    """Box limits on the inputs, lower <= u <= upper (docs/theory.md, section "Input bounds:
    saturation as temporary underactuation").

    Arguments:
        lower, upper: (l,) arrays or scalars (broadcast to every input); -inf / +inf for no limit
            on that side.  Validated at construction (concrete values): no NaN, lower <= upper
            elementwise, shapes (l,) or scalar; the length l is checked against the model by the
            methods' ``check`` (`LagrangeCTC`, `Multipliers`).

    Example: ``InputBounds(0.0, jnp.inf)`` (every input a cable tension that only pulls),
    ``InputBounds([-5.0, 0.0], [5.0, 40.0])``.
    """

    lower: Any = -jnp.inf
    upper: Any = jnp.inf

    def __post_init__(self):
        vals = {}
        for name in ("lower", "upper"):
            v = getattr(self, name)
            if not _concrete(v) and not isinstance(v, (list, tuple)):
                return  # a tracer / placeholder inside a pytree transformation: nothing to check
            a = np.asarray(v, dtype=float)
            if a.ndim > 1:
                raise ValueError(f"InputBounds: argument {name!r} must be a scalar or an (l,) vector, got shape {a.shape}")
            if np.isnan(a).any():
                raise ValueError(f"InputBounds: argument {name!r} must not contain NaN, got {a.tolist()}")
            object.__setattr__(self, name, jnp.asarray(v, dtype=jnp.result_type(float)))
            vals[name] = a
        lo, up = vals["lower"], vals["upper"]
        if lo.ndim == 1 and up.ndim == 1 and lo.shape != up.shape:
            raise ValueError(f"InputBounds: 'lower' and 'upper' must have the same length, got {lo.shape[0]} and {up.shape[0]}")
        shape = np.broadcast_shapes(lo.shape, up.shape)
        lo, up = np.broadcast_to(lo, shape).ravel(), np.broadcast_to(up, shape).ravel()
        bad = np.nonzero(lo > up)[0]
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"InputBounds: expected lower <= upper elementwise, got lower[{i}] = {float(lo[i])!r} > "
                             f"upper[{i}] = {float(up[i])!r}")

    def arrays(self, l: int) -> tuple[Array, Array]:
        """(lower, upper) broadcast to (l,)."""
        return jnp.broadcast_to(self.lower, (l,)), jnp.broadcast_to(self.upper, (l,))

    def check(self, l: int, where: str) -> None:
        """Raise ValueError unless the bounds fit l inputs (scalars fit every l)."""
        for name in ("lower", "upper"):
            shape = tuple(jnp.shape(getattr(self, name)))
            if shape not in ((), (l,)):
                raise ValueError(
                    f"{where}: argument 'bounds' ({name!r}) must have l = {l} entries (one per input) or be a "
                    f"scalar, got shape {shape}"
                )


def resolve_bounds(bounds, model):
    """The `InputBounds` (or None) a method uses: its stored `bounds` (see `bounds_field`), the
    model's `input_bounds` for "model"."""
    return getattr(model, "input_bounds", None) if isinstance(bounds, _FromModel) else bounds


@jax.tree_util.register_pytree_node_class
class _FromModel:
    """The `bounds="model"` choice of a method: take the model's `input_bounds` when solving (a
    pytree without leaves, so a method holding it stays jit-able)."""

    def tree_flatten(self):
        return (), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        return FROM_MODEL

    def __repr__(self) -> str:
        return "'model'"


FROM_MODEL = _FromModel()


def bounds_field(bounds, where: str):
    """A method's stored `bounds` argument: None, an `InputBounds`, or FROM_MODEL for "model"."""
    if isinstance(bounds, str) and bounds == "model":
        return FROM_MODEL
    if bounds is None or isinstance(bounds, (InputBounds, _FromModel)):
        return bounds
    raise TypeError(f"{where}: argument 'bounds' must be None, a jaxctc.InputBounds or \"model\", got {bounds!r}")
