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
3. the step's status is the sample's, worsened by the first stage's (``aux_status``), DIVERGED
   where the ``diverged`` test (built from a `Divergence`) says the sampled state, servo error or
   constraint drift left its bound, and NONFINITE once the state is not finite, or the hold is
   not finite although the sample reported no failure (a failed sample keeps its own status).

Everything is one `lax.scan`: it jits, vmaps and differentiates.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from ._numerics.loops import entangle
from ._status import Status

__all__ = ["Sample", "rk4", "time_loop", "Divergence", "divergence_test", "amax_over", "DEFAULT_DIVERGENCE"]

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

    The four stages are one `lax.scan` over the nodes c = (0, 1/2, 1/2, 1) with the weights
    (1, 2, 2, 1), so `accel` is traced and compiled once instead of four times: a closed loop's
    program is about a third smaller (trace and XLA compile -25 %) and a single trajectory runs
    about twice as fast (bench/NOTES.md).  The arithmetic is that of the unrolled
    formula, in the same order.

    Arguments:
        accel: ``accel(q, qd, t) -> (qdd, aux)``; aux of the first stage (at (q, qd, t)) is returned.

    Returns:
        (q_next, qd_next, aux_of_first_stage).
    """
    dtype = jnp.result_type(q, qd, dt)

    def stage(acc, node):
        sum_q, sum_v, kq, kv = acc  # the weighted sums so far and the previous stage's slopes
        c, w = node
        q_i, qd_i = q + c * dt * kq, qd + c * dt * kv
        kv_i, aux = accel(q_i, qd_i, t + c * dt)
        return (sum_q + w * qd_i, sum_v + w * kv_i, qd_i, kv_i), aux

    nodes = (jnp.asarray([0.0, 0.5, 0.5, 1.0], dtype), jnp.asarray([1.0, 2.0, 2.0, 1.0], dtype))
    # zeros batched (vmap) and differentiated (jvp) like the state, as the stages' sums will be,
    # so that the loop rules trace `accel` once (`_loops`): +0.0 for a finite state
    zero = ((q - q) + (qd - qd)).astype(dtype)
    (sum_q, sum_v, _, _), aux = jax.lax.scan(stage, (zero, zero, zero, zero), nodes)
    return q + dt / 6.0 * sum_q, qd + dt / 6.0 * sum_v, jax.tree_util.tree_map(lambda a: a[0], aux)


@dataclasses.dataclass(frozen=True)
class Divergence:
    """When a run counts as diverged (`Status.DIVERGED`): bounds relative to the task's scale.

    With the configuration scale L = `scale`, or max(1, max_i |q0_i|) (the size of the start
    configuration, in the model's units), and the servo scale S = max(L, max_k |sigma(q0, t_k)|)
    (the reference's range seen from the start state), step k is DIVERGED when (docs/theory.md,
    section 5)

        max |q_k - q0| > state * L   or   dt_k max |q'_k| > state * L     (the state left its scale)
        max |sigma(q_k, t_k)| > servo * S                              (the servo error exploded)
        max |phi(q_k, t_k)| > constraint * L + max |phi(q0, t0)|       (the constraint drifted)

    A field None switches that test off; ``divergence=None`` (in `simulate`, `closed_loop`,
    `evaluate`, `tune`) switches all off.  The defaults flag a run that has left any plausible
    motion of the task (a thousand times its size) or whose Baumgarte-stabilised constraint has
    drifted by 1 % of the configuration's size; a healthy run stays orders of magnitude inside.

    Arguments:
        state: bound on the state's excursion, in units of L (positive or None).
        servo: bound on |sigma|, in units of S (positive or None).
        constraint: bound on the drift of |phi|, in units of L (positive or None).
        scale: the scale L (and the floor of S) in the model's units; None derives it from q0.
    """

    state: float | None = 1e3
    servo: float | None = 1e3
    constraint: float | None = 1e-2
    scale: float | None = None

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v is None:
                continue
            try:
                ok = math.isfinite(float(v)) and float(v) > 0
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ValueError(f"Divergence: '{f.name}' must be a positive finite number or None, got {v!r}")
            object.__setattr__(self, f.name, float(v))

    @staticmethod
    def of(value, where: str) -> "Divergence | None":
        """`value` itself (a `Divergence` or None); TypeError otherwise."""
        if value is None or isinstance(value, Divergence):
            return value
        raise TypeError(
            f"{where}: argument 'divergence' must be a jaxctc.Divergence or None (no divergence check), "
            f"got {type(value).__name__}"
        )


#: The default divergence bounds of `simulate`, `closed_loop`, `evaluate` and `tune`.
DEFAULT_DIVERGENCE = Divergence()


def _amax(x: Array) -> Array:
    return jnp.max(jnp.abs(x)) if x.size else jnp.zeros((), x.dtype)


def amax_over(f: Callable[[Array], Array], ts: Array, block: int = 32) -> Array:
    """max_k |f(ts[k])| (a scalar), f evaluated vmapped over blocks of `block` grid times, the
    blocks in a loop: the values of ``max(abs(vmap(f)(ts)))`` bit for bit, with (block, ...)
    temporaries instead of (N, ...) ones (under a vmap over B runs, B x N of them: the
    divergence test's reference range of a 4096-run batch over 2000 samples took 262 MB)."""
    N = ts.shape[0]
    nb = -(-N // block)
    if nb == 1:
        return _amax(jax.vmap(f)(ts))
    tb = jnp.concatenate([ts, jnp.broadcast_to(ts[-1], (nb * block - N,))]).reshape(nb, block)  # pad: a repeat

    def one(m, tk):
        return jnp.maximum(m, _amax(jax.vmap(f)(tk))), None

    return jax.lax.scan(one, _amax(jax.vmap(f)(tb[0])), tb[1:])[0]


def divergence_test(div: "Divergence | None", q0: Array, *, phi0: Array | None = None,
                    sigma_ref: Array | None = None) -> Callable | None:
    """The per-step test of `Divergence` for one run (None when `div` is None).

    Arguments:
        div: the bounds; q0: (n,) start configuration (traced values are fine: the bounds are data).
        phi0: phi(q0, t0) (its violation is allowed on top of the drift bound; None: zero).
        sigma_ref: sigma(q0, t_k) over the grid, or its largest magnitude (`amax_over`): the
            reference's range (None: S = L).

    Returns:
        ``test(dt, q, qd, sigma=None, phi=None) -> bool`` (True: the step diverged).
    """
    if div is None:
        return None
    dtype = q0.dtype
    L = jnp.asarray(div.scale, dtype) if div.scale is not None else jnp.maximum(jnp.asarray(1.0, dtype), _amax(q0))
    S = L if sigma_ref is None else jnp.maximum(L, _amax(sigma_ref))
    drift0 = jnp.zeros((), dtype) if phi0 is None else _amax(phi0)

    def test(dt, q, qd, sigma=None, phi=None):
        out = jnp.asarray(False)
        if div.state is not None:
            out = out | (_amax(q - q0) > div.state * L) | (jnp.abs(dt) * _amax(qd) > div.state * L)
        if div.servo is not None and sigma is not None and sigma.size:
            out = out | (_amax(sigma) > div.servo * S)
        if div.constraint is not None and phi is not None and phi.size:
            out = out | (_amax(phi) > div.constraint * L + drift0)
        return out

    return test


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
    diverged: Callable[..., Array] | None = None,
    checkpoint: bool = False,
    unroll: int = 1,
    final_only: bool = False,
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
        diverged: ``diverged(t, dt, q, qd, record) -> bool`` at the sampled state (built with
            `divergence_test`): True makes the step DIVERGED (None: no test).
        checkpoint: rematerialise each step in reverse mode (`jax.checkpoint`): gradient memory
            grows with the horizon by the carry only.
        unroll: steps per iteration of the scan's loop (same results).
        final_only: keep only the last grid time's outputs (leading axis of length 1) and, as
            its status, the worst status of all steps: the loop stores nothing per step (a
            batch of long runs otherwise allocates and writes N rows of every output).  The
            arithmetic is the same; the values equal the last rows of the full outputs to
            round-off (XLA fuses the two programs differently).

    Returns:
        (q, qd, record, aux, status): q, qd (N, n) the sampled states at ts[k], the stacked records
        and first-stage auxes, and (N,) int32 statuses (with ``final_only``: (1, ...) rows of
        the last step, and (1,) the worst status of all steps).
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

        if substeps == 1:
            qn, qdn, aux = rk4(field, s.q, s.qd, t, h)
        else:  # one traced RK4 step for all substeps; the aux of the first

            def sub(c, j):
                qn_, qdn_, aux_ = rk4(field, c[0], c[1], t + j * h, h)
                return (qn_, qdn_), aux_

            (qn, qdn), auxs = jax.lax.scan(sub, (s.q, s.qd), jnp.arange(substeps, dtype=h.dtype))
            aux = jax.tree_util.tree_map(lambda a: a[0], auxs)
        st = jnp.asarray(s.status, jnp.int32)
        if aux_status is not None:
            st = jnp.maximum(st, jnp.asarray(aux_status(aux), jnp.int32))
        if diverged is not None:
            st = jnp.where(diverged(t, dt, s.q, s.qd, s.record), Status.DIVERGED, st)
        # NONFINITE once the state is not finite, or the hold is not finite without a failure of the
        # sample's own (a sample that failed, e.g. TANGENTIAL, is the cause of its NaN hold)
        finite = _finite(s.q, s.qd) & (_finite(s.hold) | (jnp.asarray(s.status) != Status.SUCCESS))
        st = jnp.where(finite, st, Status.NONFINITE).astype(jnp.int32)
        return (qn, qdn, s.carry), (s.q, s.qd, s.record, aux, st)

    body = jax.checkpoint(step, prevent_cse=False) if checkpoint else step
    # the carry enters batched wherever the state is (a controller state that starts from zeros,
    # a velocity not vmapped): vmap then batches the step once instead of twice (`_loops`)
    init = entangle((q0, qd0, carry0), q0, qd0)
    if not final_only:
        _, (q, qd, record, aux, status) = jax.lax.scan(body, init, jnp.arange(N), unroll=unroll)
        return q, qd, record, aux, status

    # the step's outputs are carried (each step overwrites the last one's), the status as the
    # running worst (`Status`: larger is worse).  Their shapes cost one abstract trace of the
    # step (about +15 % trace time); stacking them and keeping the last row instead is not
    # removed by XLA (hundreds of MB for a 4096 x 2000-step batch against a few; bench/NOTES.md)
    out_shape = jax.eval_shape(body, init, jnp.asarray(0))[1]
    out0 = entangle(jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), out_shape), q0, qd0)

    def body_final(c, k):
        state, out = body(c[0], k)
        return (state, out[:4] + (jnp.maximum(c[1][4], out[4]),)), None

    (_, last), _ = jax.lax.scan(body_final, (init, out0), jnp.arange(N), unroll=unroll)
    return jax.tree_util.tree_map(lambda a: a[None], last)
