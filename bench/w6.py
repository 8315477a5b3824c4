"""W6: the derivative-array controller and inverse dynamics (issue 19, item 5).

(a) `jaxctc.DerivativeArrayCTC` in closed loop (`jaxctc.closed_loop`, throw=False, jitted and
vmapped over initial states, final state only returned, like `bench.workloads.jax_w1`) on the W1
crane (relative degrees (2, 2, 2, 2); bandwidth 10 gives the gains (K_beta, K_alpha) = (100, 20) of W1's
LagrangeCTC, so the two controllers compute the same inputs and their final states are compared)
and on the trolley crane's load task (relative degrees (4, 2), tangential: LagrangeCTC cannot
run it).  Trajectory-steps/s at B = 1 and 4096, compile time, and on the crane LagrangeCTC's W1
function (`bench.workloads.jax_w1`) at the same B and steps in the same run.

(b) Gradient cost for tuning: `jaxctc.tuning_objective` (as W3) with DerivativeArrayCTC's
("controller.bandwidth", "controller.alpha") on the crane, mis-modelled payload, B = 64 tasks:
(value and gradient) / (forward loss), forward mode (`tune`'s default for 2 parameters) and
reverse mode.

(c) The derivative-array inverse dynamics (`jaxctc.inverse_dynamics(method=DerivativeArray(...))`)
on the trolley crane, one trajectory: d (sum of u^2 h) / d m_load by `jax.grad` through the
jitted solve, against the forward solve; checked against central differences.
"""

from __future__ import annotations

import os

if __name__ == "__main__":  # `python -m bench.w6`: the XLA CPU settings of `python -m bench`
    from ._flags import set_xla_flags

    set_xla_flags()

import jax
import jax.numpy as jnp
import numpy as np

import jaxctc

from ._report import batch_timing, compiled_timing, rel, standalone
from .workloads import (DT, batch_states, crane, crane_tuning, derivative_array, gradient_mode, jax_w1, trolley,
                        trolley_states)

#: the crane's DerivativeArrayCTC bandwidth: (s + 10)^2 = s^2 + 20 s + 100, W1's LagrangeCTC gains
BANDWIDTH_CRANE = 10.0
BANDWIDTH_TROLLEY = 20.0  # as tests/test_derivative_array.py


def da_roll(model, servo, q0, qd0, N, bandwidth, dt=DT):
    """jit(vmap(closed loop of DerivativeArrayCTC)) -> (q[-1], qd[-1], the run's worst status)
    per start, storing only the final sample (LoopOptions(save="final"), as W1); the relative
    degrees found once at the concrete (q0, qd0)."""
    ctl = jaxctc.DerivativeArrayCTC.for_task(model, servo, q0, qd0, bandwidth=bandwidth)
    plant = jaxctc.Plant(model)
    ts = jnp.asarray(np.arange(N + 1) * dt)

    def roll(q0, qd0):
        r = jaxctc.closed_loop(plant, ctl, q0, qd0, ts, options=jaxctc.LoopOptions(save="final"), throw=False)
        return r.q[-1], r.qd[-1], r.status[0]

    return jax.jit(jax.vmap(roll)), ctl


