"""W1 / W3 of two versions of jaxctc in the same minutes: OLD = a git revision (checked out in a
temporary worktree), NEW = this working tree.  For a change that should not move the speed (a
refactor): the ratios NEW/OLD per interleaved round, and the agreement of the results.

    python -m bench.compare_versions --old a11f217 --rounds 4 --out /tmp/cmp
    python -m bench.compare_versions --old a11f217 --rounds 4 --out /tmp/cmp --report   # table only

Each worker is a fresh subprocess with PYTHONPATH=<tree>, cwd=<tree>, XLA_FLAGS taken from OLD's
bench/_flags.py (checked equal to NEW's).  The worker branches on hasattr(jaxctc, "LoopOptions").
Results (JSON + final states / gradients as .npz) go to --out.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

NEW = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OLD = None  # set from --old (a worktree of that revision)
PY = sys.executable
OUT = os.path.join(os.getcwd(), "compare-versions-out")
DT = 1e-3


# ------------------------------------------------------------------------------------------------ worker

def _src_hash(tree):
    import hashlib

    h = hashlib.sha256()
    for root, dirs, files in os.walk(os.path.join(tree, "jaxctc")):
        dirs.sort()
        for f in sorted(files):
            if f.endswith(".py"):
                p = os.path.join(root, f)
                h.update(p.encode())
                with open(p, "rb") as fh:
                    h.update(fh.read())
    return h.hexdigest()[:16]


def worker(tag, tree, Bs, Bg, N, reps, what):
    import jax

    jax.config.update("jax_enable_x64", True)  # NEW needs it before anything; OLD did it on import
    import numpy as np
    import jax.numpy as jnp

    import jaxctc
    import jaxctc.models

    assert os.path.dirname(os.path.dirname(os.path.abspath(jaxctc.__file__))) == tree, jaxctc.__file__
    new = hasattr(jaxctc, "LoopOptions")
    copts = dict(jaxctc.COMPILER_OPTIONS)
    res = dict(tag=tag, tree=tree, jaxctc_file=jaxctc.__file__, api="NEW" if new else "OLD",
               src_hash_start=_src_hash(tree), xla_flags=os.environ.get("XLA_FLAGS", ""),
               compiler_options=copts, devices=[str(d) for d in jax.devices()], jax=jax.__version__,
               x64=bool(jax.config.jax_enable_x64), loadavg_start=os.getloadavg())
    print(f"[{tag}] jaxctc from {jaxctc.__file__} ({res['api']} API), devices {len(jax.devices())}, "
          f"XLA_FLAGS={res['xla_flags']!r}", flush=True)

    def timed(comp, *args):
        jax.block_until_ready(comp(*args))  # warm-up call (not timed)
        best, best_cpu, out = float("inf"), float("inf"), None
        for _ in range(reps):
            t0, c0 = time.perf_counter(), time.process_time()
            out = jax.block_until_ready(comp(*args))
            best = min(best, time.perf_counter() - t0)
            best_cpu = min(best_cpu, time.process_time() - c0)
        return best, best_cpu, out

    def build(f, *args):
        t0 = time.perf_counter()
        lo = f.lower(*args)
        t1 = time.perf_counter()
        comp = lo.compile()
        t2 = time.perf_counter()
        return comp, t1 - t0, t2 - t1

    ex = jaxctc.models.get("crane")
    arrays = {}

    def batch_states(B):  # bench/common.py == bench/workloads.py
        q0 = np.tile(np.asarray(ex.q0, np.float64), (B, 1))
        q0[:, 0] += 1e-3 * ((np.arange(B) % 17) - 8.0)
        return q0, np.zeros_like(q0)

    # ---------------- W1 (bench/run.py jax_w1 (OLD) == bench/workloads.py jax_w1 (NEW))
    if "w1" in what:
        ctl = jaxctc.LagrangeCTC(ex.model, ex.servo)
        plant = jaxctc.Plant(ex.model)
        ts = jnp.asarray(np.arange(N + 1) * DT)

        if new:
            opts = jaxctc.LoopOptions(unroll=2, save="final")

            def roll(q0, qd0):
                r = jaxctc.closed_loop(plant, ctl, q0, qd0, ts, options=opts, throw=False)
                return r.q[-1], r.qd[-1], r.status[0]
        else:
            def roll(q0, qd0):
                r = jaxctc.closed_loop(plant, ctl, q0, qd0, ts, unroll=2, throw=False, save="final")
                return r.q[-1], r.qd[-1], r.status[0]

        f = jax.jit(jax.vmap(roll), compiler_options=copts)
        w1 = {}
        for B in Bs:
            q0, qd0 = (jnp.asarray(a) for a in batch_states(B))
            comp, tl, tc = build(f, q0, qd0)
            t, tcpu, (qf, qdf, st) = timed(comp, q0, qd0)
            w1[B] = dict(s=t, cpu_s=tcpu, steps_per_s=B * N / t, lower_s=tl, compile_s=tc, build_s=tl + tc,
                         status_max=int(np.max(np.asarray(st))), loadavg=os.getloadavg()[0])
            arrays[f"w1_{B}"] = np.hstack([np.asarray(qf), np.asarray(qdf)])
            print(f"[{tag}] W1 B={B:5d}: {B * N / t:.4g} steps/s ({t * 1e3:.1f} ms, cpu {tcpu * 1e3:.1f} ms), "
                  f"lower {tl:.2f} s + compile {tc:.2f} s, status max {w1[B]['status_max']}, "
                  f"load {w1[B]['loadavg']:.2f}", flush=True)
        res["W1"] = w1

    # ---------------- W3 (bench/run.py W3 section: forward = batch_loss, gradient = vg_auto)
    if "w3" in what:
        mis = ex.model.replace(params={**ex.model.params, "m_payload": jnp.asarray(4.4)})
        tsg = jnp.asarray(np.arange(N) * DT)
        q0, qd0 = batch_states(Bg)
        ctl = jaxctc.LagrangeCTC(ex.model, ex.servo, k_alpha=20.0, k_beta=100.0)
        tasks = jaxctc.TaskSet(jnp.asarray(q0), jnp.asarray(qd0))
        params = ("controller.k_alpha", "controller.k_beta")
        if new:
            _, theta0, vg, batch_loss, data = jaxctc.tuning_objective(
                jaxctc.Plant(mis), ctl, tasks, tsg, params_to_tune=params, options=jaxctc.LoopOptions(remat=False))
            from jaxctc._batch.tune import gradient_mode
            mode = gradient_mode("auto", theta0, False)
        else:
            from jaxctc._tune import gradient_mode, tuning_objective
            _, theta0, vg, batch_loss, data = tuning_objective(
                jaxctc.Plant(mis), ctl, tasks, tsg, params_to_tune=params, checkpoint=False)
            mode = gradient_mode("auto", theta0, False)
        w3 = dict(batch=Bg, steps=N, mode_auto=mode)
        for name, fn in (("forward", batch_loss), ("gradient", vg)):
            comp, tl, tc = build(jax.jit(fn, compiler_options=copts), theta0, data)
            t, tcpu, out = timed(comp, theta0, data)
            w3[name] = dict(s=t, cpu_s=tcpu, lower_s=tl, compile_s=tc, build_s=tl + tc, loss=float(out[0]),
                            masked=int(np.sum(~np.asarray(out[-1]))), loadavg=os.getloadavg()[0])
            if name == "gradient":
                keys = sorted(out[1])
                g = np.array([float(out[1][k]) for k in keys])
                w3[name].update(grad=g.tolist(), grad_keys=keys)
                arrays["w3_grad"] = g
                arrays["w3_per_task"] = np.asarray(out[2])
            else:
                arrays["w3_fwd_per_task"] = np.asarray(out[1])
            print(f"[{tag}] W3 {name}: {t:.3f} s (cpu {tcpu:.3f} s), lower {tl:.2f} s + compile {tc:.2f} s, "
                  f"loss {float(out[0]):.17g}, masked {w3[name]['masked']}, load {w3[name]['loadavg']:.2f}"
                  + (f", grad {g.tolist()}" if name == "gradient" else ""), flush=True)
        res["W3"] = w3

    res["src_hash_end"] = _src_hash(tree)
    res["loadavg_end"] = os.getloadavg()
    os.makedirs(OUT, exist_ok=True)
    np.savez(os.path.join(OUT, f"{tag}.npz"), **arrays)
    with open(os.path.join(OUT, f"{tag}.json"), "w") as fh:
        json.dump(res, fh, indent=1)


# ------------------------------------------------------------------------------------------------ driver

def bench_flags(tree):
    """XLA_FLAGS as bench/__main__.py sets them (set_xla_flags of that tree's bench/_flags.py)."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = tree
    code = "import os; from bench._flags import set_xla_flags; set_xla_flags(); print(os.environ['XLA_FLAGS'])"
    return subprocess.run([PY, "-c", code], cwd=tree, env=env, check=True, capture_output=True,
                          text=True).stdout.strip()


def rel(a, b):
    import numpy as np

    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


def driver(args):
    import numpy as np

    os.makedirs(OUT, exist_ok=True)
    flags_old, flags_new = bench_flags(OLD), bench_flags(NEW)
    print(f"XLA_FLAGS OLD: {flags_old!r}\nXLA_FLAGS NEW: {flags_new!r} ({'same' if flags_old == flags_new else 'DIFFERENT: OLD used'})",
          flush=True)
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env["XLA_FLAGS"] = flags_old
    order = []
    for r in range(args.rounds):
        order += [(f"OLD{r}", OLD), (f"NEW{r}", NEW)]
    t_all = time.perf_counter()
    for tag, tree in order:
        e = dict(env, PYTHONPATH=tree)
        cmd = [PY, os.path.abspath(__file__), "--worker", tag, tree, "--old-tree", OLD, "--bs", args.bs, "--bg", str(args.bg),
               "--n", str(args.n), "--reps", str(args.reps), "--what", args.what, "--out", OUT]
        t0 = time.perf_counter()
        subprocess.run(cmd, cwd=tree, env=e, check=True)
        print(f"  ({tag}: {time.perf_counter() - t0:.0f} s wall)", flush=True)
    print(f"all workers: {time.perf_counter() - t_all:.0f} s", flush=True)
    report(order)


def report(order):
    import numpy as np

    R = {tag: json.load(open(os.path.join(OUT, f"{tag}.json"))) for tag, _ in order}
    A = {tag: dict(np.load(os.path.join(OUT, f"{tag}.npz"))) for tag, _ in order}
    olds = [t for t, tr in order if tr == OLD]
    news = [t for t, tr in order if tr == NEW]
    lines = ["| quantity | OLD (best) | NEW (best) | NEW/OLD (best) | NEW/OLD per round (paired) | OLD per round | NEW per round |",
             "|---|---|---|---|---|---|---|"]

    def row(name, get, better="low", fmt="{:.4g}"):
        o = [get(R[t]) for t in olds]
        n = [get(R[t]) for t in news]
        bo, bn = (min(o), min(n)) if better == "low" else (max(o), max(n))
        pr = ", ".join(f"{b / a:.2f}" for a, b in zip(o, n))
        lines.append(f"| {name} | {fmt.format(bo)} | {fmt.format(bn)} | {bn / bo:.3f} | {pr} | "
                     f"{', '.join(fmt.format(x) for x in o)} | {', '.join(fmt.format(x) for x in n)} |")

    r0 = R[olds[0]]
    if "W1" in r0:
        for B in r0["W1"]:
            row(f"W1 B={B} steps/s (wall)", lambda r, B=B: r["W1"][B]["steps_per_s"], "high")
            row(f"W1 B={B} call ms (cpu time)", lambda r, B=B: 1e3 * r["W1"][B]["cpu_s"])
            row(f"W1 B={B} lower s", lambda r, B=B: r["W1"][B]["lower_s"], fmt="{:.2f}")
            row(f"W1 B={B} compile s", lambda r, B=B: r["W1"][B]["compile_s"], fmt="{:.2f}")
    if "W3" in r0:
        for name in ("forward", "gradient"):
            row(f"W3 {name} s (wall)", lambda r, n=name: r["W3"][n]["s"], fmt="{:.3f}")
            row(f"W3 {name} s (cpu time)", lambda r, n=name: r["W3"][n]["cpu_s"], fmt="{:.3f}")
            row(f"W3 {name} lower s", lambda r, n=name: r["W3"][n]["lower_s"], fmt="{:.2f}")
            row(f"W3 {name} compile s", lambda r, n=name: r["W3"][n]["compile_s"], fmt="{:.2f}")
        row("W3 gradient / forward (wall)", lambda r: r["W3"]["gradient"]["s"] / r["W3"]["forward"]["s"], fmt="{:.2f}")
    print("\n".join(lines))

    print("\nagreement (max |a-b| / max |b|):")
    ref = A[olds[0]]
    for tag in olds[1:] + news:
        for k in sorted(ref):
            print(f"  {tag} vs {olds[0]} {k}: {rel(A[tag][k], ref[k]):.2e}")
    for t in olds + news:
        r = R[t]
        print(f"  {t}: api {r['api']}, {r['jaxctc_file']}, src hash {r['src_hash_start']} -> {r['src_hash_end']}, "
              f"load start {r['loadavg_start'][0]:.2f} end {r['loadavg_end'][0]:.2f}"
              + (f", W1 status max {[v['status_max'] for v in r['W1'].values()]}" if "W1" in r else "")
              + (f", W3 mode {r['W3']['mode_auto']}, masked {r['W3']['gradient']['masked']}, "
                 f"loss {r['W3']['gradient']['loss']!r}, grad {r['W3']['gradient']['grad']}" if "W3" in r else ""))


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--worker", nargs=2, metavar=("TAG", "TREE"))
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--bs", default="1,64,1024")
    ap.add_argument("--bg", type=int, default=256)
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--what", default="w1,w3")
    ap.add_argument("--report", action="store_true", help="only redo the table from out/")
    ap.add_argument("--out", default=None, help="results folder (default ./compare-versions-out)")
    ap.add_argument("--old", default="a11f217", help="git revision of the OLD version")
    ap.add_argument("--old-tree", default=None, help="(worker use) the OLD checkout")
    a = ap.parse_args()
    if a.out:
        OUT = os.path.abspath(a.out)
    OLD = a.old_tree
    if OLD is None and not a.worker and not a.report:
        import tempfile

        OLD = os.path.join(tempfile.mkdtemp(prefix="jaxctc-old-"), "tree")
        subprocess.run(["git", "-C", NEW, "worktree", "add", "-q", "--detach", OLD, a.old], check=True)
    if a.worker:
        worker(a.worker[0], a.worker[1], [int(b) for b in a.bs.split(",")], a.bg, a.n, a.reps, a.what.split(","))
    elif a.report:
        report([(f"{p}{r}", OLD if p == "OLD" else NEW) for r in range(a.rounds) for p in ("OLD", "NEW")])
    else:
        driver(a)
