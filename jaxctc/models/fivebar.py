"""Closed-loop planar five-bar linkage with two actuated grounded cranks."""

from __future__ import annotations

import jax.numpy as jnp

from .._model import ServoConstraint
from ..natural import Mechanism
from ._base import Example, _rest_to_rest_params, circle_intersection, example, rest_to_rest, si_units

__all__ = ["fivebar", "sigma_coupler", "inverse_kinematics"]


def sigma_coupler(q, t, ref):
    """Task: the coupler point E = (x_E, z_E) follows the reference."""
    return q[4:6] - rest_to_rest(t, ref["start"], ref["target"], ref["T"])


def inverse_kinematics(E, base_A, base_B, crank, distal):
    """q = [x_C z_C x_D z_D x_E z_E] for a coupler point E, working mode with the left crank joint
    C outward (counterclockwise of A->E) and the right one D outward (clockwise of B->E)."""
    E = jnp.asarray(E)
    C = circle_intersection(jnp.asarray(base_A, E.dtype), crank, E, distal, side=1.0)
    D = circle_intersection(jnp.asarray(base_B, E.dtype), crank, E, distal, side=-1.0)
    return jnp.concatenate([C, D, E])


#: (n, m, l) and the default task, stored for `jaxctc models` (checked by tests/test_cli.py)
DIMS, DEFAULT_TASK = (6, 4, 2), "coupler"

#: `Example.structure`: task_structure of each task at (q0, qd0, 0) (checked by tests/test_cli.py)
STRUCTURE = {"coupler": {"relative_degree": (2, 2), "realisation": "orthogonal"}}

#: `Example.cli_defaults` (the `jaxctc evaluate --model fivebar` defaults)
#: disturbance 0.2 (N m): 16 of 16 tasks SUCCESS, max |sigma| 1-8 mm (`jaxctc evaluate --tasks 16`)
CLI_DEFAULTS = {"disturbance": 0.2, "noise": 0.0, "dt": 0.005}


def fivebar(
    base: float = 0.2,
    crank: float = 0.25,
    distal: float = 0.35,
    m_crank: float = 0.5,
    m_distal: float = 0.3,
    m_E: float = 0.2,
    g: float = 9.81,
    start=(0.1, 0.30),
    target=(0.15, 0.42),
    T: float = 2.0,
    t_final: float = 2.5,
) -> Example:
    r"""Five-bar linkage (two grounded cranks, two distal links meeting at the coupler point E)::

                          E (x_E, z_E), point mass m_E
                         / \
              distal CE /   \ distal DE       (length `distal`, mass m_distal each)
                       /     \
                 C    o       o   D
                       \     /                 cranks AC, BD (length `crank`, mass m_crank each)
                        @---@
                        A   B   grounded at (0, 0) and (base, 0); tauA on AC, tauB on BD

    Coordinates: q = [x_C z_C x_D z_D x_E z_E]; constraints: four bar lengths (AC, BD, CE, DE):
    n = 6, m = 4, DoF 2.  Inputs: u = [tauA tauB], torques on the cranks reacting on the ground
    (virtual work of a couple, autodiff of atan2).  l = 2: fully actuated.

    Parameters (a small parallel "pantograph" robot, typical of haptic/pick-and-place five-bars):
    base 0.2 m, cranks 0.25 m, distal links 0.35 m, m_crank = 0.5 kg, m_distal = 0.3 kg (uniform,
    J = m L^2/12), m_E = 0.2 kg end effector, g = 9.81 m/s^2.

    Task: tasks["coupler"] (default): E follows a C^4 rest-to-rest move (0.1, 0.30) -> (0.15, 0.42)
    m in 2 s (servo params {"start", "target", "T"}), in the working mode with both elbows
    outward, away from the singular configurations.  Initial state: at rest on the reference.
    """
    mech = Mechanism(g=g, name="fivebar")
    mech.point("A", fixed=(0.0, 0.0))
    mech.point("B", fixed=(base, 0.0))
    for name in ("C", "D", "E"):
        mech.point(name)
    mech.point_mass("E", m_E)
    mech.bar("A", "C", mass=m_crank, length=crank, name="AC")
    mech.bar("B", "D", mass=m_crank, length=crank, name="BD")
    mech.bar("C", "E", mass=m_distal, length=distal, name="CE")
    mech.bar("D", "E", mass=m_distal, length=distal, name="DE")
    mech.torque("AC", name="tauA")
    mech.torque("BD", name="tauB")
    ref = _rest_to_rest_params(start, target, T)
    q0 = inverse_kinematics(ref["start"], (0.0, 0.0), (base, 0.0), crank, distal)
    return example(si_units(mech), DEFAULT_TASK, q0, None, t_final, mechanism=mech,
                   tasks={"coupler": ServoConstraint(sigma_coupler, ref, names=("x_E", "z_E"), units=("m", "m"))},
                   structure=STRUCTURE, cli_defaults=CLI_DEFAULTS, extras={"inverse_kinematics": inverse_kinematics},
                   description="Closed-loop five-bar linkage with torques on the two grounded cranks; n = 6, m = 4, "
                   "l = 2 (fully actuated).  Task: coupler point E.")
