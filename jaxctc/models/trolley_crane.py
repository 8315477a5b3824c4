"""Gantry crane: trolley on a rail, load on a cable of variable length; exact inputs by flatness."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from .. import _config
from .._model import ServoConstraint
from ..natural import Mechanism
from ._base import Example, _rest_to_rest_params, example, rest_to_rest, si_units

__all__ = ["trolley_crane", "sigma_load", "exact_solution", "exact_inputs", "ExactSolution"]


def sigma_load(q, t, ref):
    """Task: the load position (x_p, z_p) follows the reference (non-collocated, relative degree 4)."""
    return q[2:4] - rest_to_rest(t, ref["start"], ref["target"], ref["T"])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ExactSolution:
    """The exact (flat) solution of the trolley crane on its reference at one time (a frozen
    dataclass pytree)."""

    q: jax.Array  # (4,)
    qd: jax.Array  # (4,)
    qdd: jax.Array  # (4,)
    u: jax.Array  # (2,) [F, T]
    lam: jax.Array  # (1,) rail multiplier


def _derivatives(f, t, k: int):
    """[f(t), f'(t), ..., f^(k)(t)] by nested forward-mode autodiff (scalar t)."""
    out = [f]
    for _ in range(k):
        out.append(jax.jacfwd(out[-1]))
    return [fn(t) for fn in out]


def exact_solution(t, params, ref) -> ExactSolution:
    """Closed-form state, inputs and multiplier of the trolley crane along its load reference.

    Differential flatness with the load position y = (x_p, z_p) as flat output (trolley on z = 0,
    gravity g along -z):  the load obeys m_p y'' = -m_p g e_z + T (r_t - r_p)/l, so the cable is
    parallel to y'' + g e_z and

        x_t = x_p - z_p x_p'' / (z_p'' + g),      T = m_p |y'' + g e_z|,
        F = M_t x_t'' + m_p x_p''                  (horizontal momentum of trolley + load),
        lam = T z_p / l - M_t g                    (vertical trolley equation, phi = z_t, l = |r_p - r_t|).

    x_t'' needs y'''' (computed by nested jax.jacfwd of the C^4 reference).

    Arguments:
        t: time (scalar).
        params: the model params (keys "m_trolley", "m_load", "g").
        ref: the servo params {"start", "target", "T"}.
    Returns:
        `ExactSolution(q, qd, qdd, u, lam)`.
    """
    g, Mt, mp = params["g"], params["m_trolley"], params["m_load"]
    t = jnp.asarray(t, jnp.result_type(float))
    y = lambda s: rest_to_rest(s, ref["start"], ref["target"], ref["T"])  # noqa: E731

    def x_trolley(s):
        yy = y(s)
        a = jax.jacfwd(jax.jacfwd(y))(s)
        return yy[0] - yy[1] * a[0] / (a[1] + g)

    y0, y1, y2 = _derivatives(y, t, 2)
    xt0, xt1, xt2 = _derivatives(x_trolley, t, 2)
    zero = jnp.zeros_like(xt0)
    q = jnp.stack([xt0, zero, y0[0], y0[1]])
    qd = jnp.stack([xt1, zero, y1[0], y1[1]])
    qdd = jnp.stack([xt2, zero, y2[0], y2[1]])
    Tension = mp * jnp.sqrt(y2[0] ** 2 + (y2[1] + g) ** 2)
    F = Mt * xt2 + mp * y2[0]
    length = jnp.sqrt((y0[0] - xt0) ** 2 + y0[1] ** 2)
    lam = Tension * y0[1] / length - Mt * g
    return ExactSolution(q, qd, qdd, jnp.stack([F, Tension]), lam[None])


def exact_inputs(t, params, ref) -> jax.Array:
    """The exact inputs u = [F, T](t) realising the load reference (see `exact_solution`)."""
    return exact_solution(t, params, ref).u


#: (n, m, l) and the default task, stored for `jaxctc models` (checked by tests/test_cli.py)
DIMS, DEFAULT_TASK = (4, 1, 2), "load"

#: `Example.structure`: task_structure of each task at (q0, qd0, 0) (checked by tests/test_cli.py)
STRUCTURE = {"load": {"relative_degree": (4, 2), "realisation": "mixed"}}

#: `Example.cli_defaults` (the `jaxctc evaluate --model trolley_crane` defaults)
#: disturbance 0.2 (N): 16 of 16 tasks SUCCESS under DerivativeArrayCTC (auto), max |sigma| < 2.5 mm,
#: peak |F| 44 N (`jaxctc evaluate --tasks 16`)
CLI_DEFAULTS = {"disturbance": 0.2, "noise": 0.0, "dt": 0.005}


def trolley_crane(
    m_trolley: float = 5.0,
    m_load: float = 2.0,
    g: float = 9.81,
    start=(0.0, -1.0),
    target=(1.0, -0.6),
    T: float = 6.0,
    t_final: float = 7.0,
) -> Example:
    r"""Gantry (trolley) crane with a hoisted load::

        =====[ trolley ]=============== rail z = 0   --> F (horizontal force on the trolley)
                 \
                  \  cable, variable length, tension T (hoist winch; positive pulls together)
                   \
                    o  load (x_p, z_p), point mass m_load

    Coordinates: q = [x_t z_t x_p z_p];  constraint: phi = [z_t] (rail: slider on z = 0), m = 1;
    DoF 3.  Inputs: u = [F T]; l = 2: underactuated by one.

    Parameters (a laboratory gantry crane): m_trolley = 5.0 kg, m_load = 2.0 kg, g = 9.81 m/s^2.

    Task: tasks["load"] (default): the load position follows a C^4 rest-to-rest move from
    (0, -1.0) to (1.0, -0.6) m in 6 s (servo params {"start", "target", "T"}): non-collocated,
    relative degree 4; the coupling sigma_q N H is singular (F does not reach the load's
    acceleration): the "tangential" case, for direct discretization (docs/theory.md, section 4B).

    extras: {"exact_solution": exact_solution(t, params, ref), "exact_inputs": exact_inputs(t,
    params, ref)}, the closed-form flat solution (call with model.params, servo.params).
    Initial state: the exact solution at t = 0 (trolley above the load, at rest).
    """
    mech = Mechanism(g=g, name="trolley_crane")
    mech.point("trolley")
    mech.point("load")
    mech.point_mass("trolley", m_trolley)
    mech.point_mass("load", m_load)
    mech.slider("trolley", axis=(1.0, 0.0), origin=(0.0, 0.0), name="rail")
    mech.force("trolley", (1.0, 0.0), name="F")
    mech.cable("trolley", "load", name="T")
    model = si_units(mech)
    ref = _rest_to_rest_params(start, target, T)
    ex0 = _config.jit(exact_solution)(0.0, model.params, ref)
    return example(model, DEFAULT_TASK, ex0.q, ex0.qd, t_final, tasks={"load": ServoConstraint(sigma_load, ref, names=("x_p", "z_p"), units=("m", "m"))},
                   mechanism=mech, structure=STRUCTURE, cli_defaults=CLI_DEFAULTS,
                   extras={"exact_solution": exact_solution, "exact_inputs": exact_inputs},
                   description="Gantry crane: trolley on a rail (slider z = 0) driven by F, load point mass on a "
                   "cable of variable length with tension T; n = 4, m = 1, l = 2.  Task: load position "
                   "(relative degree 4, singular coupling: tangential).")
