"""Inverse dynamics of a mechanism of your own: the inputs that make it follow its task.

    python examples/01_inverse_dynamics.py

The mechanism (examples/swing_arm.py) is built with `jaxctc.natural.Mechanism`.  First
`jaxctc.task_structure` says what the task asks of the inputs (relative degree, realisation,
internal dynamics and their phase, docs/theory.md, sections 4 and 8); `jaxctc.inverse_dynamics`
without ``method=`` then picks the method by the same rule and records it in ``traj.stats``.
"""

import jax

jax.config.update("jax_enable_x64", True)  # jaxctc computes in float64
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxctc  # noqa: E402
from swing_arm import SMALL, swing_arm  # noqa: E402

ex = swing_arm()
print(ex.dims, "| coordinates", ex.model.names["q"], "| inputs", ex.model.names["u"])
print(jaxctc.task_structure(ex.model, ex.servo, ex.q0, ex.qd0))

ts = jnp.linspace(0.0, ex.t_final, 126 if SMALL else 1001)
traj = jaxctc.inverse_dynamics(ex.model, ex.servo, ts, ex.q0, ex.qd0)  # method chosen automatically
print(traj.summary())
u = np.asarray(traj.u[:, 0])
print(f"motor torque: peak {np.abs(u).max():.3f} N m, final {u[-1]:.3f} N m (holds the arm at 0.6 rad)")
