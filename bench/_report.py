"""Timing and reporting helpers of the benchmark: best-of timing, compile-then-time of a jitted
function, relative differences, and the command line of a workload run alone
(`python -m bench.<name>`).  Imports nothing of bench/ and nothing of jaxctc."""

from __future__ import annotations

import time

import numpy as np


def best_of(fn, reps):
    """(the shortest wall time of `reps` calls of fn, the last call's result)."""
    best, out = float("inf"), None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def compiled_timing(f, *args, reps, warm=True):
    """(best wall time of `reps` calls, compile time, the last call's outputs, the compiled
    program) of the jitted f on args: lowered and compiled once (that is the compile time), one
    untimed warm-up call first unless warm=False."""
    import jax

    t0 = time.perf_counter()
    comp = f.lower(*args).compile()
    t_compile = time.perf_counter() - t0
    if warm:
        jax.block_until_ready(comp(*args))
    t, out = best_of(lambda: jax.block_until_ready(comp(*args)), reps)
    return t, t_compile, out, comp


def batch_timing(f, q0, qd0, reps, warm=True):
    """`compiled_timing` of a rollout f(q0, qd0) over a batch of starts, outputs as NumPy arrays:
    (best s, compile s, [outputs], compiled)."""
    import jax.numpy as jnp

    t, tc, out, comp = compiled_timing(f, jnp.asarray(q0), jnp.asarray(qd0), reps=reps, warm=warm)
    return t, tc, [np.asarray(o) for o in out], comp


def rel(a, b):
    """max |a - b| / max |b| (b's scale floored at 1e-300)."""
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


def fmt(x, d=3):
    return "-" if x is None else f"{x:.{d}g}"


def standalone(key: str, run, markdown, argv=None, **extra) -> int:
    """`python -m bench.<key lower> [--smoke]`: one workload alone (the full `python -m bench` runs
    it too).  run(smoke, reps, failures) -> results; writes bench/results/<key lower>-<time>.json
    (with `extra` entries) and prints markdown(results); exit status 1 on failures."""
    import argparse
    import json
    import os

    import jax

    ap = argparse.ArgumentParser(prog=f"python -m bench.{key.lower()}")
    ap.add_argument("--smoke", action="store_true")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    failures: list = []
    out = run(args.smoke, 1 if args.smoke else 3, failures)
    folder = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, time.strftime(f"{key.lower()}-%Y%m%d-%H%M%S.json"))
    with open(path, "w") as f:
        json.dump({key: out, "failures": failures, **extra}, f, indent=1,
                  default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    print("\n".join(markdown(out)))
    print(f"\nwritten {path}; failures: {failures or 'none'}")
    return 1 if failures else 0
