"""`python -m bench.host_speed`: how fast this host builds programs right now (seconds, lower is
faster): one closed-loop configuration traced, lowered and compiled by XLA at its default level
(the crane of the source text, `LagrangeCTC` with k_alpha = 10, k_beta = 25, vmapped over 64
initial states, 100 samples, a user's `jax.jit`).

The figures of the test suite and the demo in README.md and bench/NOTES.md come with this
number, run on a fixed older version of jaxctc (the code of 125ef04, e.g. from a `git worktree`
on PYTHONPATH), so that it measures the host and not the change being measured: 2.6-3.0 s on a
quiet host, 3.5-4.5 s on a slow one.  Nothing is run, only built.

``python -m bench.host_speed --jaxctc-jit`` builds the same program with `jaxctc.jit` (jaxctc's
XLA options, as its own entry points compile) instead: the figure of W7 (bench/startup.py).
"""

import time

import jax
import jax.numpy as jnp


def main(argv=None) -> float:
    import sys

    use_jaxctc_jit = "--jaxctc-jit" in (sys.argv[1:] if argv is None else argv)
    jax.config.update("jax_enable_x64", True)
    import jaxctc
    from jaxctc import models

    c = models.get("crane")
    ctrl = jaxctc.LagrangeCTC(c.model, c.servo, k_alpha=10.0, k_beta=25.0)
    q0 = jnp.tile(c.q0, (64, 1))
    ts = jnp.linspace(0.0, 1.0, 100)
    jit = jaxctc.jit if use_jaxctc_jit else jax.jit
    f = jit(jax.vmap(lambda q: jaxctc.closed_loop(c.model, ctrl, q, c.qd0, ts, throw=False).servo_error))
    t0 = time.perf_counter()
    f.lower(q0).compile()
    dt = time.perf_counter() - t0
    how = " with jaxctc.jit" if use_jaxctc_jit else ""
    print(f"host speed: {dt:.2f} s to build one closed-loop configuration{how} (jaxctc {jaxctc.__version__})")
    return dt


if __name__ == "__main__":
    main()
