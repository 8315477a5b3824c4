"""Stability chart: which gains keep the sampled closed loop stable at a given sample time.

    python examples/05_stability_chart.py [--out DIR]    # writes DIR/05_stability_chart.png

`jaxctc.stability_chart` differentiates one sample of the loop (controller, zero-order hold,
RK4 plant) at the start and returns the spectral radius of that map on a grid of gains, in one
compiled call (docs/theory.md, section 8).  The link's free swing (marginal zero dynamics) keeps
two multipliers on the unit circle to first order whatever the gains; the sampled feedback moves
them just inside (the hatched, stable region) or just outside (a radius like 1.0001: the swing
grows, slowly), while too high gains for the sample time push the servo loop's own multipliers out.
"""

import os

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import jaxctc  # noqa: E402
from jaxctc import plot  # noqa: E402
from swing_arm import SMALL, output_folder, swing_arm  # noqa: E402

ex = swing_arm()


def make_controller(k_alpha, k_beta):  # module level: the compiled chart is reused between calls
    return jaxctc.LagrangeCTC(ex.model, ex.servo, k_alpha=k_alpha, k_beta=k_beta)


N, dt = (10 if SMALL else 60), 0.02
grid = {"k_alpha": np.linspace(1.0, 150.0, N), "k_beta": np.linspace(1.0, 1500.0, N)}
chart = jaxctc.stability_chart(ex.model, make_controller, ex.q0, ex.qd0, 0.0, dt, grid)
print(f"{chart.spectral_radius.size} grid points, dt = {dt} s: {chart.stable.mean():.0%} stable, spectral radius "
      f"{chart.spectral_radius.min():.4f} .. {chart.spectral_radius.max():.3f}")
s = jaxctc.sampled_stability(ex.model, make_controller(40.0, 400.0), ex.q0, ex.qd0, 0.0, dt)
print(s, f"| e-folding time of the slowest growth: {dt / np.log(float(s.spectral_radius)):.3g} s")
path = os.path.join(output_folder(), "05_stability_chart.png")
fig = plot.plot_stability_chart(chart, points={"examples 02/03": (40.0, 400.0)}, title=f"swing arm, dt = {dt} s")
fig.savefig(path, dpi=80)
print("plot:", path)
