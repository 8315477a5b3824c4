"""W8: stable (non-causal) inversion at scale (issue 37): `jaxctc.stable_inversion` of the cart-pole
tip with a massive rod (`m_bar = 0.2`, non-minimum phase, zero dynamics +-15.3 1/s) on a
10 000-node extended grid (3 s task, 1 s preview on each side, h = 0.5 ms; p = 11 unknowns per
node).  The solve under `jax.jit` (the task's parameters as the argument): compile time, the best
of `reps` calls after a warm-up, Newton iterations, and XLA's memory analysis of the compiled
solve (temp_size_in_bytes) beside the size of one dense (N p)^2 float64 Jacobian, which the banded
solve never forms.  The smoke run uses 400 nodes.
"""

from __future__ import annotations

import os

if __name__ == "__main__":  # `python -m bench.w8`: the XLA CPU settings of `python -m bench`
    from ._flags import set_xla_flags

    set_xla_flags()

import numpy as np

import jax
import jax.numpy as jnp

import jaxctc
import jaxctc.models

from ._report import compiled_timing, fmt, standalone


def run(smoke: bool, reps: int, failures: list) -> dict:
    ex = jaxctc.models.get("cartpole", m_bar=0.2)
    servo = ex.tasks["noncollocated"]
    st = jaxctc.task_structure(ex.model, servo, ex.q0, ex.qd0, 0.0)
    N = 400 if smoke else 10_000
    h = (ex.t_final + 2.0) / (N - 1)
    n_task = int(round(ex.t_final / h)) + 1
    ts = jnp.asarray(np.arange(n_task) * h)
    pre = (N - n_task) / 2 * h

    def solve(params):
        r = jaxctc.stable_inversion(ex.model, servo.replace(params=params), ts, ex.q0, ex.qd0, preview=pre,
                                    structure=st, throw=False)
        return r.u, r.status, r.stats["iterations"][0]

    t, tc, (u, status, iters), comp = compiled_timing(jax.jit(solve), servo.params, reps=reps)
    p = 2 * ex.q0.shape[0] + 2 + 1
    temp = int(comp.memory_analysis().temp_size_in_bytes)
    dense = (u.shape[0] * p) ** 2 * 8
    if not np.all(np.asarray(status) == jaxctc.Status.SUCCESS):
        failures.append("W8: stable_inversion of the cart-pole tip did not succeed")
    if temp >= 64 * u.shape[0] * p**2 * 8 or (not smoke and temp >= 0.01 * dense):  # O(N p^2), not O((N p)^2)
        failures.append(f"W8: the compiled solve's scratch ({temp} B) is not far below a dense Jacobian ({dense} B)")
    out = dict(nodes=int(u.shape[0]), h=h, p=p, solve_s=t, compile_s=tc, iterations=int(iters),
               temp_bytes=temp, dense_bytes=dense, peak_u=float(jnp.max(jnp.abs(u))))
    print(f"W8 stable inversion, cart-pole tip, N = {out['nodes']}: {t:.3f} s per solve ({int(iters)} Newton "
          f"iterations), compile {tc:.1f} s, temp {temp / 2**20:.0f} MiB vs dense {dense / 2**30:.1f} GiB", flush=True)
    return out


def markdown(r: dict) -> list:
    return ["", "## W8 stable inversion (cart-pole tip, massive rod, `jaxctc.stable_inversion` under jax.jit)", "",
            "Non-minimum phase (zero dynamics +-15.3 1/s); 3 s task with 1 s preview each side; banded Newton "
            "(block-tridiagonal Jacobian from autodiff, block QR along the grid).  Run alone: `python -m bench.w8`.", "",
            "| nodes N | h, ms | solve s (after compile) | Newton iterations | compile s | XLA temp, MiB | "
            "dense (N p)^2 float64, GiB | temp / dense |", "|---|---|---|---|---|---|---|---|",
            f"| {r['nodes']} | {r['h'] * 1e3:.3g} | {r['solve_s']:.3f} | {r['iterations']} | {r['compile_s']:.1f} | "
            f"{r['temp_bytes'] / 2**20:.0f} | {r['dense_bytes'] / 2**30:.1f} | {fmt(r['temp_bytes'] / r['dense_bytes'])} |"]


def main(argv=None):
    """`python -m bench.w8 [--smoke]`: W8 alone (the full `python -m bench` runs it too); writes
    bench/results/w8-<time>.json and prints the markdown table."""
    return standalone("W8", run, markdown, argv, xla_flags=os.environ.get("XLA_FLAGS", ""))


if __name__ == "__main__":
    raise SystemExit(main())
