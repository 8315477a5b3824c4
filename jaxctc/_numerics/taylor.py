"""Taylor machinery of the derivative arrays (docs/theory.md, section 4D (derivative arrays)):
time derivatives by Taylor-mode autodiff, the series of phi (3.2), sigma (3.3) and the dynamics
residual (3.1), the Taylor series of the constrained motion, the relative degree by autodiff, and
the minimum-norm Gauss-Newton (equilibrated, bounded, implicitly differentiable) that solves the
arrays of `_derivative_array`.

Every quantity of the derivative array is a time derivative of a position-level function along
a path: with x(s) = x_0 + x_1 s + x_2 s^2 / 2! + ... (x_k the k-th DERIVATIVE at s = 0, not the
normalised Taylor coefficient), ``taylor_derivatives(f, (x_0,), ((x_1, ..., x_K),))`` returns
f(x_0) and d^k/ds^k f(x(s)) at s = 0 for k = 1..K, all orders from ONE pass of Taylor-mode
autodiff (`jax.experimental.jet`, whose default ``factorial_scaled=True`` uses exactly this
derivative convention; checked in the tests: jet(exp, (0,), ((1, 0, 0),)) = (1, [1, 1, 1])).
Time enters as an ordinary primal with series (1, 0, ..., 0).  ``mode="jvp"`` computes the same
numbers by K nested forward-mode JVPs (cost ~3^K, a fallback for primitives jet lacks).
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import jet as _jet

from .. import _config
from .._model import Model, ServoConstraint
from .newton import _value_and_jacfwd

__all__ = ["taylor_derivatives", "time_series", "taylor_shift", "relative_degree", "MODES", "RELATIVE_DEGREE_RTOL"]

Array = jax.Array

MODES = ("jet", "jvp")


def time_series(t, K: int) -> list:
    """The derivative series of the time itself along s -> t + s.

    Arguments:
        t: the time (scalar array: its dtype is used); K: number of terms.
    Returns:
        [1, 0, ..., 0] (K scalars; [] for K = 0).
    """
    t = jnp.asarray(t)
    return ([jnp.ones_like(t)] + [jnp.zeros_like(t) for _ in range(K - 1)]) if K > 0 else []


def taylor_derivatives(
    f: Callable, primals: Sequence, series: Sequence[Sequence], *, mode: str = "jet"
) -> tuple[Array, list]:
    """Time derivatives of f along a path given by its derivatives (docs/theory.md, section 4D).

    Arguments:
        f: ``f(*primals) -> array`` (any jnp/lax function: forces by ``jax.grad`` of a potential,
            norms, atan2, ... are fine for both modes).
        primals: tuple of arrays x_0 (one per argument of f).
        series: one sequence per primal of K arrays (x_1, ..., x_K): the DERIVATIVES
            d^k x / ds^k at s = 0 (same shape as the primal).  Use `time_series` for time.
        mode: "jet" (one Taylor-mode pass, `jax.experimental.jet`) or "jvp" (K nested JVPs).

    Returns:
        (f(x_0), [f^(1), ..., f^(K)]): the value and the K derivatives of s -> f(x(s)) at s = 0.
    """
    if mode not in MODES:
        raise ValueError(f"taylor_derivatives: mode must be one of {MODES}, got {mode!r}")
    primals = tuple(jnp.asarray(p) for p in primals)
    series = [[jnp.asarray(c, p.dtype) for c in s] for p, s in zip(primals, series)]
    if len(series) != len(primals):
        raise ValueError(f"taylor_derivatives: {len(primals)} primals but {len(series)} series")
    K = len(series[0]) if series else 0
    if any(len(s) != K for s in series):
        raise ValueError(f"taylor_derivatives: every series needs the same number of terms, got {[len(s) for s in series]}")
    if K == 0:
        return f(*primals), []
    if mode == "jet":
        y, ys = _jet.jet(f, primals, tuple(tuple(s) for s in series))
        return y, list(ys)
    return _nested_jvp(f, primals, series, K)


def _nested_jvp(f, primals, series, K):
    dtype = jnp.result_type(*primals)

    def path(s):
        # x(s) = x_0 + sum_k x_k s^k / k!  (a polynomial: its derivatives at 0 are the x_k)
        return tuple(
            p + sum(c * (s**k / math.factorial(k)) for k, c in enumerate(ser, start=1))
            for p, ser in zip(primals, series)
        )

    def nest(k):
        if k == 0:
            return lambda s: [f(*path(s))]
        inner = nest(k - 1)

        def outer(s):
            p, t = jax.jvp(inner, (s,), (jnp.ones_like(s),))
            return p + [t[-1]]

        return outer

    out = nest(K)(jnp.zeros((), dtype))
    return out[0], out[1:]


def taylor_shift(X: Array, h) -> Array:
    """Derivatives at t + h of the polynomial with derivatives X[0..K] at t (top one held):

        X_j(t + h) = sum_{i >= j} X_i h^(i - j) / (i - j)!

    Arguments:
        X: (K + 1, ...) derivatives x, x', ..., x^(K) at t.
        h: the shift (scalar, may be traced).
    Returns:
        (K + 1, ...) the shifted derivatives (the predictor of the next solve).
    """
    K1 = X.shape[0]
    h = jnp.asarray(h, X.dtype)
    rows = []
    for j in range(K1):
        acc = X[j]
        for i in range(j + 1, K1):
            acc = acc + X[i] * (h ** (i - j) / math.factorial(i - j))
        rows.append(acc)
    return jnp.stack(rows) if K1 else X


#: sigma_i^(j) "depends on u^(0)" when |d sigma_i^(j) / du0| > this x its path magnitude
#: sum_k |d sigma_i^(j) / dq^(k)| |dq^(k) / du0| (the size of the terms whose sum it is: exact
#: cancellation in autodiff leaves ~1e-16 of it).
RELATIVE_DEGREE_RTOL = 1e-9


# ------------------------------------------------------------------------------------------------
# Series of phi (3.2), sigma (3.3) and the residual of (3.1), all orders from one pass each


def _phi_series(model, Q, t, K, mode):
    y, ys = taylor_derivatives(model.phi, (Q[0], t), (list(Q[1 : K + 1]), time_series(t, K)), mode=mode)
    return jnp.stack([y] + ys)  # (K + 1, m)


def _sigma_series(servo, Q, t, K, mode):
    y, ys = taylor_derivatives(servo, (Q[0], t), (list(Q[1 : K + 1]), time_series(t, K)), mode=mode)
    return jnp.stack([y] + ys)  # (K + 1, l)


def _dyn_series(model, Q, Lam, U, t, J, mode):
    """[g^(0), ..., g^(J)] (J + 1, n) of the residual of (3.1); needs Q[0..J+2], Lam[0..J], U[0..J]."""
    with_lam = len(Lam) > 0 and Lam[0].shape[0] > 0

    def g(q, qd, qdd, u, t, *lam):
        f = model.M(q) @ qdd + model.C(q, qd, t) - model.H(q) @ u
        if with_lam:  # phi_q^T lam as one vector-Jacobian product
            f = f + jax.vjp(lambda q_: model.phi(q_, t), q)[1](lam[0])[0]
        return f

    prim = (Q[0], Q[1], Q[2], U[0], t) + ((Lam[0],) if with_lam else ())
    ser = (Q[1 : J + 1], Q[2 : J + 2], Q[3 : J + 3], U[1 : J + 1], time_series(t, J))
    ser = ser + ((Lam[1 : J + 1],) if with_lam else ())
    y, ys = taylor_derivatives(g, prim, [list(s) for s in ser], mode=mode)
    return jnp.stack([y] + ys)


@_config.jit
def _static_guess(model, q, qd, t):
    """Least-squares (lam, u) of [phi_q^T, -H] [lam; u] = -C (q'' = 0): the first guess."""
    A = jax.jacfwd(model.phi)(q, t).reshape(-1, q.shape[0])
    y = jnp.linalg.lstsq(jnp.concatenate([A.T, -model.H(q)], axis=1), -model.C(q, qd, t))[0]
    return y[: A.shape[0]], y[A.shape[0] :]


def _state_series(model, q, qd, t, U, K, mode):
    """q^(0..K+2), lam^(0..K) of the constrained motion (3.1) with the exact (unstabilised)
    acceleration-level constraints phi^(j+2) = 0 for inputs with derivatives U[0..K].  The j-th
    derivative of (3.1) and phi^(j+2) are affine in their top coefficients (q^(j+2), lam^(j)) with
    the hyper-matrix [[M, A^T], [A, 0]] of q, so each order costs one Taylor pass and one solve."""
    n = q.shape[0]
    A = jax.jacfwd(model.phi)(q, t).reshape(-1, n)
    m = A.shape[0]
    KKT = jnp.block([[model.M(q), A.T], [A, jnp.zeros((m, m), q.dtype)]])
    lu = jax.scipy.linalg.lu_factor(KKT)
    Q, Lam = [q, qd], []
    for j in range(K + 1):
        Qz, Lz = Q + [jnp.zeros_like(q)], Lam + [jnp.zeros((m,), q.dtype)]
        rhs = [_dyn_series(model, Qz, Lz, U, t, j, mode)[j]]
        if m:
            rhs.append(_phi_series(model, Qz, t, j + 2, mode)[j + 2])
        x = jax.scipy.linalg.lu_solve(lu, -jnp.concatenate(rhs))
        Q.append(x[:n])
        Lam.append(x[n:])
    return Q, Lam


# ------------------------------------------------------------------------------------------------
# Relative degree by autodiff


@_config.jit(static_argnames=("K", "mode"))
def _input_sensitivity(model, servo, q, qd, t, u0, K, mode):
    """d sigma^(j) / du0 (K+1, l, l) along the constrained motion, and its path magnitudes."""
    l = u0.shape[0]

    def states(u0):
        return jnp.stack(_state_series(model, q, qd, t, [u0] + [jnp.zeros_like(u0)] * (K - 2), K - 2, mode)[0])

    Qs, dQ = _value_and_jacfwd(states)(u0)  # (K+1, n), (K+1, n, l): one trace of the series
    dS = jax.jacfwd(lambda Qs: _sigma_series(servo, list(Qs), t, K, mode))(Qs)  # (K+1, l, K+1, n)
    D = jnp.einsum("jikn,knl->jil", dS, dQ)
    scale = jnp.einsum("jik,k->ji", jnp.linalg.norm(dS, axis=3), jnp.linalg.norm(dQ.reshape(K + 1, -1), axis=1))
    return D.reshape(K + 1, -1, l), scale


def _concrete(*xs):
    return all(not isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(xs))


def _prepare(q, qd, t):
    q = jnp.asarray(q)
    q = q if jnp.issubdtype(q.dtype, jnp.floating) else q.astype(float)
    return q, jnp.asarray(qd, q.dtype), jnp.asarray(t, q.dtype)


def _sensitivities(model, servo, q, qd, t, max_order, u, mode, *, per_input: bool = False):
    q, qd, t = _prepare(q, qd, t)
    if not _concrete(q, qd, t, u):
        raise ValueError("relative_degree / task_structure need concrete (not traced) q, qd, t")
    u0 = _static_guess(model, q, qd, t)[1] if u is None else jnp.asarray(u, q.dtype)
    # orders 2, 4, 6, ...: the low orders do not depend on the truncation, so stop at the first
    # truncation that shows every output its input (compile time grows quickly with the order)
    mo = int(max_order)
    for K in sorted({min(k, mo) for k in (*range(2, mo + 2, 2), mo)}):
        D, scale = (np.asarray(x) for x in _input_sensitivity(model, servo, q, qd, t, u0, K=K, mode=mode))
        if np.all((_input_appearance if per_input else _first_appearance)(D, scale) >= 0):
            break
        if not np.isfinite(D).any():  # the motion's series is not finite from its first solve (e.g. a
            break  # singular hyper-matrix); every higher order depends on it: none appears
    return D, scale


def _first_index(hit):
    """Per column of hit (K+1, k): the first row that is True, -1 for none."""
    return np.where(hit.any(axis=0), np.argmax(hit, axis=0), -1)


def _first_appearance(D, scale):
    """Per output i: the first order at which d sigma_i^(k) / du0 (all inputs) is nonzero."""
    mag = np.linalg.norm(D, axis=2)  # (K+1, l)
    return _first_index((mag > RELATIVE_DEGREE_RTOL * scale) & (scale > 0))


def _input_appearance(D, scale):
    """Per input j: the first order at which d sigma_i^(k) / du0_j is nonzero for some output i."""
    hit = (np.abs(D) > RELATIVE_DEGREE_RTOL * scale[:, :, None]) & (scale[:, :, None] > 0)
    return _first_index(np.any(hit, axis=1))


def relative_degree(model: Model, servo: ServoConstraint, q, qd, t=0.0, *, max_order: int = 8, u=None,
                    mode: str = "jet") -> np.ndarray:
    """Relative degree of each servo-constraint by autodiff (docs/theory.md, section 4D; (3.1)-(3.3)).

    For each sigma_i, the smallest j such that sigma_i^(j), computed along the constrained motion
    (q'' and lam from the hyper-matrix [[M, phi_q^T], [phi_q, 0]] with the exact, unstabilised
    acceleration-level constraints), depends on u^(0): the Taylor series of the motion comes from
    `_state_series` with u(s) = u0 + 0 s + ..., the dependence from `jax.jacfwd` in u0.  "Depends"
    means |d sigma_i^(j)/du0| > RELATIVE_DEGREE_RTOL (1e-9) x sum_k |d sigma_i^(j)/dq^(k)|
    |dq^(k)/du0| (chain-rule path magnitude: an exact cancellation leaves ~1e-16 of it, a
    physical coupling does not).  This is the first appearance per output, a property of the
    state: e.g. the trolley crane's load x_p has relative degree 4 with the cable vertical (the
    default start) but 2 with the cable inclined (then the decoupling matrix is singular; see
    `task_structure`).

    Arguments:
        model, servo: the `Model` (3.1)-(3.2) and the task (3.3); q, qd, t: a concrete state.
        max_order: highest derivative examined.
        u: the inputs at which the coupling is evaluated (default: the least-squares static
            inputs; the coupling can vanish at u = 0, e.g. a force acting through a tension).
        mode: "jet" or "jvp" (see `taylor_derivatives`).

    Returns:
        (l,) int array; -1 for an output that no input reaches up to max_order.
    """
    return _first_appearance(*_sensitivities(model, servo, q, qd, t, max_order, u, mode))
