"""Cart with a pendulum in natural coordinates: collocated and non-collocated tasks."""

from __future__ import annotations

import jax.numpy as jnp

from .._model import ServoConstraint
from ..natural import Mechanism
from ._base import Example, _rest_to_rest_params, example, rest_to_rest, si_units

__all__ = ["cartpole", "sigma_cart", "sigma_tip"]


def sigma_cart(q, t, ref):
    """Collocated task: cart position x_cart follows the reference (the actuated coordinate)."""
    return q[0:1] - rest_to_rest(t, ref["start"], ref["target"], ref["T"])


def sigma_tip(q, t, ref):
    """Non-collocated task: horizontal position of the pendulum tip follows the reference."""
    return q[2:3] - rest_to_rest(t, ref["start"], ref["target"], ref["T"])


#: (n, m, l) and the default task, stored for `jaxctc models` (checked by tests/test_cli.py)
DIMS, DEFAULT_TASK = (4, 2, 1), "collocated"

#: `Example.structure`: task_structure of each task at (q0, qd0, 0) (checked by tests/test_cli.py)
STRUCTURE = {"collocated": {"relative_degree": (2,), "realisation": "orthogonal"},
             "noncollocated": {"relative_degree": (4,), "realisation": "tangential"}}

#: `Example.cli_defaults` (the `jaxctc evaluate --model cartpole` defaults)
#: disturbance 0.05 N (the move's feed-forward is about 1 N; 0.2 N made the tip task's input chatter and
#: diverge), DerivativeArrayCTC poles at -12 rad/s for the relative-degree-4 tip task (8 of 8 tasks
#: SUCCESS, peak |F| 2.4 N, max |sigma| 2 mm; measured with `jaxctc evaluate --tasks 8`)
CLI_DEFAULTS = {"disturbance": 0.05, "noise": 0.0, "dt": 0.005, "gains": {"derivative_array": {"bandwidth": 12.0}}}


def cartpole(
    m_cart: float = 1.0,
    m_bar: float = 0.0,
    m_tip: float = 0.3,
    L: float = 0.5,
    g: float = 9.81,
    upright: bool = False,
    start: float = 0.0,
    target: float = 0.5,
    T: float = 2.0,
    t_final: float = 3.0,
) -> Example:
    r"""Cart on a horizontal rail with a pendulum, natural coordinates::

        ======[ cart ]========== rail z = 0  --> F (horizontal force on the cart)
                 |
                 |  pendulum bar, length L, mass m_bar (uniform, com at L/2)
                 |
                 o  tip, point mass m_tip

    Coordinates: q = [x_cart z_cart x_tip z_tip].
    Constraints: phi = [z_cart (rail, a slider on z = 0),  |r_tip - r_cart|^2 - L^2 (bar)];
    n = 4, m = 2: DoF 2.  Input: u = [F], horizontal force on the cart; l = 1: underactuated.

    Parameters (a typical laboratory cart-pole): m_cart = 1.0 kg, m_tip = 0.3 kg on a massless
    rod (m_bar = 0 by default; give m_bar > 0 for a uniform bar, J = m L^2/12), L = 0.5 m,
    g = 9.81 m/s^2.  Why a massless rod by default: with tip tracking (non-collocated) the zero
    dynamics are (J_p - S L cos^2 th) th'' + S L sin th cos th th'^2 + S g sin th = 0 with
    J_p = (m_bar/3 + m_tip) L^2, S = (m_bar/2 + m_tip) L; for m_bar > 0 the leading coefficient is
    -m_bar L^2/6 < 0 at th = 0, so the zero dynamics are unstable (non-minimum phase) and no
    computed torque controller can track the tip; for m_bar = 0 the tip is a flat output of
    relative degree 4 (tangential realisation) and direct discretization tracks it.  Default pendulum hanging down (the zero dynamics
    of the collocated task are then a stable pendulum); ``upright=True`` starts it upright.

    Tasks (servo params {"start", "target", "T"}, each (1,)):
        tasks["collocated"] (default): x_cart follows a C^4 rest-to-rest move 0 -> 0.5 m in 2 s;
        tasks["noncollocated"]: x_tip follows the same reference (passive coordinate; the
            coupling sigma_q N H is nonzero only through the bar's rotary inertia, it vanishes
            for m_bar = 0 (relative degree 4, like the trolley crane)).
    Initial state: at rest, pendulum vertical below (above) the cart at x = start.
    """
    mech = Mechanism(g=g, name="cartpole")
    mech.point("cart")
    mech.point("tip")
    mech.point_mass("cart", m_cart)
    mech.point_mass("tip", m_tip)
    mech.slider("cart", axis=(1.0, 0.0), origin=(0.0, 0.0), name="rail")
    mech.bar("cart", "tip", mass=m_bar, length=L, name="pendulum")
    mech.force("cart", (1.0, 0.0), name="F")
    ref = _rest_to_rest_params([start], [target], T)
    tasks = {"collocated": ServoConstraint(sigma_cart, ref, names=("x_cart",), units=("m",)),
             "noncollocated": ServoConstraint(sigma_tip, ref, names=("x_tip",), units=("m",))}
    q0 = jnp.asarray([start, 0.0, start, L if upright else -L], jnp.result_type(float))
    return example(si_units(mech), DEFAULT_TASK, q0, None, t_final, mechanism=mech, tasks=tasks, structure=STRUCTURE, cli_defaults=CLI_DEFAULTS,
                   description="Cart on a rail (slider z = 0) with a pendulum bar to a tip point mass; one horizontal "
                   "force on the cart; n = 4, m = 2, l = 1.  Default task: cart position (collocated).")
