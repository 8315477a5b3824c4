"""W4: tangential inverse dynamics at equal accuracy (docs/theory.md, sections 4B and 4D).

The trolley crane's load task (relative degree 4, tangential) with its closed-form inputs
(`jaxctc.models.trolley_crane.exact_inputs`) as the reference.  For each method and step h: the
max input error relative to the input's peak, the wall time of one trajectory after compilation,
and trajectory-steps/s; then the time each method needs to reach 1 % and 1e-6.  Methods: jaxctc's
derivative array, direct discretization by backward Euler and BDF2, and CasADi's rootfinder on the
same backward-Euler equations (its accuracy is jaxctc BE's: same equations, checked on the final
state).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import jaxctc
from jaxctc.models.trolley_crane import exact_inputs

from ._report import compiled_timing, standalone
from .workloads import derivative_array, trolley

TOLS = (1e-2, 1e-6)


def run(smoke: bool, ca, n_cores: int, reps: int, failures: list) -> dict:
    tc = trolley()
    horizon = 0.5 if smoke else tc.t_final
    steps = (16e-3,) if smoke else (16e-3, 8e-3, 4e-3, 2e-3, 1e-3, 5e-4, 2.5e-4)
    exact = jax.jit(jax.vmap(lambda t: exact_inputs(t, tc.model.params, tc.servo.params)))
    methods = {
        "derivative_array": derivative_array(tc),  # order and integrate static: found once, eagerly
        "be": jaxctc.Discretization(scheme="be"),
        "bdf2": jaxctc.Discretization(scheme="bdf2"),
    }
    out = {"horizon_s": horizon, "rows": {}}
    for name, method in methods.items():
        rows = out["rows"][name] = []
        for h in steps:
            N = int(round(horizon / h)) + 1
            ts = jnp.asarray(np.arange(N) * h)
            f = jax.jit(lambda ts, m=method: jaxctc.inverse_dynamics(tc.model, tc.servo, ts, tc.q0, tc.qd0, method=m, throw=False))
            t, tcomp, tr, _ = compiled_timing(f, ts, reps=reps, warm=False)
            ue = np.asarray(exact(ts))
            err = float(np.max(np.abs(np.asarray(tr.u) - ue) / np.max(np.abs(ue), axis=0)))
            status = np.asarray(tr.status)
            rows.append(dict(h=h, N=N, s=t, steps_per_s=N / t, compile_s=tcomp, error=err,
                             success=float(np.mean(status == 0)), accuracy_lost=float(np.mean(status == 6)),
                             q_final=np.asarray(tr.q[-1]).tolist()))
            print(f"W4 {name} h={h * 1e3:g} ms: error {err:.2e}, {t * 1e3:.1f} ms, "
                  f"success {rows[-1]['success']:.2f}", flush=True)
    if ca is not None:
        from .casadi_sx import be_rollout

        rows = out["rows"]["casadi_be"] = []
        for h, be in zip(steps, out["rows"]["be"]):
            Nd = be["N"] - 1
            tcas, qc = be_rollout(tc, tc.servo, np.asarray(tc.servo.params["target"])[None, :], Nd, 1, reps, h=h)
            d = float(np.max(np.abs(qc[0] - np.asarray(be["q_final"]))) / np.max(np.abs(qc[0])))
            if not d <= 1e-8:
                failures.append(f"W4: CasADi and jaxctc backward Euler differ at h = {h}: rel {d:.2e}")
            rows.append(dict(h=h, N=be["N"], s=tcas, steps_per_s=be["N"] / tcas, error=be["error"], agreement=d))
            print(f"W4 casadi_be h={h * 1e3:g} ms: {tcas * 1e3:.1f} ms (agreement {d:.1e})", flush=True)
    for name, rows in out["rows"].items():
        for r in rows:
            r.pop("q_final", None)
        out.setdefault("time_to", {})[name] = {
            str(tol): min((r["s"] for r in rows if r["error"] <= tol), default=None) for tol in TOLS}
    da = out["rows"]["derivative_array"]
    if max(r["error"] for r in da) > 1e-8:
        failures.append(f"W4: derivative-array input error {max(r['error'] for r in da):.2e} > 1e-8 of peak")
    return out


def markdown(w4: dict) -> list[str]:
    L = ["", f"## W4 tangential inverse dynamics at equal accuracy (trolley crane, {w4['horizon_s']:g} s, one trajectory)", "",
         "Max input error relative to the input's peak, against the closed-form (flat) inputs; time after compilation.", "",
         "| method | " + " | ".join(f"h = {r['h'] * 1e3:g} ms" for r in next(iter(w4["rows"].values()))) + " |",
         "|---|" + "---|" * len(next(iter(w4["rows"].values())))]
    for name, rows in w4["rows"].items():
        L.append(f"| {name} | " + " | ".join(f"{r['error']:.1e} ({r['s'] * 1e3:.0f} ms, {r['steps_per_s']:.2g}/s)" for r in rows) + " |")
    L += ["", "| method | time to 1 % | time to 1e-6 |", "|---|---|---|"]
    for name, tt in w4["time_to"].items():
        cells = [("-" if v is None else f"{v * 1e3:.1f} ms") for v in tt.values()]
        L.append(f"| {name} | " + " | ".join(cells) + " |")
    return L


def main(argv=None):
    """`python -m bench.w4 [--smoke]`: W4 alone (the full `python -m bench` runs it too); writes
    bench/results/w4-<time>.json and prints the markdown table."""
    import os

    try:
        import casadi as ca
    except ImportError:
        ca = None
    return standalone("W4", lambda smoke, reps, failures: run(smoke, ca, os.cpu_count() or 1, reps, failures),
                      markdown, argv)


if __name__ == "__main__":
    raise SystemExit(main())
