"""Constraint kinematics from autodiff: eqs. (3.25)-(3.27) for phi and (3.29)-(3.31) for sigma.

Users write position-level functions g(q, t) only.  With one autodiff pass each:

    g_q           = jacfwd(g), or jacrev(g) for fewer rows than q   (Jacobian)
    g'            = g_q q' + g_t        = JVP of g in (q', 1)        (3.25) / (3.29)
    gamma         = d/dt (g') at q''=0  = JVP of g' in (q', 1)       (3.26) / (3.30)

so that g'' = g_q q'' + gamma.  No hand-written Jacobians, no finite differences.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from ._model import Model, ServoConstraint

__all__ = [
    "Levels",
    "levels",
    "constraint_levels",
    "servo_levels",
    "time_derivative",
    "baumgarte_rhs",
]

Array = jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Levels:
    """A constraint g(q, t) = 0 at position, velocity and acceleration level at one state (a
    frozen dataclass pytree).

    Fields:
        value: g(q, t), (k,).
        jac: g_q(q, t), (k, n).
        vel: g' = g_q q' + g_t, (k,)  (3.25)/(3.29).
        gamma: the velocity-dependent part of g'' = g_q q'' + gamma, (k,)  (3.26)/(3.30).
    """

    value: Array
    jac: Array
    vel: Array
    gamma: Array


def time_derivative(g: Callable[[Array, Array], Array]) -> Callable[[Array, Array, Array], Array]:
    """Return g'(q, q', t) = g_q(q, t) q' + g_t(q, t): one JVP of g in direction (q', 1)  (3.25)."""

    def gdot(q, qd, t):
        t = jnp.asarray(t, dtype=q.dtype)
        return jax.jvp(g, (q, t), (qd, jnp.ones_like(t)))[1]

    return gdot


def value_and_velocity(g: Callable[[Array, Array], Array], q: Array, qd: Array, t) -> tuple[Array, Array]:
    """(g, g') of a constraint g(q, t) at one state, g' = g_q q' + g_t by one JVP (3.25): the
    first two `Levels` fields of `levels`, alone."""
    t = jnp.asarray(t, dtype=q.dtype)
    return jax.jvp(g, (q, t), (qd, jnp.ones_like(t)))


def levels(g: Callable[[Array, Array], Array], q: Array, qd: Array, t) -> Levels:
    """Evaluate g, g_q, g' and gamma of a constraint g(q, t) at one state (3.25)-(3.26).

    gamma = d/dt[g_q q' + g_t] with q' held fixed, i.e. the JVP of g' in the direction (q', 1):
    it contains the quadratic velocity terms and the mixed and second time derivatives.
    """
    t = jnp.asarray(t, dtype=q.dtype)
    gdot = time_derivative(g)
    value, vel = value_and_velocity(g, q, qd, t)
    # gamma: differentiate (q, t) -> g'(q, qd, t) along (qd, 1) with qd fixed
    gamma = jax.jvp(lambda q_, t_: gdot(q_, qd, t_), (q, t), (qd, jnp.ones_like(t)))[1]
    return Levels(value, _jac(g, q, t, value.shape[0]), vel, gamma)


def _jac(g, q, t, k: int) -> Array:
    # k x n Jacobian: reverse mode when it has fewer rows than columns (k cotangents instead of
    # n tangents; e.g. one bar constraint on six natural coordinates)
    return (jax.jacrev if k < q.shape[0] else jax.jacfwd)(g)(q, t).reshape((k,) + q.shape)


def jacobian(g: Callable[[Array, Array], Array], q: Array, t) -> Array:
    """g_q (k, n) of a constraint g(q, t) at one configuration, the `Levels.jac` of `levels`
    without its velocity-level terms (for code that needs the Jacobian only: less to trace)."""
    t = jnp.asarray(t, dtype=q.dtype)
    return _jac(g, q, t, jax.eval_shape(g, q, t).shape[0])


def constraint_jacobian(model: Model, q: Array, t) -> Array:
    """phi_q (m, n) (3.2), the `constraint_levels` Jacobian alone; (0, n) if no constraints."""
    if model.constraints is None:
        return jnp.zeros((0, q.shape[0]), q.dtype)
    return jacobian(model.phi, q, t)


def constraint_levels(model: Model, q: Array, qd: Array, t) -> Levels:
    """Levels of the geometric constraints phi (3.2), (3.25), (3.26); empty (m = 0) if none."""
    if model.constraints is None:
        n = q.shape[0]
        z = jnp.zeros((0,), q.dtype)
        return Levels(z, jnp.zeros((0, n), q.dtype), z, z)
    return levels(model.phi, q, qd, t)


def servo_levels(servo: ServoConstraint, q: Array, qd: Array, t) -> Levels:
    """Levels of the servo-constraints sigma (3.3), (3.29), (3.30)."""
    return levels(servo, q, qd, t)


def baumgarte_rhs(lv: Levels, k_vel, k_pos) -> Array:
    """Right-hand side b of the stabilised acceleration-level constraint g_q q'' = b:

        b = -gamma - k_vel g' - k_pos g,

    which is (3.27) with k_vel = 2 alpha, k_pos = beta^2, and (3.31) with k_vel = K_alpha,
    k_pos = K_beta (scalars or (k, k) matrices).
    """

    def apply(k, v):
        k = jnp.asarray(k, v.dtype)
        return k @ v if k.ndim == 2 else k * v

    return -lv.gamma - apply(k_vel, lv.vel) - apply(k_pos, lv.value)
