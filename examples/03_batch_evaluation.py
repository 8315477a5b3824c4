"""Batch evaluation of a task set of your own: sampled targets and plant parameters, one compiled
closed loop over all of them; the result saved and read back.

    python examples/03_batch_evaluation.py [--out DIR]    # writes DIR/03_batch.npz

`jaxctc.TaskSet.sample` draws targets around the default task's (in the task's units: radians
here) and scales the masses of each task's plant by independent factors (model mismatch);
`jaxctc.evaluate` runs the closed loop of every task (jit + vmap, chunked) and keeps per-task
metrics and a few whole trajectories; `BatchResult.save` / `jaxctc.load` write and read them.
"""

import os

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxctc  # noqa: E402
from swing_arm import SMALL, output_folder, swing_arm  # noqa: E402

ex = swing_arm()
tasks = jaxctc.TaskSet.sample(ex, 8 if SMALL else 256, seed=0, target_radius=0.3, param_spread=0.2)
ctrl = jaxctc.LagrangeCTC(ex.model, ex.servo, k_alpha=40.0, k_beta=400.0)
ts = jnp.arange(126) * 0.02
res = jaxctc.evaluate(jaxctc.Plant(ex.model), ctrl, tasks, ts, substeps=2, keep=[0, 1],
                      progress=False, metadata={"model": ex.name, "input_names": list(ex.model.names["u"])})
print(res.summary())
path = res.save(os.path.join(output_folder(), "03_batch.npz"), overwrite=True)
back = jaxctc.load(path)
assert all(np.array_equal(back[k], res[k], equal_nan=True) for k in res.metrics)
print(f"saved and reloaded {path}: {len(back)} tasks, statuses {back.status_counts()}")
print("task 0, kept:", back.trajectory(0).summary().splitlines()[1])