def closed_loop_rows(smoke, reps, failures, w1=None):
    """w1: optional dict(N=steps, rows=W1's "jaxctc" entries by B, finals={B: (q, qd)}) of the same
    run (`python -m bench`): LagrangeCTC's numbers at a matching (B, steps) are taken from there
    instead of compiling `jax_w1` again."""
    ex = crane()
    tc = trolley()
    # (B, steps): the derivative-array step costs ~1e-4 s per trajectory-step here, so the large
    # batch runs fewer steps (the rate is per trajectory-step; compile does not depend on N)
    sizes = ((4, 20),) if smoke else ((1, 2000), (4096, 20))  # smoke: one batch size, one compile
    cases = (("crane", ex.model, ex.servo, ex.q0, ex.qd0, BANDWIDTH_CRANE, lambda B: batch_states(ex, B)),)
    if not smoke:
        cases += (("trolley_crane", tc.model, tc.servo, tc.q0, tc.qd0, BANDWIDTH_TROLLEY,
                   lambda B: trolley_states(tc, B)),)
    out = {}
    for name, model, servo, q0c, qd0c, bw, states in cases:
        rows = out[name] = {}
        fns = {}
        for B, N in sizes:
            if N not in fns:  # one jitted function per horizon: a second B reuses its trace
                fns[N] = da_roll(model, servo, q0c, qd0c, N, bw)
            f, ctl = fns[N]
            q0, qd0 = states(B)
            r = 1 if B >= 1024 else reps
            t, tcomp, (qf, qdf, st), _ = batch_timing(f, q0, qd0, r, warm=B < 1024)
            row = dict(B=B, N=N, s=t, steps_per_s=B * N / t, compile_s=tcomp, status_max=int(st.max()),
                       relative_degree=list(ctl.relative_degree), finite=bool(np.all(np.isfinite(qf)) and np.all(np.isfinite(qdf))))
            if name == "crane":
                if not row["finite"]:
                    failures.append(f"W6 crane B={B}: DerivativeArrayCTC final state not finite")
                if row["status_max"] != 0:
                    failures.append(f"W6 crane B={B}: DerivativeArrayCTC status {row['status_max']} (not SUCCESS) in some step")
                if w1 is not None and w1["N"] == N and B in w1["rows"] and B in w1["finals"]:
                    e, (ql, qdl) = w1["rows"][B], w1["finals"][B]
                    row["lagrange"] = dict(s=e["s"], steps_per_s=e["steps_per_s"], compile_s=e["compile_s"],
                                           status_max=e["status_max"], from_w1=True)
                else:
                    tl, tcl, (ql, qdl, stl), _ = batch_timing(jax_w1(ex, N), q0, qd0, r, warm=B < 1024)
                    row["lagrange"] = dict(s=tl, steps_per_s=B * N / tl, compile_s=tcl, status_max=int(stl.max()))
                row["ratio_to_lagrange"] = row["steps_per_s"] / row["lagrange"]["steps_per_s"]
                row["agreement_lagrange"] = rel(np.hstack([qf, qdf]), np.hstack([ql, qdl]))
                if not row["agreement_lagrange"] <= 1e-8:
                    failures.append(f"W6 crane B={B}: DerivativeArrayCTC and LagrangeCTC (same gains) final states "
                                    f"differ, rel {row['agreement_lagrange']:.2e}")
            rows[B] = row
            print(f"W6 {name} B={B} N={N}: DerivativeArrayCTC {row['steps_per_s']:.3g} steps/s, compile {tcomp:.1f} s, "
                  f"status max {row['status_max']}"
                  + (f"; LagrangeCTC {row['lagrange']['steps_per_s']:.3g} (ratio {row['ratio_to_lagrange']:.3g})"
                     if "lagrange" in row else ""), flush=True)
    return out


