"""Gradient memory of a long closed-loop rollout with and without jax.checkpoint (jaxctc.tune).

    python bench/tune_memory.py [N ...]

Compiles jax.grad of a tracking loss over an N-step crane rollout (LagrangeCTC, and
DiscretizationCTC with its Newton solves) with LoopOptions(remat=False/True) and prints
XLA's temp buffer size (memory_analysis().temp_size_in_bytes): nothing is run.
"""

import dataclasses
import sys

import jax
import jax.numpy as jnp

import jaxctc
from jaxctc import models, tracking_loss


def temp_mib(ctrl, name, N, checkpoint):
    ex = models.get("crane")
    ts = jnp.arange(N, dtype=jnp.float64) * 1e-3

    def f(g, q0, qd0):
        c = dataclasses.replace(ctrl, **{name: g})
        r = jaxctc.closed_loop(ex.model, c, q0, qd0, ts, options=jaxctc.LoopOptions(remat=checkpoint))
        return tracking_loss(r)

    mem = jax.jit(jax.grad(f)).lower(jnp.asarray(100.0), ex.q0, ex.qd0).compile().memory_analysis()
    return mem.temp_size_in_bytes / 2**20


def main(Ns):
    jax.config.update("jax_enable_x64", True)
    ex = models.get("crane")
    ctrls = [("LagrangeCTC", jaxctc.LagrangeCTC(ex.model, ex.servo), "k_beta"),
             ("DiscretizationCTC", jaxctc.DiscretizationCTC(ex.model, ex.servo, dt=1e-3), "kp")]
    print(f"{'controller':18s} {'N':>6s} {'no checkpoint MiB':>18s} {'checkpoint MiB':>15s}")
    for label, c, name in ctrls:
        for N in Ns:
            a, b = temp_mib(c, name, N, False), temp_mib(c, name, N, True)
            print(f"{label:18s} {N:6d} {a:18.2f} {b:15.2f}", flush=True)


if __name__ == "__main__":
    main([int(x) for x in sys.argv[1:]] or [1000, 5000])
