"""W5: a 100 x 100 stability chart of the crane under LagrangeCTC in one call (docs/theory.md,
section 8): `jaxctc.stability_chart` over (k_alpha, k_beta) at dt = 10 ms, no delay; the time of
one call after compilation (best of `reps`) and the compile time (first call minus a warm call).
The smoke run charts a unit mass (the sampled double integrator) on 10 x 10 gains instead: the
same code path at a few seconds of compilation (the crane's takes ~30 s on 2 cores).
"""

from __future__ import annotations

import time

import numpy as np

import jaxctc

from .workloads import crane


_MODEL = {}  # model and task, built once outside any trace (run)


def _make(k_alpha, k_beta):  # module level: the compiled chart is reused between calls
    return jaxctc.LagrangeCTC(_MODEL["model"], _MODEL["servo"], k_alpha=k_alpha, k_beta=k_beta)


def _unit_mass():
    import jax.numpy as jnp

    model = jaxctc.Model(mass=jnp.eye(1), forces=lambda q, qd, t, p: jnp.zeros(1), inputs=jnp.eye(1))
    return model, jaxctc.ServoConstraint(lambda q, t, p: q), jnp.zeros(1), jnp.zeros(1)


def run(smoke: bool, reps: int, failures: list) -> dict:
    if smoke:
        name, (model, servo, q0, qd0) = "unit mass", _unit_mass()
    else:
        ex = crane()
        name, model, servo, q0, qd0 = "crane", ex.model, ex.servo, ex.q0, ex.qd0
    _MODEL.update(model=model, servo=servo)
    n = 10 if smoke else 100
    grid = {"k_alpha": np.linspace(1.0, 300.0, n), "k_beta": np.linspace(1.0, 20000.0, n)}

    def chart():
        return jaxctc.stability_chart(model, _make, q0, qd0, 0.0, 0.01, grid)

    t0 = time.perf_counter()
    first = chart()
    t_first = time.perf_counter() - t0
    best = np.inf
    for _ in range(max(1, reps)):
        t0 = time.perf_counter()
        ch = chart()
        best = min(best, time.perf_counter() - t0)
    if not np.array_equal(ch.spectral_radius, first.spectral_radius):
        failures.append("W5: two calls of the same stability chart differ")
    if not np.all(np.isfinite(ch.spectral_radius)):
        failures.append("W5: non-finite spectral radius in the crane chart")
    out = dict(model=name, grid=[n, n], points=n * n, call_s=best, compile_s=max(t_first - best, 0.0),
               points_per_s=n * n / best, stable_fraction=float(ch.stable.mean()))
    print(f"W5 stability chart ({name}) {n}x{n}: {best:.3f} s per call ({n * n / best:.3g} points/s), "
          f"compile {out['compile_s']:.1f} s, {out['stable_fraction']:.1%} stable", flush=True)
    return out


def markdown(r: dict) -> list:
    return ["", "## W5 stability chart (LagrangeCTC, dt = 10 ms, `jaxctc.stability_chart`)", "",
            "| model | grid | one call after compile, s | grid points/s | compile s | stable share |",
            "|---|---|---|---|---|---|",
            f"| {r['model']} | {r['grid'][0]} x {r['grid'][1]} | {r['call_s']:.3f} | {r['points_per_s']:.3g} | {r['compile_s']:.1f} | "
            f"{r['stable_fraction']:.1%} |"]
