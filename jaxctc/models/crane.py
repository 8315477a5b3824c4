"""The crane-like robot of the source text's Fig. 3.1 (a simplified planar Acroboter)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._model import ServoConstraint
from ..natural import Mechanism
from ._base import Example, _rest_to_rest_params, example, rest_to_rest, si_units

__all__ = ["crane", "Sc", "Su", "configuration", "reference", "h", "p", "qc_ref", "sigma_general"]

#: Selector of the controlled coordinates q_c = Sc^T q = [z2, x3, z3, z4] (3.19)-(3.20).
Sc = np.array(
    [[0, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64
)
#: Selector of the uncontrolled coordinates q_u = Su^T q = [x2, x4] (3.19), (3.21).
Su = np.array([[1, 0], [0, 0], [0, 0], [0, 0], [0, 1], [0, 0]], dtype=np.float64)


def reference(t, ref):
    """Desired (x_C^d, z_C^d, h_cc^d, alpha^d)(t): rest to rest from ref["start"] to ref["target"]
    in ref["T"] seconds (C^4, `rest_to_rest`)."""
    return rest_to_rest(t, ref["start"], ref["target"], ref["T"])


def sigma_general(q, t, ref):
    """General servo-constraint (3.16): payload centre, connector height above it, tilt."""
    x2, z2, x3, z3, x4, z4 = q
    xd, zd, hd, ad = reference(t, ref)
    L = ref["L34"]
    zc = 0.5 * (z3 + z4)
    return jnp.stack([0.5 * (x3 + x4) - xd, zc - zd, z2 - zc - hd, z3 - z4 - L * jnp.sin(ad)])


def h(q, ref):
    """System outputs h(q) of the output form (3.17)."""
    x2, z2, x3, z3, x4, z4 = q
    zc = 0.5 * (z3 + z4)
    return jnp.stack([0.5 * (x3 + x4), zc, z2 - zc, z3 - z4])


def p(t, ref):
    """Desired outputs p(t) of the output form (3.18)."""
    xd, zd, hd, ad = reference(t, ref)
    return jnp.stack([xd, zd, hd, ref["L34"] * jnp.sin(ad)])


def qc_ref(t, ref):
    """Desired controlled coordinates q_c^d = [z2, x3, z3, z4]^d (3.22), derived from (3.16) with
    phi = 0 on the branch x4 > x3 (|alpha| < pi/2):  z3 - z4 = L sin(alpha), x4 - x3 = L cos(alpha),
    so x3 = x_C - L/2 cos(alpha), z3 = z_C + L/2 sin(alpha), z4 = z_C - L/2 sin(alpha),
    z2 = z_C + h_cc.  (The text prints L34/2 as "L234".)"""
    xd, zd, hd, ad = reference(t, ref)
    half = 0.5 * ref["L34"]
    return jnp.stack([zd + hd, xd - half * jnp.cos(ad), zd + half * jnp.sin(ad), zd - half * jnp.sin(ad)])


def configuration(r, L34, x2=None):
    """The configuration q (3.13) with phi = 0 for a reference point r = (x_C, z_C, h_cc, alpha):
    P3 left, P4 right (x4 - x3 = L34 cos(alpha)), connector P2 at height h_cc above P_C and
    horizontal position x2 (default x_C, straight above the payload centre)."""
    xc, zc, hcc, a = (jnp.asarray(v) for v in r)
    x2 = xc if x2 is None else jnp.asarray(x2)
    half = 0.5 * L34
    return jnp.stack(
        [x2, zc + hcc, xc - half * jnp.cos(a), zc + half * jnp.sin(a), xc + half * jnp.cos(a), zc - half * jnp.sin(a)]
    )


#: (n, m, l) and the default task, stored for `jaxctc models` (checked by tests/test_cli.py)
DIMS, DEFAULT_TASK = (6, 1, 4), "general"

#: `Example.structure`: task_structure of each task at (q0, qd0, 0) (checked by tests/test_cli.py)
STRUCTURE = {k: {"relative_degree": (2, 2, 2, 2), "realisation": "orthogonal"} for k in ("general", "output", "coordinates")}

#: `Example.cli_defaults` (the `jaxctc evaluate --model crane` defaults)
#: disturbance 0.2 N: small against the payload's weight and the cable forces (about 50 N); 16 of 16
#: tasks SUCCESS, max |sigma| 1.5-18 mm (`jaxctc evaluate --tasks 16`)
CLI_DEFAULTS = {"disturbance": 0.2, "noise": 0.0, "dt": 0.005}


def crane(
    m_connector: float = 1.0,
    m_payload: float = 4.0,
    L34: float = 0.6,
    J_payload: float | None = None,
    g: float = 9.81,
    start=(0.0, -1.5, 0.5, 0.0),
    target=(0.3, -1.3, 0.45, 0.1),
    T: float = 3.0,
    t_final: float = 4.0,
) -> Example:
    r"""Crane-like robot, Fig. 3.1 of the source text (simplified planar Acroboter)::

                 P1 (0, 0)   ceiling anchor, fixed
                  |
                  |  cable 1-2, tension F12 (main cable winch)
                  |
                  o  P2 (x2, z2)   cable connector, point mass m_connector
                 / \
       F23 cable/   \cable F24
               /     \
         P3  o---+---o  P4       payload bar, length L34, mass m_payload, centre P_C
                 P_C  --> FT     fan thrust, along the bar (bar frame)

    Coordinates (3.13): q = [x2 z2 x3 z3 x4 z4] (z up, gravity -z).
    Constraint (3.14): phi = (x3 - x4)^2 + (z3 - z4)^2 - L34^2;  DoF 6 - 1 = 5.
    Inputs (3.15): u = [F12 F23 F24 FT]: three cable tensions (positive pulls the cable's end
    points together) and the fan thrust FT; l = 4 < 5: underactuated by one.

    Fan direction: the ducted fans of the Acroboter's swinging unit act in the horizontal plane
    to control its swinging; in this planar model FT acts along the payload bar (bar frame
    direction (1, 0), from P3 to P4), through P_C: horizontal when the payload is level (alpha = 0)
    and producing no moment about P_C, so the tilt is controlled by the difference of F23 and F24
    and the horizontal position by FT.

    Parameters (the text gives no numbers; chosen for a small cable-suspended service robot):
    m_connector = 1.0 kg (point mass at P2), m_payload = 4.0 kg, L34 = 0.6 m, payload inertia
    about P_C J = m L^2 / 12 = 0.12 kg m^2 (uniform bar) unless given, g = 9.81 m/s^2.

    Task (3.16): payload centre (x_C, z_C), connector height h_cc = z2 - z_C above P_C and tilt
    alpha with z3 - z4 = L34 sin(alpha) follow a C^4 rest-to-rest reference from `start` to
    `target` (each (x_C, z_C, h_cc, alpha)) in T seconds.  Default: from (0, -1.5, 0.5, 0) to
    (0.3, -1.3, 0.45, 0.1) in 3 s: a 0.36 m move with 5.7 degrees of tilt; sigma_q N H is well
    conditioned along it (2-norm condition number 11-15 for the connector within
    0.2 m of straight above P_C; < 20 checked in the tests): the orthogonal, fully coupled case.
    Servo params: {"start", "target", "T", "L34"}.

    Task forms (all vanish together on phi = 0 with x4 > x3):
        tasks["general"] (default): sigma (3.16);
        tasks["output"]: h(q) (3.17) - p(t) (3.18);
        tasks["coordinates"]: Sc (3.19), q_c = [z2 x3 z3 z4] (3.20), q_u = [x2 x4] (3.21), q_c^d (3.22).

    Initial state: the reference at t = 0 with P2 straight above P_C (x2 = x_C), at rest.
    extras: {"Sc", "Su", "configuration", "reference"}.
    """
    mech = Mechanism(g=g, name="crane")
    mech.point("P1", fixed=(0.0, 0.0))
    for name in ("P2", "P3", "P4"):
        mech.point(name)
    mech.point_mass("P2", m_connector)
    mech.bar("P3", "P4", mass=m_payload, length=L34, inertia=J_payload, name="payload")
    mech.cable("P1", "P2", name="F12")
    mech.cable("P2", "P3", name="F23")
    mech.cable("P2", "P4", name="F24")
    mech.thruster("payload", (1.0, 0.0), frame="bar", name="FT")
    ref = _rest_to_rest_params(start, target, T, L34=L34)
    out = dict(names=("x_C", "z_C", "h_cc", "dz_34"), units=("m", "m", "m", "m"))  # (3.16)-(3.18)
    tasks = {
        "general": ServoConstraint(sigma_general, ref, **out),
        "output": ServoConstraint.output(h, p, ref, **out),
        "coordinates": ServoConstraint.coordinates(Sc, qc_ref, ref, names=("z2", "x3", "z3", "z4"), units=("m",) * 4),
    }
    q0 = jax.jit(configuration)(ref["start"], ref["L34"])  # one program, not one per operation
    return example(si_units(mech), DEFAULT_TASK, q0, None, t_final, mechanism=mech, tasks=tasks, structure=STRUCTURE,
                   cli_defaults=CLI_DEFAULTS,
                   extras={"Sc": Sc, "Su": Su, "configuration": configuration, "reference": reference},
                   description="Crane-like robot of Fig. 3.1 (planar Acroboter): connector P2 on a cable from the "
                   "ceiling point P1, payload bar P3-P4 on two cables from P2, fan thrust along the bar; "
                   "n = 6, m = 1, l = 4 (5 DoF, underactuated by one).  Task (3.16): payload centre, "
                   "connector height and payload tilt.")