def tuning_gradient(smoke, reps, failures):
    """(value and gradient) / forward of `tuning_objective` for DerivativeArrayCTC on the crane."""
    ex = crane()
    Bg, N = (4, 10) if smoke else (64, 200)
    ctl = jaxctc.DerivativeArrayCTC.for_task(ex.model, ex.servo, ex.q0, ex.qd0, bandwidth=BANDWIDTH_CRANE)
    names = ("controller.bandwidth", "controller.alpha")
    objective = crane_tuning(ctl, names, Bg, N)
    _, theta0, vg_auto, batch_loss, data = objective()
    out = dict(batch=Bg, steps=N, params=list(names), mode_auto=gradient_mode("auto", theta0))
    variants = [("forward", batch_loss), ("gradient", vg_auto)]
    if not smoke:
        variants.append(("gradient_reverse", objective(gradient="reverse")[2]))
    for name, fn in variants:
        t, tcomp, res, _ = compiled_timing(jax.jit(fn), theta0, data, reps=reps)
        out[name] = dict(s=t, compile_s=tcomp, ratio=None)
        if name == "forward":
            out[name]["masked"] = int(np.sum(~np.asarray(res[2])))
        else:
            g = np.array([float(res[1][k]) for k in sorted(res[1])])
            out[name].update(grad=g.tolist(), ratio=t / out["forward"]["s"], masked=int(np.sum(~np.asarray(res[3]))))
            if not np.all(np.isfinite(g)):
                failures.append(f"W6 tuning {name}: non-finite gradient {g}")
        print(f"W6 tuning {name}: {t:.3f} s, compile {tcomp:.1f} s"
              + (f", ratio {out[name]['ratio']:.2f}" if out[name]["ratio"] else ""), flush=True)
    if "gradient_reverse" in out:
        d = rel(np.asarray(out["gradient_reverse"]["grad"]), np.asarray(out["gradient"]["grad"]))
        out["gradient_reverse"]["agreement"] = d
        if not d <= 1e-8:
            failures.append(f"W6 tuning: reverse and forward-mode gradients differ, rel {d:.2e}")
    out["ratio"] = out["gradient"]["ratio"]
    return out


def inverse_gradient(smoke, reps, failures):
    """d J / d m_load, J = h sum |u_k|^2 of the trolley crane's derivative-array inverse dynamics."""
    tc = trolley()
    h = 16e-3  # W4: the derivative array is exact to 1e-13 at every h (flat task), so the coarsest
    horizon = 0.5 if smoke else tc.t_final
    N = int(round(horizon / h)) + 1
    ts = jnp.asarray(np.arange(N) * h)
    method = derivative_array(tc)

    def J(m_load):
        model = tc.model.replace(params={**tc.model.params, "m_load": m_load})
        tr = jaxctc.inverse_dynamics(model, tc.servo, ts, tc.q0, tc.qd0, method=method, throw=False)
        return h * jnp.sum(tr.u**2), jnp.max(tr.status)

    m0 = jnp.asarray(tc.model.params["m_load"])
    out = dict(h=h, N=N, order=method.order, integrate=bool(method.integrate))
    for name, fn in (("forward", jax.jit(J)), ("gradient", jax.jit(jax.grad(lambda m: J(m)[0]))),
                     ("value_and_gradient", jax.jit(jax.value_and_grad(J, has_aux=True)))):
        t, tcomp, res, comp = compiled_timing(fn, m0, reps=reps)
        out[name] = dict(s=t, compile_s=tcomp)
        if name == "forward":
            out[name]["status_max"] = int(res[1])
            fwd = comp
        elif name == "gradient":
            g = float(res)
            out[name]["ratio"] = t / out["forward"]["s"]
        else:
            out[name]["ratio"] = t / out["forward"]["s"]
        print(f"W6 inverse dynamics {name}: {t * 1e3:.1f} ms, compile {tcomp:.1f} s"
              + (f", ratio {out[name]['ratio']:.2f}" if "ratio" in out[name] else ""), flush=True)
    eps = 1e-5 * float(m0)
    fd = (float(fwd(m0 + eps)[0]) - float(fwd(m0 - eps)[0])) / (2 * eps)
    out["grad"], out["grad_fd"] = g, fd
    out["agreement_fd"] = abs(g - fd) / max(abs(fd), 1e-300)
    if not (np.isfinite(g) and out["agreement_fd"] <= 1e-5):
        failures.append(f"W6 inverse dynamics: dJ/dm_load {g:.6e} vs central difference {fd:.6e}")
    out["ratio"] = out["gradient"]["ratio"]
    return out


def run(smoke: bool, reps: int, failures: list, w1=None) -> dict:
    """smoke: the crane's closed loop at B = 4, 20 steps, only (the two gradient parts
    compile ~25 s more; they run in the full bench and in `python -m bench.w6 --smoke`)."""
    out = dict(closed_loop=closed_loop_rows(smoke, reps, failures, w1))
    if not smoke or w1 is None:
        out["tuning"] = tuning_gradient(smoke, reps, failures)
        out["inverse"] = inverse_gradient(smoke, reps, failures)
    return out


