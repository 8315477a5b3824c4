"""Fully actuated two-link planar arm in natural coordinates."""

from __future__ import annotations

import jax.numpy as jnp

from .._model import ServoConstraint
from ..natural import Mechanism
from ._base import Example, _rest_to_rest_params, circle_intersection, example, rest_to_rest, si_units

__all__ = ["planar_arm", "sigma_tip", "inverse_kinematics"]


def sigma_tip(q, t, ref):
    """Task: the tip point (x_tip, z_tip) follows the reference (output form, 2 constraints)."""
    return q[2:4] - rest_to_rest(t, ref["start"], ref["target"], ref["T"])


def inverse_kinematics(tip, L1, L2, base=(0.0, 0.0)):
    """Natural coordinates q = [x_e z_e x_tip z_tip] for a tip position, elbow counterclockwise of
    the base-tip line (elbow up for a tip to the right of the base)."""
    tip = jnp.asarray(tip)
    elbow = circle_intersection(jnp.asarray(base, tip.dtype), L1, tip, L2, side=1.0)
    return jnp.concatenate([elbow, tip])


#: (n, m, l) and the default task, stored for `jaxctc models` (checked by tests/test_cli.py)
DIMS, DEFAULT_TASK = (4, 2, 2), "tip"

#: `Example.structure`: task_structure of each task at (q0, qd0, 0) (checked by tests/test_cli.py)
STRUCTURE = {"tip": {"relative_degree": (2, 2), "realisation": "orthogonal"}}

#: `Example.cli_defaults` (the `jaxctc evaluate --model planar_arm` defaults)
#: disturbance 0.2 (N m): 8 of 8 tasks SUCCESS, max |sigma| < 1 mm (`jaxctc evaluate --tasks 8`)
CLI_DEFAULTS = {"disturbance": 0.2, "noise": 0.0, "dt": 0.005}


def planar_arm(
    m1: float = 2.0,
    m2: float = 1.0,
    m_tip: float = 0.5,
    L1: float = 0.5,
    L2: float = 0.4,
    g: float = 9.81,
    start=(0.6, 0.1),
    target=(0.3, 0.5),
    T: float = 2.0,
    t_final: float = 2.5,
) -> Example:
    r"""Two-link arm in a vertical plane, natural coordinates::

                    elbow (x_e, z_e)
                    o
          link 1   / \   link 2
        (L1, m1)  /   \  (L2, m2)
                 /     o tip (x_tip, z_tip), point mass m_tip (payload)
         base   @
        (0, 0), fixed; tau1 on link 1 (reaction: ground), tau2 on link 2 (reaction: link 1)

    Coordinates: q = [x_e z_e x_tip z_tip];  constraints: the two bar lengths (m = 2); DoF 2.
    Inputs: u = [tau1 tau2] joint torques (positive counterclockwise from +x towards +z), input
    columns by the virtual work of a couple: tau1 d(theta1)/dq and tau2 (d(theta2) - d(theta1))/dq
    with theta_i = atan2 of link i's direction.  l = 2 = DoF: fully actuated.

    Parameters (a small table-top arm): L1 = 0.5 m, L2 = 0.4 m, m1 = 2.0 kg, m2 = 1.0 kg (uniform
    bars, J = m L^2/12, com at mid-length), payload m_tip = 0.5 kg, g = 9.81 m/s^2.

    Task: tasks["tip"] (default): tip position follows a C^4 rest-to-rest move from (0.6, 0.1) to
    (0.3, 0.5) m in 2 s (servo params {"start", "target", "T"}).  Initial state: elbow up, at rest.
    """
    mech = Mechanism(g=g, name="planar_arm")
    mech.point("base", fixed=(0.0, 0.0))
    mech.point("elbow")
    mech.point("tip")
    mech.point_mass("tip", m_tip)
    mech.bar("base", "elbow", mass=m1, length=L1, name="link1")
    mech.bar("elbow", "tip", mass=m2, length=L2, name="link2")
    mech.torque("link1", reaction=None, name="tau1")
    mech.torque("link2", reaction="link1", name="tau2")
    ref = _rest_to_rest_params(start, target, T)
    q0 = inverse_kinematics(ref["start"], L1, L2)
    return example(si_units(mech), DEFAULT_TASK, q0, None, t_final, mechanism=mech,
                   tasks={"tip": ServoConstraint(sigma_tip, ref, names=("x_tip", "z_tip"), units=("m", "m"))},
                   structure=STRUCTURE, cli_defaults=CLI_DEFAULTS, extras={"inverse_kinematics": inverse_kinematics},
                   description="Two-link arm (base fixed, elbow and tip free points, two bars) with joint torques; "
                   "n = 4, m = 2, l = 2 (fully actuated).  Task: tip position.")
