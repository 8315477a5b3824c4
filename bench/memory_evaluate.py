"""Peak memory of a chunked `jaxctc.evaluate` at B = 20000 tasks (slow; not part of the tests).

    python bench/memory_evaluate.py [--tasks 20000] [--chunk 64] [--horizon 0.5]

Crane (Fig. 3.1) under LagrangeCTC, dt = 5 ms, 2 plant substeps, disturbed plant with 10 %
mass spread.  Reports the peak resident set size (ru_maxrss) after a small warm-up run (which
includes compilation) and after the full run: the difference is what the B-sized batch adds on
top of the per-chunk working set, i.e. only the per-task metrics (O(B), a few MB).
"""

import argparse
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxctc
import jaxctc.models
from jaxctc import TaskSet, evaluate


def rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", type=int, default=20000)
    ap.add_argument("--chunk", type=int, default=64)
    ap.add_argument("--horizon", type=float, default=0.5)
    a = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    ex = jaxctc.models.get("crane")
    ctrl = jaxctc.LagrangeCTC(ex.model, ex.servo)
    ts = jnp.arange(int(round(a.horizon / 0.005)) + 1) * 0.005
    tasks = TaskSet.sample(ex, a.tasks, seed=0)
    kw = dict(substeps=2, options=jaxctc.LoopOptions(disturbance_std=0.2), chunk_size=a.chunk, progress=False)
    t = time.perf_counter()
    evaluate(jaxctc.Plant(ex.model), ctrl, tasks[: a.chunk], ts, **kw)
    base = rss_mib()
    print(f"warm-up ({a.chunk} tasks, incl. compile): {time.perf_counter() - t:.1f} s, peak RSS {base:.0f} MiB")
    t = time.perf_counter()
    res = evaluate(jaxctc.Plant(ex.model), ctrl, tasks, ts, **kw)
    wall = time.perf_counter() - t
    peak = rss_mib()
    per_chunk = a.chunk * len(ts) * (4 * 6 + 2 * 4 + 1 + 1) * 8 / 2**20
    print(f"B = {a.tasks}, chunk {a.chunk}, N = {len(ts)} samples: {wall:.1f} s, peak RSS {peak:.0f} MiB "
          f"(+{peak - base:.0f} MiB over the warm-up; stacked rollout of one chunk ~{per_chunk:.1f} MiB; "
          f"unchunked it would be ~{per_chunk * a.tasks / a.chunk:.0f} MiB)")
    print("status:", res.status_counts(), " median servo_rms", float(np.median(res["servo_rms"])))


if __name__ == "__main__":
    main()
