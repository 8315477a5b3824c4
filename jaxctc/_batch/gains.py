"""Gain parametrisation for `tune` (docs/theory.md, section 5): dotted parameter paths into the
plant and controller pytrees, and the positive maps g = g0 exp(theta) / softplus and
K = L L^T + eps I that keep tuned gains positive (definite)."""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["GainMap", "MATRIX_EPS"]

Array = jax.Array

#: eps of the positive definite matrix parametrisation K = L L^T + eps I.
MATRIX_EPS = 1e-8
_SOFTPLUS_C = math.log(math.e - 1.0)  # softplus(_SOFTPLUS_C) = 1




def _get(obj, parts):
    for p in parts:
        obj = obj[p] if isinstance(obj, Mapping) else getattr(obj, p)
    return obj


def _set(obj, parts, value):
    if not parts:
        return value
    head, rest = parts[0], parts[1:]
    if isinstance(obj, Mapping):
        new = dict(obj)
        new[head] = _set(obj[head], rest, value)
        return new
    if not hasattr(obj, head):
        raise ValueError(f"tune: {type(obj).__name__} has no field {head!r}")
    child = _set(getattr(obj, head), rest, value)
    if hasattr(obj, "replace"):
        return obj.replace(**{head: child})
    return dataclasses.replace(obj, **{head: child})


def _split_name(name: str) -> tuple[str, tuple[str, ...]]:
    parts = tuple(name.split("."))
    if len(parts) < 2 or parts[0] not in ("plant", "controller"):
        raise ValueError(
            f"tune: parameter names are 'plant.<field>' or 'controller.<field>' (e.g. 'controller.k_beta', "
            f"'plant.alpha'), got {name!r}"
        )
    return parts[0], parts[1:]


@dataclasses.dataclass(frozen=True)
class GainMap:
    """The map theta (unconstrained, dict name -> array) <-> positive gains (dict name -> array).

    Built by `GainMap.create(plant, controller, names, parametrization)`; `value(theta)` gives the
    gains, `apply(theta, plant, controller)` the plant and controller with those gains set.
    """

    names: tuple
    shapes: tuple
    g0: tuple  # initial gains (numpy), scalar/vector: the reference values; matrix: the Cholesky factor
    parametrization: str = "log"

    @classmethod
    def create(cls, plant, controller, names: Sequence[str], parametrization: str = "log") -> "GainMap":
        if parametrization not in ("log", "softplus"):
            raise ValueError(f"tune: parametrization must be 'log' or 'softplus', got {parametrization!r}")
        if isinstance(names, str):
            names = (names,)
        names = tuple(names)
        if not names:
            raise ValueError("tune: 'params_to_tune' is empty")
        if len(set(names)) != len(names):
            raise ValueError(f"tune: duplicate names in 'params_to_tune': {names}")
        shapes, g0 = [], []
        for name in names:
            root, parts = _split_name(name)
            try:
                v = _get(plant if root == "plant" else controller, parts)
            except (AttributeError, KeyError) as e:
                raise ValueError(f"tune: {name!r} does not name a field of the {root} ({e})") from None
            v = np.asarray(v, dtype=np.float64)  # host-side checks and Cholesky factor
            if v.ndim == 2:
                if v.shape[0] != v.shape[1] or not np.allclose(v, v.T):
                    raise ValueError(f"tune: matrix gain {name!r} must be square and symmetric, got {v}")
                w = np.linalg.eigvalsh(v)
                if not np.all(w > MATRIX_EPS):
                    raise ValueError(f"tune: matrix gain {name!r} must be positive definite (eigenvalues {w})")
                g0.append(np.linalg.cholesky(v - MATRIX_EPS * np.eye(v.shape[0])))
            elif v.ndim <= 1:
                if not np.all(np.isfinite(v)) or not np.all(v > 0):
                    raise ValueError(f"tune: gain {name!r} must be positive and finite to start from, got {v}")
                g0.append(v)
            else:
                raise ValueError(f"tune: gain {name!r} must be a scalar, vector or matrix, got shape {v.shape}")
            shapes.append(v.shape)
        return cls(names, tuple(shapes), tuple(g0), parametrization)

    def _pos(self, theta, ref):
        if self.parametrization == "log":
            return ref * jnp.exp(theta)
        return ref * jax.nn.softplus(theta + _SOFTPLUS_C)

    def init(self) -> dict:
        """theta0 (all zeros; the free off-diagonal of a matrix gain starts at its Cholesky factor),
        in JAX's default float dtype (float64 unless JAXCTC_DISABLE_X64 is set)."""
        dtype = jnp.result_type(float)
        out = {}
        for name, shape, g in zip(self.names, self.shapes, self.g0):
            if len(shape) == 2:
                n = shape[0]
                off = np.tril(g, -1) / _scale(g)
                out[name] = jnp.asarray(np.where(np.eye(n, dtype=bool), 0.0, off), dtype)
            else:
                out[name] = jnp.zeros(shape, dtype)
        return out

    def value(self, theta: Mapping[str, Array]) -> dict:
        """The gains for theta (dict name -> array, positive / positive definite)."""
        out = {}
        for name, shape, g in zip(self.names, self.shapes, self.g0):
            th = theta[name]
            if len(shape) == 2:
                n = shape[0]
                d = self._pos(jnp.diag(th), jnp.asarray(np.diag(g), th.dtype))
                L = jnp.diag(d) + _scale(g) * jnp.tril(th, -1)
                out[name] = L @ L.T + MATRIX_EPS * jnp.eye(n, dtype=L.dtype)
            else:
                out[name] = self._pos(th, jnp.asarray(g, th.dtype))
        return out

    def apply(self, theta, plant, controller):
        """(plant, controller) with the gains for theta set."""
        for name, v in self.value(theta).items():
            root, parts = _split_name(name)
            if root == "plant":
                plant = _set(plant, parts, v)
            else:
                controller = _set(controller, parts, v)
        return plant, controller


def _scale(L) -> float:
    d = np.abs(np.diag(L))
    return float(np.mean(d)) if d.size and np.mean(d) > 0 else 1.0
