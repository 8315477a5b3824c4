"""The one time-stepping loop: sample, hold, integrate with RK4 substeps, propagate the status.

`simulate` (given inputs), `closed_loop` (a controller in the loop) and the inverse dynamics that
integrate a vector field (`Multipliers`, `DerivativeArray`) all run this loop (docs/theory.md,
sections 3 and 5).  At each grid time t_k:

1. ``sample(k, t_k, dt_k, q, qd, carry)`` looks at the state and returns a `Sample`: the state to
   integrate from (the same, or a projection of it), what is held over [t_k, t_k+1) (an input
   under zero-order hold, or nothing), the new loop carry (controller state), a status and the
   record to store for step k;
2. ``substeps`` classical RK4 steps of ``accel(q, qd, t, hold) -> (q'', aux)`` integrate to
   t_k+1; the aux of the very first stage (at the sampled state and t_k) is stored too (the plant
   multipliers, or a solve whose status counts);
3. the step's status is the sample's, worsened by the first stage's (``aux_status``), and
   NONFINITE once the state or the hold is not finite.

Everything is one `lax.scan`: it jits, vmaps and differentiates.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from ._status import Status

__all__ = ["Sample", "rk4", "time_loop"]

Array = jax.Array


class Sample(NamedTuple):
    """What the loop's `sample` function returns at one grid time (see the module docstring)."""

    q: Array
    qd: Array
    hold: Any
    carry: Any
    status: Array
    record: Any


def rk4(accel: Callable, q: Array, qd: Array, t, dt) -> tuple[Array, Array, Any]:
    """One classical RK4 step of q'' = a(q, q', t) over [t, t + dt].

    Arguments:
        accel: ``accel(q, qd, t) -> (qdd, aux)``; aux of the first stage (at (q, qd, t)) is returned.

    Returns:
        (q_next, qd_next, aux_of_first_stage).
    """
    k1v, aux = accel(q, qd, t)
    k1q = qd
    k2q, k2v = qd + 0.5 * dt * k1v, accel(q + 0.5 * dt * k1q, qd + 0.5 * dt * k1v, t + 0.5 * dt)[0]
    k3q, k3v = qd + 0.5 * dt * k2v, accel(q + 0.5 * dt * k2q, qd + 0.5 * dt * k2v, t + 0.5 * dt)[0]
    k4q, k4v = qd + dt * k3v, accel(q + dt * k3q, qd + dt * k3v, t + dt)[0]
    qn = q + dt / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
    qdn = qd + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return qn, qdn, aux


def _finite(*trees) -> Array:
    leaves = [x for t in trees for x in jax.tree_util.tree_leaves(t) if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves])) if leaves else jnp.asarray(True)


def time_loop(
    ts: Array,
    q0: Array,
    qd0: Array,
    carry0: Any,
    sample: Callable[..., Sample],
    accel: Callable[..., tuple[Array, Any]],
    *,
    substeps: int = 1,
    aux_status: Callable[[Any], Array] | None = None,
    checkpoint: bool = False,
    unroll: int = 1,
) -> tuple[Array, Array, Any, Any, Array]:
    """Run the sample-hold-integrate loop over the grid `ts` (see the module docstring).

    Arguments:
        ts: (N,) increasing grid; the last point is sampled (with the last step size as its
            dt) and the state integrated past it is discarded.
        q0, qd0: (n,) initial state.
        carry0: initial loop carry (controller state; ``()`` if none).
        sample: ``sample(k, t, dt, q, qd, carry) -> Sample``.
        accel: ``accel(q, qd, t, hold) -> (qdd, aux)``.
        substeps: RK4 steps per grid interval (static).
        aux_status: status of the first stage's aux (None: success).
        checkpoint: rematerialise each step in reverse mode (`jax.checkpoint`): gradient memory
            grows with the horizon by the carry only.
        unroll: steps per iteration of the scan's loop (same results).

    Returns:
        (q, qd, record, aux, status): q, qd (N, n) the sampled states at ts[k], the stacked records
        and first-stage auxes, and (N,) int32 statuses.
    """
    N = ts.shape[0]

    def step(state, k):
        q, qd, carry = state
        t = ts[k]
        # the last sample is not integrated past; its controller still sees the last step size
        dt = jnp.where(k < N - 1, ts[jnp.minimum(k + 1, N - 1)] - t, t - ts[jnp.maximum(k - 1, 0)])
        s = sample(k, t, dt, q, qd, carry)
        h = dt / substeps

        def field(q_, qd_, t_):
            return accel(q_, qd_, t_, s.hold)

        qn, qdn, aux = rk4(field, s.q, s.qd, t, h)
        if substeps > 1:

            def sub(c, j):
                return rk4(field, c[0], c[1], t + j * h, h)[:2], None

            (qn, qdn), _ = jax.lax.scan(sub, (qn, qdn), jnp.arange(1, substeps, dtype=h.dtype))
        st = jnp.asarray(s.status, jnp.int32)
        if aux_status is not None:
            st = jnp.maximum(st, jnp.asarray(aux_status(aux), jnp.int32))
        st = jnp.where(_finite(s.q, s.qd, s.hold), st, Status.NONFINITE).astype(jnp.int32)
        return (qn, qdn, s.carry), (s.q, s.qd, s.record, aux, st)

    body = jax.checkpoint(step, prevent_cse=False) if checkpoint else step
    _, (q, qd, record, aux, status) = jax.lax.scan(body, (q0, qd0, carry0), jnp.arange(N), unroll=unroll)
    return q, qd, record, aux, status
