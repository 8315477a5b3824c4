"""`python -m bench [--smoke] [--out DIR]`: W1 closed loop, W2 direct discretization, W3 gradient,
W4 tangential inverse dynamics at equal accuracy (bench/w4.py), W5 stability chart
(bench/stability.py), W6 derivative-array controller and inverse dynamics (bench/w6.py), W7 build
time and start-up (bench/startup.py), W8 stable inversion at N = 10 000 (bench/w8.py), compile
times, horizon scaling; jaxctc vs CasADi generated C
vs batched NumPy, side by side.

The top of bench/'s imports: this module imports the workload modules, which import only
`bench.workloads`, `bench._report` and the competitors' implementations, never this one."""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys

import numpy as np

import jax
import jax.numpy as jnp

import jaxctc

from . import stability as w5_mod, startup as w7_mod, w4 as w4_mod, w6 as w6_mod, w8 as w8_mod
from ._report import batch_timing, best_of as _best, compiled_timing, fmt as _fmt, rel
from .numpy_impl import CraneNumpy
from .workloads import (DT, W1_UNROLL, batch_states, crane, crane_numbers, crane_tuning, gradient_mode, jax_w1,
                        jax_w1_sharded)

HERE = os.path.dirname(os.path.abspath(__file__))


def peak_flops():
    n = 2000
    a = np.random.default_rng(0).standard_normal((n, n))
    a @ a
    t, _ = _best(lambda: a @ a, 3)
    return 2.0 * n**3 / t


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m bench")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes (B in {1, 4}, 20 steps)")
    ap.add_argument("--out", default=HERE, help="where results/, RESULTS.md and the PNG go")
    ap.add_argument("--no-casadi", action="store_true")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # jaxctc computes in float64 and asks its caller to switch it on
    smoke = args.smoke
    Bs = [1, 4] if smoke else [1, 64, 1024, 4096]
    N = 20 if smoke else 2000
    reps = 1 if smoke else 3
    n_cores = os.cpu_count() or 1
    try:
        if args.no_casadi:
            raise ImportError
        import casadi as ca

        from .casadi_impl import CraneCasadi, batched, compile_external, rollout_fold, rollout_function
        from .casadi_sx import be_rollout
    except ImportError:
        ca = None

    ex = crane()
    p, r, M = crane_numbers(ex)
    res = dict(
        machine=dict(platform=platform.platform(), processor=platform.processor(), cpus=n_cores,
                     python=sys.version.split()[0]),
        versions=dict(jax=jax.__version__, numpy=np.__version__, jaxctc=jaxctc.__version__,
                      casadi=None if ca is None else ca.__version__),
        settings=dict(dt=DT, steps=N, batches=Bs, smoke=smoke, xla_flags=os.environ.get("XLA_FLAGS", ""),
                      w1_unroll=W1_UNROLL),
    )
    peak = peak_flops()
    res["peak_flops_np_dot"] = peak
    failures = []
    nb = CraneNumpy(p, r, M)

    # ---------------- W1 closed loop
    # casadi_fold: the strongest CasADi formulation (the reference): the whole rollout generated
    # as C (step.fold(N)), thread map over the batch.  casadi: the step as generated C, the time
    # loop in CasADi's virtual machine (mapaccum), thread map.
    w1 = {"jaxctc": {}, "jaxctc_sharded": {}, "casadi_fold": {}, "casadi": {}, "numpy": {}}
    w1_finals = {}  # LagrangeCTC's final states by B, for W6's cross-check
    w1_compiled = {}  # W1's compiled rollouts by B: the horizon row with W1's N and B is the same program
    fj = jax_w1(ex, N)
    fs = jax_w1_sharded(ex, N)
    if ca is not None:
        cc = CraneCasadi(p, r, M)
        step = cc.step_function()
        ext, cinfo = compile_external(step, "crane_step")
        res["casadi_build"] = {k: v for k, v in cinfo.items() if k != "so"}
        res["casadi_step_instructions"] = int(step.n_instructions())
        fold, finfo = rollout_fold(step, N)
        res["casadi_fold_build"] = {k: v for k, v in finfo.items() if k != "so"}
    for B in Bs:
        q0, qd0 = batch_states(ex, B)
        t, tc, (qj, qdj, st), w1_compiled[B] = batch_timing(fj, q0, qd0, reps)
        w1["jaxctc"][B] = dict(s=t, steps_per_s=B * N / t, compile_s=tc, status_max=int(st.max()))
        finals = {"jaxctc": np.hstack([qj, qdj])}
        w1_finals[B] = (qj, qdj)
        if fs is not None and B % len(jax.devices()) == 0:
            t, tc, (qs, qds, sts), _ = batch_timing(fs, q0, qd0, reps)
            w1["jaxctc_sharded"][B] = dict(s=t, steps_per_s=B * N / t, compile_s=tc, status_max=int(sts.max()),
                                           devices=len(jax.devices()))
            finals["jaxctc_sharded"] = np.hstack([qs, qds])
        tn, (qn, qdn) = _best(lambda: nb.rollout(q0, qd0, N), 1 if B >= 1024 else reps)
        w1["numpy"][B] = dict(s=tn, steps_per_s=B * N / tn)
        finals["numpy"] = np.hstack([qn, qdn])
        if ca is not None:
            roll = rollout_function(ext, N, B, n_cores)
            x0 = np.vstack([q0.T, qd0.T])
            tsr = (np.arange(N) * DT)[None, :]
            tcas, xf = _best(lambda: np.asarray(roll(x0, tsr)), reps)
            w1["casadi"][B] = dict(s=tcas, steps_per_s=B * N / tcas)
            finals["casadi"] = xf.T
            rf = batched(fold, B, n_cores)
            tfold, xff = _best(lambda: np.asarray(rf(x0, tsr)), reps)
            w1["casadi_fold"][B] = dict(s=tfold, steps_per_s=B * N / tfold, threads=n_cores if B > 1 else 1)
            finals["casadi_fold"] = xff.T
        for a in finals:
            for b in finals:
                if a < b:
                    d = rel(finals[a], finals[b])
                    w1.setdefault("agreement", {})[f"{B}:{a}-{b}"] = d
                    if not d <= 1e-8:
                        failures.append(f"W1 B={B}: {a} and {b} final states differ, rel {d:.2e}")
        print(f"W1 B={B:5d}: " + "  ".join(f"{k} {w1[k][B]['steps_per_s']:.3g}" for k in ("jaxctc", "jaxctc_sharded", "casadi_fold", "casadi", "numpy") if B in w1[k]) + " steps/s", flush=True)
    res["W1"] = w1

    # flops per step: XLA's count of one unbatched jaxctc step, CasADi's instruction count
    ctl = jaxctc.LagrangeCTC(ex.model, ex.servo)
    plant = jaxctc.Plant(ex.model)
    one = jax.jit(lambda q, qd: jaxctc.closed_loop(plant, ctl, q, qd, jnp.asarray([0.0, DT])).q[-1])
    try:
        ca_ = one.lower(ex.q0, ex.qd0).compile().cost_analysis()
        ca_ = ca_[0] if isinstance(ca_, list) else ca_
        xla_flops = float(ca_.get("flops", float("nan"))) / 2.0  # 2 scan iterations
    except Exception:  # noqa: BLE001
        xla_flops = float("nan")
    res["flops_per_step"] = dict(xla_jaxctc=xla_flops, casadi_instructions=res.get("casadi_step_instructions"))
    fl = res.get("casadi_step_instructions") or xla_flops
    res["flop_bound_fraction"] = {k: {B: v[B]["steps_per_s"] * fl / peak for B in v} for k, v in w1.items() if k != "agreement"}

    # ---------------- horizon scaling at B = 1024 (jaxctc, CasADi)
    hz = {"jaxctc": {}, "casadi": {}}
    Bh = 4 if smoke else 1024
    for Nh in ([20] if smoke else [500, 1000, 2000, 4000]):
        q0, qd0 = batch_states(ex, Bh)
        if Nh == N and Bh in w1_compiled:  # W1's program (the same N and B): timed again, its compile time
            comp = w1_compiled[Bh]
            t, _ = _best(lambda: jax.block_until_ready(comp(jnp.asarray(q0), jnp.asarray(qd0))), reps)
            tc = w1["jaxctc"][Bh]["compile_s"]
        else:
            t, tc, _, _ = batch_timing(jax_w1(ex, Nh), q0, qd0, reps)
        hz["jaxctc"][Nh] = dict(steps_per_s=Bh * Nh / t, compile_s=tc)
        if ca is not None:
            roll = rollout_function(ext, Nh, Bh, n_cores)
            tcas, _ = _best(lambda: roll(np.vstack([q0.T, qd0.T]), (np.arange(Nh) * DT)[None, :]), reps)
            hz["casadi"][Nh] = dict(steps_per_s=Bh * Nh / tcas)
        print(f"horizon N={Nh}: jaxctc {hz['jaxctc'][Nh]['steps_per_s']:.3g} steps/s", flush=True)
    res["horizon"] = hz

    # ---------------- W3 gradient of the tuning loss w.r.t. (log k_alpha, log k_beta)
    # `jaxctc.tune`'s own objective (tracking loss, masked batch mean over B tasks, mis-modelled
    # plant): "forward" is its loss alone; "gradient" is its value_and_grad as `tune` computes it
    # (gradient="auto" without remat: forward mode for 2 parameters); reverse mode is reported
    # beside it, plain and with LoopOptions(remat=True) (what gradient="auto" uses with remat).
    Bg = 4 if smoke else 256
    ctl = jaxctc.LagrangeCTC(ex.model, ex.servo, k_alpha=20.0, k_beta=100.0)
    objective = crane_tuning(ctl, ("controller.k_alpha", "controller.k_beta"), Bg, N)
    _, theta0, vg_auto, batch_loss, data = objective()
    vg_rev = objective(gradient="reverse")[2]
    vg_ck = objective(gradient="reverse", options=jaxctc.LoopOptions(remat=True))[2]
    w3 = dict(mode_auto=gradient_mode("auto", theta0), batch=Bg, steps=N)
    variants = (("forward", jax.jit(batch_loss)), ("gradient", jax.jit(vg_auto)),
                ("gradient_reverse", jax.jit(vg_rev)), ("gradient_checkpoint", jax.jit(vg_ck)))
    if smoke:  # the smoke test checks that the code runs: the reverse-mode variants differ by keywords
        variants = variants[:2]
    for name, fn in variants:
        t, tc, out, comp = compiled_timing(fn, theta0, data, reps=reps)
        try:
            ma = comp.memory_analysis()
            mem = int(ma.temp_size_in_bytes + ma.output_size_in_bytes + ma.argument_size_in_bytes)
        except Exception:  # noqa: BLE001
            mem = None
        w3[name] = dict(s=t, compile_s=tc, peak_bytes=mem, ratio=None)
        if name != "forward":
            g = np.array([float(out[1][k]) for k in sorted(out[1])])
            w3[name].update(grad=g.tolist(), ratio=t / w3["forward"]["s"], masked=int(np.sum(~np.asarray(out[3]))))
            if not np.all(np.isfinite(g)):
                failures.append(f"W3 {name}: non-finite gradient {g}")
    w3["ratio"] = w3["gradient"]["ratio"]
    for name in (k for k in ("gradient_reverse", "gradient_checkpoint") if k in w3):
        d = rel(np.asarray(w3[name]["grad"]), np.asarray(w3["gradient"]["grad"]))
        w3[name]["agreement"] = d
        if not d <= 1e-10:
            failures.append(f"W3: {name} and the auto-mode gradient differ, rel {d:.2e}")
    res["W3"] = w3
    print("W3: forward {:.3f}s; ".format(w3["forward"]["s"]) + ", ".join(
        f"{k} {w3[k]['s']:.3f}s ratio {w3[k]['ratio']:.2f}" for k in ("gradient", "gradient_reverse", "gradient_checkpoint")
        if k in w3),
        flush=True)

    # ---------------- W2 direct discretization
    res["W2"] = w2 = {}
    Bd = 4 if smoke else 64
    Nd = 20 if smoke else 1000
    # smoke: the tangential task only (the crane's differs by the model; its compile is the cost)
    for name, task in (() if smoke else (("crane", None),)) + (("cartpole", "noncollocated"),):
        exm = jaxctc.models.get(name)
        servo = exm.servo if task is None else exm.tasks[task]
        ts = jnp.asarray(np.arange(Nd + 1) * DT)
        tg0 = np.asarray(servo.params["target"])
        targets = tg0[None, :] * (1.0 + 0.02 * (np.arange(Bd)[:, None] % 5) / 4.0)

        def one_id(tg, servo=servo, exm=exm, ts=ts):
            sv = servo.replace(params={**servo.params, "target": tg})
            tr = jaxctc.inverse_dynamics(exm.model, sv, ts, exm.q0, exm.qd0, method=jaxctc.Discretization(align=False),
                                         throw=False)
            return tr.q[-1], tr.qd[-1], jnp.max(tr.status), jnp.mean(tr.stats["iterations"][1:])

        tgj = jnp.asarray(targets)
        t, tc, (qf, vf, st, its), _ = compiled_timing(jax.jit(jax.vmap(one_id)), tgj, reps=reps)
        entry = dict(jaxctc=dict(s=t, steps_per_s=Bd * Nd / t, compile_s=tc, newton_iters_per_step=float(np.mean(its)),
                                 status_max=int(np.max(st))))
        devs = jax.devices()
        if len(devs) > 1 and Bd % len(devs) == 0:
            # the same vmap with the batch split over the host devices (one per core), the
            # counterpart of CasADi's map(B, "thread", cores) (as the W1 "jaxctc_sharded" column).
            # shard_map, not jit with sharded inputs: each device then runs its own batched Newton
            # while-loops; a globally sharded while-loop synchronises its trip-count predicate
            # across the devices every iteration (measured slower than one device, NOTES.md).
            from jax.sharding import Mesh, PartitionSpec

            smap = getattr(jax, "shard_map", None)
            if smap is None:
                from jax.experimental.shard_map import shard_map as smap
            spec = PartitionSpec("batch")
            fsh = jax.jit(smap(jax.vmap(one_id), mesh=Mesh(np.array(devs), ("batch",)), in_specs=spec,
                               out_specs=spec, check_vma=False))
            tsh, _, (qsh, _, stsh, _), _ = compiled_timing(fsh, tgj, reps=reps)
            entry["jaxctc_sharded"] = dict(s=tsh, steps_per_s=Bd * Nd / tsh, devices=len(devs), status_max=int(np.max(stsh)))
            dsh = rel(np.asarray(qsh), np.asarray(qf))
            entry["agreement_sharded"] = dsh
            if not dsh <= 1e-10:
                failures.append(f"W2 {name}: sharded and single-device final q differ, rel {dsh:.2e}")
        if ca is not None:
            tcas, qc = be_rollout(exm, servo, targets, Nd, n_cores, reps)
            entry["casadi"] = dict(s=tcas, steps_per_s=Bd * Nd / tcas)
            d = rel(np.asarray(qf), qc)
            entry["agreement"] = d
            if not d <= 1e-8:
                failures.append(f"W2 {name}: jaxctc and CasADi final q differ, rel {d:.2e}")
        w2[name] = entry
        print(f"W2 {name}: jaxctc {entry['jaxctc']['steps_per_s']:.3g} steps/s, "
              f"{entry['jaxctc']['newton_iters_per_step']:.2f} it/step"
              + (f"; casadi {entry['casadi']['steps_per_s']:.3g}" if "casadi" in entry else ""), flush=True)

    res["W4"] = w4_mod.run(smoke, ca, n_cores, reps, failures)  # W4: tangential inverse dynamics at equal accuracy
    res["W5"] = w5_mod.run(smoke, reps, failures)  # W5: a 100 x 100 stability chart in one call
    # W6: the derivative-array controller and inverse dynamics
    res["W6"] = w6_mod.run(smoke, reps, failures, w1=dict(N=N, rows=w1["jaxctc"], finals=w1_finals))
    res["W7"] = w7_mod.run(smoke, reps, failures)  # W7: build time and start-up in fresh processes
    res["W8"] = w8_mod.run(smoke, reps, failures)  # W8: stable inversion on a 10 000-node grid

    res["failures"] = failures
    _write(res, args.out, smoke)
    if failures:
        print("BENCH FAILED:\n  " + "\n  ".join(failures), file=sys.stderr)
        return 1
    return 0


