"""The workloads shared by the bench scripts: the problems (crane, trolley crane), their batches of
starts, the gains and closed-form reference shared with the NumPy and CasADi implementations,
W1's jitted rollout, and the tuning problem of W3 and W6.

Imports nothing of bench/; the workload modules (run, w4, w6, profile_step, numpy_impl,
casadi_impl, casadi_sx) import from this one.
"""

from __future__ import annotations

import dataclasses

import numpy as np

import jax
import jax.numpy as jnp

import jaxctc
import jaxctc.models
# private, and stays so: which mode tune(gradient="auto") picks, reported beside W3's and W6's figures
from jaxctc._batch.tune import gradient_mode

__all__ = ["DT", "K_ALPHA", "K_BETA", "ALPHA", "BETA", "W1_UNROLL", "crane", "trolley", "crane_numbers",
           "batch_states", "trolley_states", "smooth", "jax_w1", "jax_w1_sharded", "derivative_array",
           "crane_tuning", "gradient_mode"]

DT = 1e-3


def _default(cls, name):
    return {f.name: f.default for f in dataclasses.fields(cls)}[name]


#: LagrangeCTC's default servo gains (20, 100) and Baumgarte gains (10, 10), the same numbers in
#: the NumPy and CasADi implementations
K_ALPHA, K_BETA = _default(jaxctc.LagrangeCTC, "k_alpha"), _default(jaxctc.LagrangeCTC, "k_beta")
ALPHA, BETA = _default(jaxctc.LagrangeCTC, "alpha"), _default(jaxctc.LagrangeCTC, "beta")
# the competitors use one pair of Baumgarte gains for controller and plant, as jaxctc's defaults do
assert (ALPHA, BETA) == (_default(jaxctc.Plant, "alpha"), _default(jaxctc.Plant, "beta"))

#: LoopOptions(unroll=...) of the W1 rollout: 2 steps per loop iteration (+10 % throughput,
#: about twice the compile time, same results; bench/NOTES.md)
W1_UNROLL = 2


def crane():
    return jaxctc.models.get("crane")


def trolley():
    return jaxctc.models.get("trolley_crane")


def crane_numbers(ex):
    """Plain floats/arrays of the crane's parameters (the same values for all three)."""
    p = {k: np.asarray(v, dtype=np.float64) for k, v in ex.model.params.items()}
    r = {k: np.asarray(v, dtype=np.float64) for k, v in ex.servo.params.items()}
    M = np.asarray(ex.model.M(ex.q0), dtype=np.float64)
    return p, r, M


def batch_states(ex, B):
    """B consistent initial states of the crane: the connector P2 displaced sideways by up to
    +-8 mm (phi only involves the payload bar, so every state stays consistent); at rest."""
    q0 = np.tile(np.asarray(ex.q0, np.float64), (B, 1))
    q0[:, 0] += 1e-3 * ((np.arange(B) % 17) - 8.0)
    return q0, np.zeros_like(q0)


def trolley_states(tc, B):
    """B consistent starts of the trolley crane at rest: trolley and load shifted together along
    the rail by up to +-8 mm (the rail constraint and the cable geometry are unchanged)."""
    q0 = np.tile(np.asarray(tc.q0, np.float64), (B, 1))
    d = 1e-3 * ((np.arange(B) % 17) - 8.0)
    q0[:, 0] += d
    q0[:, 2] += d
    return q0, np.zeros_like(q0)


def smooth(x):
    """smoothstep9 and its first two derivatives in x (clamped to [0, 1])."""
    x = np.clip(x, 0.0, 1.0)
    s = x**5 * (126.0 + x * (-420.0 + x * (540.0 + x * (-315.0 + 70.0 * x))))
    s1 = 630.0 * x**4 * (1 - x) ** 4
    s2 = 2520.0 * x**3 * (1 - x) ** 3 * (1 - 2 * x)
    return s, s1, s2


def jax_w1(ex, N):
    """The W1 rollout, jit(vmap) over the starts: the state after N steps and the run's worst
    status, stored as the reference stores it (LoopOptions(save="final"): nothing per step)."""
    ctl = jaxctc.LagrangeCTC(ex.model, ex.servo)
    plant = jaxctc.Plant(ex.model)
    ts = jnp.asarray(np.arange(N + 1) * DT)  # N steps: state after N steps is q[-1]
    opts = jaxctc.LoopOptions(unroll=W1_UNROLL, save="final")

    def roll(q0, qd0):
        r = jaxctc.closed_loop(plant, ctl, q0, qd0, ts, options=opts, throw=False)
        return r.q[-1], r.qd[-1], r.status[0]

    return jax.jit(jax.vmap(roll))


def jax_w1_sharded(ex, N):
    """`jax_w1` with the batch sharded over the host devices (one per core, bench/_flags.py), or
    None with a single device."""
    devs = jax.devices()
    if len(devs) < 2:
        return None
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    sh = NamedSharding(Mesh(np.array(devs), ("batch",)), PartitionSpec("batch"))
    return jax.jit(jax_w1(ex, N), in_shardings=(sh, sh), out_shardings=(sh, sh, None))


def derivative_array(ex):
    """`jaxctc.DerivativeArray` with the task's order and integrate (static options) found once,
    eagerly, at ex's start (W4, W6)."""
    st = jaxctc.task_structure(ex.model, ex.servo, ex.q0, ex.qd0, 0.0)
    return jaxctc.DerivativeArray(order=st.order, integrate=st.internal_dimension > 0)


def crane_tuning(ctl, params, B, N):
    """The tuning problem of W3 and W6: `tuning_objective` (what `jaxctc.tune` differentiates:
    tracking loss, masked batch mean) of the controller ctl on the crane plant with a
    mis-modelled payload (4.4 kg), over B of `batch_states`' starts and N samples at DT, in the
    parameters `params`.  Returns objective(**kw) -> tuning_objective(..., **kw)."""
    ex = crane()
    plant = jaxctc.Plant(ex.model.replace(params={**ex.model.params, "m_payload": jnp.asarray(4.4)}))
    ts = jnp.asarray(np.arange(N) * DT)
    q0, qd0 = batch_states(ex, B)
    tasks = jaxctc.TaskSet(jnp.asarray(q0), jnp.asarray(qd0))

    def objective(**kw):
        return jaxctc.tuning_objective(plant, ctl, tasks, ts, params_to_tune=tuple(params), **kw)

    return objective
