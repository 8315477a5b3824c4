"""W7: build time and start-up (issue 19, item 4), each measured in fresh Python processes.

- **closed-loop configuration**: the `bench.host_speed` program (crane, `LagrangeCTC`, vmapped
  over 64 starts, 100 samples) traced, lowered and compiled at XLA's default level in a new
  process, with jaxctc's XLA options (`jaxctc.COMPILER_OPTIONS`, as its entry points compile;
  target <= 2 s) and with XLA's defaults (a plain `jax.jit`);
- **second process**: the first eager `closed_loop` of a script (crane, `LagrangeCTC`, 101
  samples: the eager checks, the controller's `init`, the loop's program) in two processes in a
  row with JAX's persistent compilation cache on (a fresh folder, every program stored:
  ``jax_persistent_cache_min_compile_time_secs = 0``): the second process reads the first one's
  executables (target: well under a second, read as < 0.5 s).  Then the same script in a third
  process with the cache off (``jax_enable_compilation_cache = False``), which compiles
  everything again: the second process without the cache.  The import of jax and jaxctc is
  timed apart.

The tuning gradient's build time (target <= 5 s) is W3's compile column in the same run.

Standalone: ``python -m bench.startup [--smoke]``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

from ._report import standalone

# argv[1]: the persistent cache's folder, or "" for no persistent cache
_FIRST_RUN = r"""
import json, sys, time
t0 = time.perf_counter()
import jax
jax.config.update("jax_enable_x64", True)
if sys.argv[1]:
    jax.config.update("jax_compilation_cache_dir", sys.argv[1])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
else:
    jax.config.update("jax_enable_compilation_cache", False)
import jax.numpy as jnp
import jaxctc
from jaxctc import models
t1 = time.perf_counter()
c = models.get("crane")
ctrl = jaxctc.LagrangeCTC(c.model, c.servo)
r = jaxctc.closed_loop(c.model, ctrl, c.q0, c.qd0, jnp.linspace(0.0, 1.0, 101))
jax.block_until_ready(r)
t2 = time.perf_counter()
print(json.dumps(dict(import_s=t1 - t0, first_closed_loop_s=t2 - t1, status_max=int(jnp.max(r.status)))))
"""


def _python(args: list) -> str:
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)  # a user's process: XLA's defaults and jaxctc's own options
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # the script sets (or turns off) the cache itself
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable] + args, capture_output=True, text=True, env=env, timeout=600, cwd=root)
    if out.returncode:
        raise RuntimeError(f"{args[:2]} failed:\n{out.stderr[-2000:]}")
    return out.stdout


def _first_run(cache_dir: str) -> dict:
    """One process of the first-`closed_loop` script; cache_dir "" for no persistent cache."""
    return json.loads(_python(["-c", _FIRST_RUN, cache_dir]).strip().splitlines()[-1])


def run(smoke: bool, reps: int, failures: list) -> dict:
    res: dict = {}
    # smoke (a check that the code runs): the three processes only; the build figures are the full run's
    for key, extra in () if smoke else (("closed_loop_build_s", ["--jaxctc-options"]), ("closed_loop_build_jax_jit_s", [])):
        builds = []
        for _ in range(2):
            line = _python(["-m", "bench.host_speed"] + extra).strip().splitlines()[-1]
            builds.append(float(line.split("host speed: ")[1].split(" s")[0]))
        res[key] = dict(runs=builds, best=min(builds), target=2.0)
    with tempfile.TemporaryDirectory(prefix="jaxctc-bench-cache-") as folder:
        on = [_first_run(folder) for _ in range(2)]  # one fresh cache: filled, then read
    off = _first_run("")  # after the pair, so that the OS's file caches are as warm as for the second
    res["second_process"] = dict(cold=on[0], warm=on[1], target_s=0.5)
    res["second_process_without_cache"] = off
    for r in on + [off]:
        if r["status_max"] != 0:
            failures.append(f"W7: the closed loop's status is {r['status_max']}")
    built = {k: res.get(k, {}).get("best") for k in ("closed_loop_build_s", "closed_loop_build_jax_jit_s")}
    built = {k: "-" if v is None else format(v, ".2f") for k, v in built.items()}
    print(f"W7: closed-loop configuration built in {built['closed_loop_build_s']} s "
          f"({built['closed_loop_build_jax_jit_s']} s under a plain jax.jit); first closed_loop "
          f"{on[0]['first_closed_loop_s']:.2f} s cold, {on[1]['first_closed_loop_s']:.2f} s in a second "
          f"process with the persistent cache, {off['first_closed_loop_s']:.2f} s without it", flush=True)
    return res


def markdown(w7: dict, w3: dict | None = None) -> list:
    b, sp = w7.get("closed_loop_build_s"), w7["second_process"]
    L = ["", "## W7 build time and start-up (fresh processes, XLA's default level)", "",
         "| what | s | target | met |", "|---|---|---|---|"]
    if b:
        L.append(f"| one closed-loop configuration, `jaxctc.COMPILER_OPTIONS` (`python -m bench.host_speed --jaxctc-options`: trace + "
                 f"lower + compile; best of {len(b['runs'])}) | {b['best']:.2f} | <= 2 | {'yes' if b['best'] <= 2.0 else 'no'} |")
    bj = w7.get("closed_loop_build_jax_jit_s")
    if bj:
        L.append(f"| the same under a plain `jax.jit` (XLA's default emitters; `python -m bench.host_speed`) | "
                 f"{bj['best']:.2f} | - | - |")
    if w3 is not None and "gradient" in w3:
        g = w3["gradient"]["compile_s"]
        L.append(f"| the tuning gradient (W3's `tune` default, compile column) | {g:.1f} | <= 5 | {'yes' if g <= 5 else 'no'} |")
    cold, warm = sp["cold"]["first_closed_loop_s"], sp["warm"]["first_closed_loop_s"]
    L.append(f"| first eager `closed_loop`, empty persistent cache | {cold:.2f} | - | - |")
    L.append(f"| the same in a second process (the first one's persistent cache) | {warm:.2f} | well under 1 (< 0.5) | "
             f"{'yes' if warm < 0.5 else 'no'} |")
    off = w7.get("second_process_without_cache")
    if off:
        L.append(f"| the same in a second process without the persistent cache (everything compiled again) | "
                 f"{off['first_closed_loop_s']:.2f} | - | - |")
    imports = [sp["cold"]["import_s"], sp["warm"]["import_s"]] + ([off["import_s"]] if off else [])
    L += ["", f"Import of jax and jaxctc in those processes: {' / '.join(f'{t:.2f}' for t in imports)} s "
          "(not counted above).", ""]
    return L


def main(argv=None) -> int:
    return standalone("W7", run, markdown, argv)


if __name__ == "__main__":
    sys.exit(main())