def _items(res) -> list:
    """The speed targets (issue 19), each with its figure from this run."""
    w1, Bs = res["W1"], res["settings"]["batches"]
    Bmax = Bs[-1]

    def ratio(k, B):
        a, c = w1.get(k, {}).get(B, {}).get("steps_per_s"), w1.get("casadi_fold", {}).get(B, {}).get("steps_per_s")
        return None if a is None or c is None else a / c

    rows = [("1", "reference column: CasADi fold (the rollout as generated C, threads)",
             "W1 table" if w1.get("casadi_fold") else "no CasADi in this run", "-", "-")]
    r1, rs = ratio("jaxctc", Bmax), ratio("jaxctc_sharded", Bmax)
    best = max((x for x in (r1, rs) if x is not None), default=None)
    rows.append(("2", f"W1 at B = {Bmax}, jaxctc / CasADi fold (1 device; sharded over the cores)",
                 f"{_fmt(r1)}; {_fmt(rs)}", "> 1 (aim 2)", "-" if best is None else ("yes" if best > 1 else "no")))
    r = ratio("jaxctc", 1)
    rows.append(("3", "W1 at B = 1, jaxctc / CasADi fold", _fmt(r), ">= 0.3", "-" if r is None else ("yes" if r >= 0.3 else "no")))
    w7 = res.get("W7")
    if w7:
        if "closed_loop_build_s" in w7:
            b = w7["closed_loop_build_s"]["best"]
            rows.append(("4", "one closed-loop configuration built (jaxctc.COMPILER_OPTIONS), s", f"{b:.2f}", "<= 2", "yes" if b <= 2 else "no"))
        g = res.get("W3", {}).get("gradient", {}).get("compile_s")
        if g is not None:
            rows.append(("4", "the tuning gradient built (W3), s", f"{g:.1f}", "<= 5", "yes" if g <= 5 else "no"))
        w = w7["second_process"]["warm"]["first_closed_loop_s"]
        rows.append(("4", "first closed_loop in a second process (persistent cache), s", f"{w:.2f}", "well under 1 (< 0.5)",
                     "yes" if w < 0.5 else "no"))
    w6 = res.get("W6", {})
    for name, rs6 in w6.get("closed_loop", {}).items():
        for B, r6 in rs6.items():
            rows.append(("5", f"DerivativeArrayCTC, {name}, B = {B}, trajectory-steps/s"
                         + ("" if r6.get("lagrange") is None else " (/ LagrangeCTC)"),
                         f"{r6['steps_per_s']:.3g}" + ("" if r6.get("lagrange") is None else f" ({r6['ratio_to_lagrange']:.3g})"),
                         "-", "-"))
    if "tuning" in w6:
        g = w6["tuning"]["gradient"]["ratio"]
        rows.append(("5", "DerivativeArrayCTC tuning gradient / forward", f"{g:.2f}", "<= 4", "yes" if g <= 4 else "no"))
    if "inverse" in w6:
        g = w6["inverse"]["gradient"]["ratio"]
        if g is not None:
            rows.append(("5", "DerivativeArray inverse dynamics gradient / forward", f"{g:.2f}", "<= 4", "yes" if g <= 4 else "no"))
    rows.append(("6", "GPU (B up to 1e6)", "no GPU lent to this project's runs", ">= 1e8 steps/s", "-"))
    L = ["", "## The speed targets (issue 19), figures of this run", "", "| item | what | measured | target | met |",
         "|---|---|---|---|---|"]
    return L + [f"| {a} | {b} | {c} | {d} | {e} |" for a, b, c, d, e in rows] + [""]


