"""Regenerate the figures of the README's "What you will see" section (docs/*.png).

    python docs/make_figures.py          # about two minutes on a laptop CPU

Writes docs/crane_snapshots.png (crane of Fig. 3.1 in closed loop with LagrangeCTC, 10 % payload
mismatch, perturbed start), docs/batch_errors.png (128 sampled crane tasks: error distribution and
error against the payload-mass mismatch) and docs/tuning_loss.png (gradient tuning of the plant's
Baumgarte gains, tuning problem 1 of jaxctc.tune).
"""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxctc  # noqa: E402
from jaxctc import models, plot  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def crane_snapshots(path):
    crane = models.get("crane")
    model, servo = crane.model, crane.servo
    p = dict(model.params)
    plant = model.replace(params={**p, "m_payload": 1.10 * p["m_payload"]})
    start = jaxctc.consistent_initial_conditions(plant, crane.q0 + jnp.array([0.05, 0.0, 0.03, 0.0, 0.03, 0.0]), crane.qd0)
    ctrl = jaxctc.LagrangeCTC(model, servo, k_alpha=20.0, k_beta=100.0)
    ts = jnp.arange(0.0, crane.t_final + 0.005, 0.01)
    roll = jaxctc.closed_loop(plant, ctrl, start.q, start.qd, ts, substeps=2)
    fig = plot.plot_snapshots(crane.mechanism.drawing(), roll, plant.params, n=6,
                              title="crane of Fig. 3.1 under LagrangeCTC (10 % payload mismatch, perturbed start)")
    fig.savefig(path, dpi=90)


def batch_errors(path):
    crane = models.get("crane")
    tasks = jaxctc.TaskSet.sample(crane, 128, seed=0, target_radius=0.4, param_spread=0.3)
    ctrl = jaxctc.LagrangeCTC(crane.model, crane.servo, k_alpha=20.0, k_beta=100.0)
    ts = jnp.arange(0.0, crane.t_final + 0.01, 0.02)
    res = jaxctc.evaluate(crane.model, ctrl, tasks, ts, progress=False)
    ratio = np.asarray(tasks.plant_params["m_payload"]) / float(crane.model.params["m_payload"])
    fig = plot.plot_error_vs_parameter(res, ratio, "plant / model payload mass",
                                       values2=np.asarray(tasks.servo_params["target"])[:, 3],
                                       name2="target tilt alpha [rad]", bins=8,
                                       title=f"{len(res)} crane tasks in closed loop (jaxctc.evaluate)")
    fig.savefig(path, dpi=90)


def tuning_loss(path):
    from jaxctc.models import baumgarte_problem

    res = baumgarte_problem().run(steps=30)
    fig = plot.plot_tuning(res, title="tuning the Baumgarte alpha, beta (3.27) by gradient: "
                                      f"validation loss x{res.val_factor:.1f} lower")
    fig.savefig(path, dpi=90)


if __name__ == "__main__":
    for name, fn in (("crane_snapshots.png", crane_snapshots), ("batch_errors.png", batch_errors),
                     ("tuning_loss.png", tuning_loss)):
        out = os.path.join(HERE, name)
        fn(out)
        print("wrote", out)
