"""Closed loop: computed torque control of the swing arm against a plant that differs from the
controller's model (heavier load and link), with measurement noise; saves a plot.

    python examples/02_closed_loop.py [--out DIR]       # writes DIR/02_closed_loop.png

The controller (`jaxctc.LagrangeCTC`, docs/theory.md, section 5) computes its inputs from the
nominal model; the `jaxctc.Plant` integrates the mismatched one.  The servo error that remains is
the price of the mismatch, damped by the gains k_alpha, k_beta of (3.31): the heavier load needs more
torque than the model predicts, and the offset that leaves is about that torque over k_beta.
"""

import os

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

import jaxctc  # noqa: E402
from jaxctc import plot  # noqa: E402
from swing_arm import SMALL, output_folder, swing_arm  # noqa: E402

ex = swing_arm()
params = ex.model.params
plant = jaxctc.Plant(ex.model.replace(params={**params, "m_B": 1.2 * params["m_B"], "m_link": 1.2 * params["m_link"]}))
ctrl = jaxctc.LagrangeCTC(ex.model, ex.servo, k_alpha=40.0, k_beta=400.0)
ts = jnp.arange(126) * 0.02 if SMALL else jnp.arange(501) * 0.005  # control sample times [s]
roll = jaxctc.closed_loop(plant, ctrl, ex.q0, ex.qd0, ts, substeps=2,
                          options=jaxctc.LoopOptions(noise_std=1e-4), key=jax.random.key(0))
print(roll.summary())
fig = plot.plot_errors(roll, ex.model, title="swing arm, LagrangeCTC, 20 % heavier load and link")
path = os.path.join(output_folder(), "02_closed_loop.png")
fig.savefig(path, dpi=80)
print("plot:", path)
