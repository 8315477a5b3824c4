"""`python -m bench.host_speed`: how fast this host builds programs right now (seconds, lower is
faster): one closed-loop configuration traced, lowered and compiled by XLA at its default level
(the crane of the source text, `LagrangeCTC` with k_alpha = 10, k_beta = 25, vmapped over 64
initial states, 100 samples, a user's `jax.jit`).

The figures of the test suite and the demo in README.md and bench/NOTES.md come with this
number run on a fixed older version of jaxctc, so that it measures the host and not the change
being measured: ``python -m bench.host_speed --reference`` takes jaxctc's source at `REFERENCE`
from git into a temporary folder and builds there, in a child process that imports it (the line
names the folder it imported).  2.6-3.0 s on a quiet host, 3.5-4.5 s on a slow one.  (Run from
the repository's root with that code only on PYTHONPATH, `python -m` puts the root, and so the
working tree's jaxctc, first on the import path: bench/NOTES.md, "How to measure".)  Nothing is
run, only built.

``python -m bench.host_speed --jaxctc-options`` builds the same program with jaxctc's XLA options
(``jax.jit(..., compiler_options=jaxctc.COMPILER_OPTIONS)``, as jaxctc's own entry points
compile) instead: the figure of W7 (bench/startup.py).
"""

import io
import os
import subprocess
import sys
import tarfile
import tempfile
import time

import jax
import jax.numpy as jnp

#: the fixed version of jaxctc that `--reference` builds with
REFERENCE = "125ef04"


def _reference(args: list) -> float:
    """The build with jaxctc's source at REFERENCE, in a child process that imports it."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    git = subprocess.run(["git", "-C", root, "archive", REFERENCE, "jaxctc"], capture_output=True)
    if git.returncode:
        sys.exit(f"--reference needs the repository's history (git archive {REFERENCE} jaxctc): "
                 f"{git.stderr.decode().strip()}")
    with tempfile.TemporaryDirectory(prefix="jaxctc-reference-") as tmp:
        with tarfile.open(fileobj=io.BytesIO(git.stdout)) as tar:
            tar.extractall(tmp)
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([tmp] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
        # run as a script from the temporary folder: the import path starts with bench/ and then
        # the extracted source, never with the repository's root
        out = subprocess.run([sys.executable, os.path.abspath(__file__)] + args, cwd=tmp, env=env,
                             capture_output=True, text=True)
        if out.returncode or f"from {tmp}" not in out.stdout:
            sys.exit(f"the reference build failed:\n{out.stdout[-2000:]}{out.stderr[-2000:]}")
    line = out.stdout.strip().splitlines()[-1]
    print(line.replace(f"from {tmp}", f"at {REFERENCE}"))
    return float(line.split("host speed: ")[1].split(" s")[0])


def main(argv=None) -> float:
    args = sys.argv[1:] if argv is None else list(argv)
    if "--reference" in args:
        return _reference([a for a in args if a != "--reference"])
    with_options = "--jaxctc-options" in args
    jax.config.update("jax_enable_x64", True)
    import jaxctc
    from jaxctc import models

    c = models.get("crane")
    ctrl = jaxctc.LagrangeCTC(c.model, c.servo, k_alpha=10.0, k_beta=25.0)
    q0 = jnp.tile(c.q0, (64, 1))
    ts = jnp.linspace(0.0, 1.0, 100)
    kw = dict(compiler_options=jaxctc.COMPILER_OPTIONS) if with_options else {}
    f = jax.jit(jax.vmap(lambda q: jaxctc.closed_loop(c.model, ctrl, q, c.qd0, ts, throw=False).servo_error), **kw)
    t0 = time.perf_counter()
    f.lower(q0).compile()
    dt = time.perf_counter() - t0
    how = " with jaxctc.COMPILER_OPTIONS" if with_options else ""
    where = os.path.dirname(os.path.dirname(os.path.abspath(jaxctc.__file__)))
    print(f"host speed: {dt:.2f} s to build one closed-loop configuration{how} (jaxctc {jaxctc.__version__} from {where})")
    return dt


if __name__ == "__main__":
    main()