def markdown(w6: dict) -> list[str]:
    L = ["", "## W6 derivative-array controller and inverse dynamics", "",
         "DerivativeArrayCTC in closed loop (RK4 plant, dt = 1 ms, final state only, jit(vmap) over starts); on the "
         f"crane with bandwidth {BANDWIDTH_CRANE:g} (the gains of W1's LagrangeCTC, so both compute the same inputs) "
         "beside LagrangeCTC's W1 function at the same B and steps.  The trolley crane's load task has relative "
         "degrees (4, 2): tangential, LagrangeCTC cannot run it.", "",
         "| model | B | steps | DerivativeArrayCTC steps/s | compile s | status max | LagrangeCTC steps/s | DA / Lagrange | "
         "agreement |", "|---|---|---|---|---|---|---|---|---|"]
    for name, rows in w6["closed_loop"].items():
        for B, r in rows.items():
            lg = r.get("lagrange")
            L.append(f"| {name} {tuple(r['relative_degree'])} | {B} | {r['N']} | {r['steps_per_s']:.3g} | {r['compile_s']:.1f} | "
                     f"{r['status_max']} | {'-' if lg is None else format(lg['steps_per_s'], '.3g')} | "
                     f"{'-' if lg is None else '**' + format(r['ratio_to_lagrange'], '.3g') + '**'} | "
                     f"{'-' if lg is None else format(r['agreement_lagrange'], '.1e')} |")
    if "tuning" not in w6:
        return L + ["", "(smoke run: the gradient parts of W6 run in the full bench and in `python -m bench.w6`)"]
    tu = w6["tuning"]
    L += ["", f"Tuning gradient (`tuning_objective`, crane, mis-modelled payload, {tuple(tu['params'])}, "
          f"B = {tu['batch']}, {tu['steps']} steps): forward {tu['forward']['s']:.3f} s "
          f"(compile {tu['forward']['compile_s']:.1f} s).", "",
          "| gradient | s | gradient / forward (target <= 4) | compile s |", "|---|---|---|---|"]
    for name, lab in (("gradient", f"`tune` default (auto -> {tu['mode_auto']} mode)"), ("gradient_reverse", "reverse mode")):
        if name in tu:
            L.append(f"| {lab} | {tu[name]['s']:.3f} | **{tu[name]['ratio']:.2f}** | {tu[name]['compile_s']:.1f} |")
    iv = w6["inverse"]
    L += ["", f"Inverse dynamics (DerivativeArray(order={iv['order']}, integrate={iv['integrate']}), trolley crane, "
          f"h = {iv['h'] * 1e3:g} ms, {iv['N']} samples, one trajectory): J = h sum |u|^2, dJ/dm_load by jax.grad "
          f"through the jitted solve (agreement with central differences {iv['agreement_fd']:.1e}).", "",
          "| | ms | / forward (target <= 4) | compile s |", "|---|---|---|---|",
          f"| forward solve | {iv['forward']['s'] * 1e3:.1f} | 1 | {iv['forward']['compile_s']:.1f} |",
          f"| jax.grad | {iv['gradient']['s'] * 1e3:.1f} | **{iv['gradient']['ratio']:.2f}** | {iv['gradient']['compile_s']:.1f} |",
          f"| jax.value_and_grad | {iv['value_and_gradient']['s'] * 1e3:.1f} | {iv['value_and_gradient']['ratio']:.2f} | "
          f"{iv['value_and_gradient']['compile_s']:.1f} |"]
    return L


def main(argv=None):
    """`python -m bench.w6 [--smoke]`: W6 alone (the full `python -m bench` runs it too); writes
    bench/results/w6-<time>.json and prints the markdown table."""
    return standalone("W6", run, markdown, argv, xla_flags=os.environ.get("XLA_FLAGS", ""))


if __name__ == "__main__":
    raise SystemExit(main())