def _write(res, out, smoke):
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    os.makedirs(os.path.join(out, "results"), exist_ok=True)
    path = os.path.join(out, "results", f"{stamp}{'-smoke' if smoke else ''}.json")
    with open(path, "w") as fh:
        json.dump(res, fh, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    w1 = res["W1"]
    Bs = res["settings"]["batches"]
    L = [f"# Benchmark results ({'smoke' if smoke else 'full'} run, {stamp})", "",
         f"Machine: {res['machine']['processor'] or res['machine']['platform']}, {res['machine']['cpus']} CPUs; "
         f"jax {res['versions']['jax']}, numpy {res['versions']['numpy']}, casadi {res['versions']['casadi']}.  "
         f"Peak (np.dot 2000^2, float64): {res['peak_flops_np_dot'] / 1e9:.1f} GFlop/s."] + _items(res) + [
         "",
         f"## W1 closed-loop crane, LagrangeCTC + RK4 plant, dt = 1 ms, {res['settings']['steps']} steps (trajectory-steps/s)", "",
         "Reference: **CasADi fold** = the whole rollout generated as C (`step.fold(N)`: the time loop inside the "
         "compiled C, only the final state returned, as jaxctc's W1 function returns), gcc -O3 -march=native, "
         "`map(B, \"thread\", cores)`.  CasADi mapaccum = the step as generated C, the time loop in CasADi's "
         "virtual machine.", "",
         "| B | jaxctc (1 device) | jaxctc sharded (1 device per core) | CasADi fold (reference) | CasADi mapaccum | "
         "NumPy batched | jaxctc/fold | sharded/fold | jaxctc/mapaccum | sharded/NumPy | jaxctc compile s |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
    for B in Bs:
        j = w1["jaxctc"][B]["steps_per_s"]
        js = w1.get("jaxctc_sharded", {}).get(B, {}).get("steps_per_s")
        c = w1["casadi"].get(B, {}).get("steps_per_s")
        cf = w1.get("casadi_fold", {}).get(B, {}).get("steps_per_s")
        n = w1["numpy"][B]["steps_per_s"]
        L.append(f"| {B} | {_fmt(j)} | {_fmt(js)} | {_fmt(cf)} | {_fmt(c)} | {_fmt(n)} | "
                 f"**{_fmt(None if cf is None else j / cf)}** | **{_fmt(None if cf is None or js is None else js / cf)}** | "
                 f"{_fmt(None if c is None else j / c)} | {_fmt(None if js is None else js / n)} | "
                 f"{w1['jaxctc'][B]['compile_s']:.1f} |")
    fps = res["flops_per_step"]
    L += ["", f"Flops per step: XLA cost analysis of the jaxctc step {_fmt(fps['xla_jaxctc'])}; CasADi SX instructions "
          f"of the same step (no status check) {fps['casadi_instructions']} (the same SX step in both CasADi columns).  Fraction of the np.dot peak at the largest B "
          "(CasADi instruction count as the flop count): "
          + ", ".join(f"{k} {100 * v[Bs[-1]]:.2f}%" for k, v in res["flop_bound_fraction"].items() if Bs[-1] in v), ""]
    L += ["## Horizon (B = %s)" % ("4" if smoke else "1024"), "", "| steps | jaxctc steps/s | jaxctc compile s | CasADi steps/s |", "|---|---|---|---|"]
    for Nh, v in res["horizon"]["jaxctc"].items():
        L.append(f"| {Nh} | {_fmt(v['steps_per_s'])} | {v['compile_s']:.1f} | {_fmt(res['horizon']['casadi'].get(Nh, {}).get('steps_per_s'))} |")
    w3 = res["W3"]
    L += ["", "## W3 gradient of the tuning loss (jaxctc.tuning_objective) w.r.t. (log k_alpha, log k_beta)", "",
          f"B = {w3.get('batch', '?')} tasks, {w3.get('steps', '?')} steps; forward (the masked batch-mean loss) "
          f"{w3['forward']['s']:.3f} s, memory {_fmt(w3['forward']['peak_bytes'])} B (XLA memory_analysis, "
          f"args + outputs + temps), compile {w3['forward']['compile_s']:.1f} s.", "",
          "| gradient | s | gradient / forward | memory B | compile s | agreement with auto |", "|---|---|---|---|---|---|"]
    labels = dict(gradient=f"`tune` default (gradient=\"auto\" -> {w3.get('mode_auto')} mode)",
                  gradient_reverse="reverse mode (jax.value_and_grad)",
                  gradient_checkpoint="reverse mode, LoopOptions(remat=True)")
    for name, lab in labels.items():
        if name not in w3:
            continue
        g = w3[name]
        L.append(f"| {lab} | {g['s']:.3f} | **{g['ratio']:.2f}** | {_fmt(g['peak_bytes'])} | {g['compile_s']:.1f} | "
                 f"{_fmt(g.get('agreement', 0.0), 2) if name != 'gradient' else '-'} |")
    L.append("")
    L += [
          "## W2 direct discretization (backward Euler + Newton per step)", "",
          "| model | jaxctc steps/s (1 device) | jaxctc sharded steps/s | Newton it/step | CasADi rootfinder steps/s (map thread) | "
          "jaxctc/CasADi | sharded/CasADi | agreement | compile s |", "|---|---|---|---|---|---|---|---|---|"]
    for name, e in res["W2"].items():
        j = e["jaxctc"]["steps_per_s"]
        js = e.get("jaxctc_sharded", {}).get("steps_per_s")
        c = e.get("casadi", {}).get("steps_per_s")
        L.append(f"| {name} | {_fmt(j)} | {_fmt(js)} | {e['jaxctc']['newton_iters_per_step']:.2f} | {_fmt(c)} | "
                 f"{_fmt(None if c is None else j / c)} | {_fmt(None if c is None or js is None else js / c)} | "
                 f"{_fmt(e.get('agreement'))} | {e['jaxctc']['compile_s']:.1f} |")
    if "W4" in res:
        L += w4_mod.markdown(res["W4"])
    if "W5" in res:
        L += w5_mod.markdown(res["W5"])
    if "W6" in res:
        L += w6_mod.markdown(res["W6"])
    if "W7" in res:
        L += w7_mod.markdown(res["W7"], res.get("W3"))
    if "W8" in res:
        L += w8_mod.markdown(res["W8"])
    L += ["", "Agreement of final states (max relative difference), W1: "
          + ", ".join(f"{k} {v:.1e}" for k, v in w1.get("agreement", {}).items()), "",
          f"JSON: `{os.path.relpath(path, out)}`.  Failures: {res['failures'] or 'none'}.", ""]
    md = os.path.join(out, "RESULTS.md" if not smoke else "RESULTS-smoke.md")
    with open(md, "w") as fh:
        fh.write("\n".join(L))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        for k in ("jaxctc", "jaxctc_sharded", "casadi_fold", "casadi", "numpy"):
            if w1.get(k):
                xs = sorted(w1[k])
                ax.loglog(xs, [w1[k][b]["steps_per_s"] for b in xs], "o-", label=k)
        ax.set_xlabel("batch size B")
        ax.set_ylabel("trajectory-steps / s")
        ax.set_title("W1 closed-loop crane, RK4, dt = 1 ms")
        ax.legend()
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(os.path.join(out, "throughput.png" if not smoke else "throughput-smoke.png"), dpi=100)
        plt.close(fig)
    except Exception as e:  # noqa: BLE001
        print("plot failed:", e)
    print(f"wrote {path} and {md}")
