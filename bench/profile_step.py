"""Where the time of one W1 closed-loop step goes: `python -m bench.profile_step [B] [--top K]`.

Runs the W1 rollout (jit(vmap(closed_loop)), LagrangeCTC + RK4 crane, 50 steps) once under
`jax.profiler.trace`, takes the duration of every XLA CPU thunk (fusion, dot, copy, ...) that runs
inside the time loop, and attributes it to the jaxctc source line of the thunk's root instruction (the
stack frames XLA keeps in the optimised HLO).  Prints ns per batch member and step, by line and by
thunk.  Uses the same XLA flags as `python -m bench` (set them in XLA_FLAGS before running to
compare others).  This is how the profiles in bench/NOTES.md were taken.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_experimental_ynn_fusion_type= --xla_cpu_use_fusion_emitters=false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from .workloads import W1_UNROLL, batch_states, crane, jax_w1  # noqa: E402

STEPS = 50


def _section(lines, name):
    out = {}
    for line in lines[lines.index(name) + 1:]:
        if not line.strip():
            break
        k, v = line.split(" ", 1)
        out[int(k)] = v
    return out


def _frames(hlo: str):
    """stack_frame_id -> [(file, function, line), ...] outermost first, from the HLO text."""
    lines = hlo.split("\n")
    files = {k: v.strip('"').split("/")[-1] for k, v in _section(lines, "FileNames").items()}
    funcs = {k: v.strip('"') for k, v in _section(lines, "FunctionNames").items()}
    locs, frames = {}, {}
    for k, v in _section(lines, "FileLocations").items():
        d = dict(x.split("=") for x in v.strip("{}").split())
        locs[k] = (files[int(d["file_name_id"])], funcs[int(d["function_name_id"])], d["line"])
    for k, v in _section(lines, "StackFrames").items():
        d = dict(x.split("=") for x in v.strip("{}").split())
        frames[k] = (int(d["file_location_id"]), int(d["parent_frame_id"]))

    def stack(fid):
        out = []
        while fid in frames:
            loc, parent = frames[fid]
            out.append(locs[loc])
            if parent == fid:
                break
            fid = parent
        return out[::-1]

    return stack


def main(argv=None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    top = 25
    if "--top" in args:
        i = args.index("--top")
        top = int(args[i + 1])
        del args[i : i + 2]
    B = int(args[0]) if args else 2048
    jax.config.update("jax_enable_x64", True)
    ex = crane()
    q0, qd0 = (jnp.asarray(a) for a in batch_states(ex, B))
    comp = jax_w1(ex, STEPS).lower(q0, qd0).compile()
    hlo = comp.as_text()
    jax.block_until_ready(comp(q0, qd0))
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            jax.block_until_ready(comp(q0, qd0))
        events = json.load(gzip.open(glob.glob(f"{d}/**/*.trace.json.gz", recursive=True)[0]))["traceEvents"]
    total, count = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X":
            total[e["name"]] += e.get("dur", 0.0)
            count[e["name"]] += 1
    # thunks inside the time loop run at least once per loop iteration (W1_UNROLL steps each; the
    # RK4 stage loop's more often); the others once or a few times per call.  us -> ns per member-step
    # (only the HLO's own instructions, not the containers that hold others: the executor, loops, calls)
    def leaf(name):
        return (not name.startswith(("while", "conditional", "call"))
                and re.search(r"^\s*%" + re.escape(name) + r" = ", hlo, re.M) is not None)

    per = {k: v * 1e3 / STEPS / B for k, v in total.items() if count[k] >= STEPS // W1_UNROLL and leaf(k)}
    stack = _frames(hlo)
    by_line = collections.Counter()
    for name, ns in per.items():
        m = re.search(r"^\s*%" + re.escape(name) + r" = .*?stack_frame_id=(\d+)", hlo, re.M)
        frames = [f for f in stack(int(m.group(1)))] if m else []
        frames = [f for f in frames if not f[0].startswith(("workloads.py", "profile_step.py"))]
        by_line[f"{frames[-1][0]}:{frames[-1][2]} ({frames[-1][1]})" if frames else "(no source)"] += ns
    print(f"W1 step, B = {B}: {len(per)} thunks in the time loop, {sum(per.values()):.0f} ns per member-step "
          f"(under the profiler); XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
    print("\nby source line of the root instruction:")
    for k, v in by_line.most_common(top):
        print(f"  {v:7.1f} ns  {k}")
    print("\nby thunk:")
    for k, v in sorted(per.items(), key=lambda kv: -kv[1])[:top]:
        m = re.search(r"^\s*%" + re.escape(k) + r" = (\S+)", hlo, re.M)
        print(f"  {v:7.1f} ns  {k}  {m.group(1) if m else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
