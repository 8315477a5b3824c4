"""Gain tuning with optax: gradients of a closed-loop tracking loss through the whole simulation.

    python examples/04_tuning.py [--out DIR]     # writes DIR/04_tuning.png

`jaxctc.tune` runs the closed loop of every training task (sampled targets, mismatched masses),
differentiates the batch-mean `jaxctc.tracking_loss` with respect to the gains k_alpha, k_beta of
`LagrangeCTC` (3.31) and updates them with an optax optimizer (docs/theory.md, section 5); the
validation tasks, never trained on, show whether the tuned gains generalise.
"""

import os

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

import jaxctc  # noqa: E402
from jaxctc import plot  # noqa: E402
from swing_arm import SMALL, output_folder, swing_arm  # noqa: E402

ex = swing_arm()
train = jaxctc.TaskSet.sample(ex, 4 if SMALL else 64, seed=1, target_radius=0.3, param_spread=0.2)
val = jaxctc.TaskSet.sample(ex, 4 if SMALL else 64, seed=2, target_radius=0.3, param_spread=0.2)
ctrl = jaxctc.LagrangeCTC(ex.model, ex.servo, k_alpha=10.0, k_beta=25.0)  # deliberately soft start
res = jaxctc.tune(jaxctc.Plant(ex.model), ctrl, train, jnp.arange(63) * 0.04,
                  params_to_tune=["controller.k_alpha", "controller.k_beta"], optimizer=optax.adam(0.2),
                  steps=4 if SMALL else 40, val_tasks=val)
print("initial gains:", {k: float(v) for k, v in res.initial_gains.items()})
print("tuned gains:  ", {k: float(v) for k, v in res.gains.items()})
print(f"validation loss {res.val_initial:.3e} -> {res.val_final:.3e} ({res.val_factor:.1f}x lower) "
      f"in {res.wall_time:.1f} s")
path = os.path.join(output_folder(), "04_tuning.png")
plot.plot_tuning(res, title="swing arm: tuning k_alpha, k_beta").savefig(path, dpi=80)
print("plot:", path)
