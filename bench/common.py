"""The crane workload shared by the three implementations: parameters, batch of initial states,
and the closed-form reference (smoothstep9) with its time derivatives."""

from __future__ import annotations

import numpy as np

import jaxctc
import jaxctc.models
from jaxctc._simulate import DEFAULT_ALPHA, DEFAULT_BETA

DT = 1e-3
K_ALPHA, K_BETA = 20.0, 100.0  # LagrangeCTC defaults
ALPHA, BETA = DEFAULT_ALPHA, DEFAULT_BETA


def crane():
    return jaxctc.models.get("crane")


def crane_numbers(ex):
    """Plain floats/arrays of the crane's parameters (the same values for all three)."""
    p = {k: np.asarray(v, dtype=np.float64) for k, v in ex.model.params.items()}
    r = {k: np.asarray(v, dtype=np.float64) for k, v in ex.servo.params.items()}
    M = np.asarray(ex.model.M(ex.q0), dtype=np.float64)
    return p, r, M


def batch_states(ex, B):
    """B consistent initial states: the connector P2 displaced sideways by up to +-8 mm (phi only
    involves the payload bar, so every state stays consistent); at rest."""
    q0 = np.tile(np.asarray(ex.q0, np.float64), (B, 1))
    q0[:, 0] += 1e-3 * ((np.arange(B) % 17) - 8.0)
    return q0, np.zeros_like(q0)


def smooth(x):
    """smoothstep9 and its first two derivatives in x (clamped to [0, 1])."""
    x = np.clip(x, 0.0, 1.0)
    s = x**5 * (126.0 + x * (-420.0 + x * (540.0 + x * (-315.0 + 70.0 * x))))
    s1 = 630.0 * x**4 * (1 - x) ** 4
    s2 = 2520.0 * x**3 * (1 - x) ** 3 * (1 - 2 * x)
    return s, s1, s2


def standalone(key: str, run, markdown, argv=None, **extra) -> int:
    """`python -m bench.<key lower> [--smoke]`: one workload alone (the full `python -m bench` runs
    it too).  run(smoke, reps, failures) -> results; writes bench/results/<key lower>-<time>.json
    (with `extra` entries) and prints markdown(results); exit status 1 on failures."""
    import argparse
    import json
    import os
    import time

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


def best_of(fn, reps):
    """(the shortest wall time of `reps` calls of fn, the last call's result)."""
    import time

    best, out = float("inf"), None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out
