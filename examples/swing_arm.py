"""The mechanism of the examples: a motor-driven arm with a pendulum link hanging from its end.

Built with `jaxctc.natural.Mechanism` and wrapped with `jaxctc.models.example`, so every entry
point takes it as it takes a shipped model (``jaxctc.models.get(...)``)::

        O (fixed pivot, motor torque tau)
         \\  arm O-A: 1.0 kg, 0.4 m
          A
          |  link A-B: 0.2 kg, 0.5 m (a uniform bar), free to swing
          B  load: 0.3 kg point mass

q = [x_A z_A x_B z_B] (natural coordinates, z up), constraints: the two bar lengths; n = 4,
m = 2, l = 1: two degrees of freedom and one input (underactuated).  Tasks (rest-to-rest
references, servo params {"start", "target", "T"}):

- "arm" (default): the arm angle from the hanging position follows 0 -> 0.6 rad in 1.5 s (the
  link then swings freely: marginal zero dynamics, docs/theory.md, section 8);
- "tip": the load's horizontal position x_B follows 0 -> 0.2 m: non-minimum phase with a
  massive link (docs/theory.md, section 8), refused by `jaxctc.inverse_dynamics`.

The task functions are module-level functions (jit caches recognise them across calls).
"""

from __future__ import annotations

import os
import sys

import jax.numpy as jnp

import jaxctc
from jaxctc.models import example, rest_to_rest
from jaxctc.natural import Mechanism

SMALL = os.environ.get("JAXCTC_SMALL") == "1"  # the test suite's small sizes


def sigma_arm(q, t, ref):
    """Arm angle from the hanging position, atan2(x_A, -z_A), minus the reference."""
    return jnp.arctan2(q[0:1], -q[1:2]) - rest_to_rest(t, ref["start"], ref["target"], ref["T"])


def sigma_tip(q, t, ref):
    """Horizontal position of the load, x_B, minus the reference."""
    return q[2:3] - rest_to_rest(t, ref["start"], ref["target"], ref["T"])


def swing_arm(m_link: float = 0.2, m_load: float = 0.3) -> jaxctc.Example:
    """The `jaxctc.Example` (model, tasks "arm" and "tip", initial state hanging at rest)."""
    mech = Mechanism(name="swing_arm")
    mech.point("O", fixed=(0.0, 0.0))
    mech.point("A")
    mech.point("B")
    mech.bar("O", "A", mass=1.0, length=0.4, name="arm")
    mech.bar("A", "B", mass=m_link, length=0.5, name="link")
    mech.point_mass("B", m_load)
    mech.torque("arm", name="tau")  # the motor at O, reacting on the ground
    f = jnp.result_type(float)
    arm = jaxctc.ServoConstraint(sigma_arm, {"start": jnp.zeros(1, f), "target": jnp.full(1, 0.6, f),
                                             "T": jnp.asarray(1.5, f)})
    tip = jaxctc.ServoConstraint(sigma_tip, {"start": jnp.zeros(1, f), "target": jnp.full(1, 0.2, f),
                                             "T": jnp.asarray(1.5, f)})
    q0 = jnp.asarray([0.0, -0.4, 0.0, -0.9], f)  # both bars hanging, at rest
    return example(mech, "arm", q0, None, 2.5, tasks={"arm": arm, "tip": tip},
                   description="Motor-driven arm with a pendulum link hanging from its end; one torque.")


def output_folder(default: str = os.path.join("jaxctc-out", "examples")) -> str:
    """The folder the examples write into: ``--out DIR`` on the command line, else
    $JAXCTC_EXAMPLES_OUT, else ./jaxctc-out/examples (created)."""
    argv = sys.argv[1:]
    path = argv[argv.index("--out") + 1] if "--out" in argv[:-1] else os.environ.get("JAXCTC_EXAMPLES_OUT", default)
    os.makedirs(path, exist_ok=True)
    return path
