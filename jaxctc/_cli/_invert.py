"""`jaxctc invert`: the open-loop inputs of one task of a model, by the method its structure calls
for: `inverse_dynamics`'s automatic rule, and for a non-minimum-phase task the stable (non-causal)
inversion (docs/theory.md, sections 4 and "Stable inversion")."""

from __future__ import annotations

import math
import os
import sys
import time
import warnings

from ._common import EXIT_ERROR, UsageError, _nonneg_float, _positive_float
from ._user_model import MODEL_HELP, load_model

__all__ = ["invert_args", "invert_run"]


def invert_args(p) -> None:
    p.add_argument("--model", required=True, help=MODEL_HELP)
    p.add_argument("--task", default=None, help="task form of the model (default: its default task)")
    p.add_argument("--method", default="auto", choices=("auto", "stable_inversion"),
                   help="auto (default): inverse_dynamics' rule on task_structure at the start, and "
                        "jaxctc.stable_inversion where the task is non-minimum phase; stable_inversion: always")
    p.add_argument("--dt", type=_positive_float, default=0.01, help="grid step in s (default 0.01)")
    p.add_argument("--horizon", type=_positive_float, default=None, help="task horizon in s (default: the model's t_final)")
    p.add_argument("--preview", type=_nonneg_float, default=None,
                   help="stable inversion: seconds before and after the task (default: 1.5 ln(1000) / Re(lambda) for "
                        "the slowest unstable zero-dynamics eigenvalue lambda, at least 0.5 s)")
    p.add_argument("--out", default=os.path.join("jaxctc-out", "invert"), help="output folder (default jaxctc-out/invert)")


def _default_preview(structure) -> float:
    bad = structure.unstable_eigenvalues
    if bad is None or not bad.size:
        return 0.0
    return max(0.5, 1.5 * math.log(1e3) / float(min(bad.real)))


def invert_run(args) -> int:
    """Inputs on the grid (stable inversion: on the grid extended by the preview): the summary, then
    inputs.png and trajectory.npz in OUT; exit 1 when a sample failed."""
    import numpy as np

    ex = load_model(args.model)
    if args.task is not None and args.task not in ex.tasks:
        raise UsageError(f"model {ex.name!r} has no task {args.task!r}; tasks: {', '.join(ex.tasks)}")
    from ._batch import _writable_dir

    out = _writable_dir(args.out)
    import jax.numpy as jnp

    import jaxctc
    from .. import plot

    servo = ex.servo if args.task is None else ex.tasks[args.task]
    horizon = ex.t_final if args.horizon is None else args.horizon
    ts = jnp.arange(int(round(horizon / args.dt)) + 1, dtype=jnp.float64) * args.dt
    structure = jaxctc.task_structure(ex.model, servo, ex.q0, ex.qd0, 0.0)
    stable = args.method == "stable_inversion" or structure.phase == "non-minimum"
    t0 = time.perf_counter()
    if stable:
        preview = _default_preview(structure) if args.preview is None else args.preview
        bad = structure.unstable_eigenvalues
        why = (f"non-minimum phase (zero-dynamics eigenvalue {complex(bad[np.argmax(bad.real)]):.4g} 1/s): stable "
               f"inversion, preview {preview:.3g} s" if structure.phase == "non-minimum"
               else f"--method stable_inversion, preview {preview:.3g} s")
        print(f"jaxctc invert: {ex.name}: {why}")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", jaxctc.PreviewWarning)
            traj = jaxctc.stable_inversion(ex.model, servo, ts, ex.q0, ex.qd0, preview=preview, structure=structure,
                                           throw=False)
        for w in caught:
            print(f"  warning: {' '.join(str(w.message).split())}")
    else:
        traj = jaxctc.inverse_dynamics(ex.model, servo, ts, ex.q0, ex.qd0, throw=False)
        print(f"jaxctc invert: {ex.name}: {traj.stats.get('method')} ({traj.stats.get('method_reason')})")
    wall = time.perf_counter() - t0
    print(traj.summary())
    print(f"  {len(np.asarray(traj.t))} samples in {wall:.1f} s (compilation included)")
    np.savez(os.path.join(out, "trajectory.npz"),
             **{k: np.asarray(getattr(traj, k)) for k in jaxctc.Trajectory.ARRAYS if getattr(traj, k) is not None})
    fig = plot.plot_trajectory(traj, ex.model, which=("u",), title=f"{ex.name}: inputs ({'stable inversion' if stable else 'causal'})")
    if stable:
        for ax in fig.axes:
            ax.axvline(float(ts[0]), color="0.5", ls="--", lw=0.8)
            ax.axvline(float(ts[-1]), color="0.5", ls="--", lw=0.8)
    fig.savefig(os.path.join(out, "inputs.png"), dpi=100)
    print(f"  wrote {out}/inputs.png, trajectory.npz")
    if not bool(np.all(np.asarray(traj.status) == 0)):
        sys.stderr.write("jaxctc: error: some samples failed (see the status counts above)\n")
        return EXIT_ERROR
    return 0
