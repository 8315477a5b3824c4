"""Calibration of the solver statuses (issue 33, item 2): every inverse-dynamics method and every
controller on problems whose answer is known independently of jaxctc, at h = 16, 4, 1, 0.25 ms,
over a long horizon (the move, then nine times as long at rest).

A status is calibrated when SUCCESS holds exactly where the answer is right.  Per cell (problem,
method, step h) this module measures the true error against an exact reference computed in
NumPy / SciPy only (no jaxctc, no JAX autodiff), counts the samples that say SUCCESS while their
error exceeds rtol (silent wrong: must be 0) and those flagged while their error is below rtol / 3
(false alarms), and tells whether the run would raise (``throw=True``) although every sample is
within rtol / 3 (a run-level false alarm: must not happen).

    python docs/calibration.py            # the full table -> docs/calibration.md
    python docs/calibration.py --quick    # h = 16 and 4 ms only (the table says so)

tests/test_calibration.py imports this file (importlib, from the docs folder) and asserts the
calibration on a fast subset of the cells.

Problems (derivations in `PROBLEM_NOTES` and on the docs page):
    point_mass      m x'' = u, task x = p(t): u = m p''                          (r = 2, flat)
    two_cars        two cars and a spring, force on car 2, output x1            (r = 4, flat, tangential)
    three_cars      three cars and two springs, force on car 3, output x1       (r = 6, flat, tangential)
    pendulum        point mass on a rod in natural coordinates (x, z), angle task (r = 2, fully actuated)
    cart_pendulum   cart with a hanging pendulum, task: the cart's position     (r = 2, internal dynamics)
    trolley_crane   the shipped model (jaxctc.models), load task, NumPy flatness (r = (4, 2), tangential)
    planar_arm      the shipped model, tip task, joint-space dynamics in NumPy   (r = 2, fully actuated)
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import math
import pathlib
import platform
import sys
import time
from typing import Any, Callable, Optional

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from numpy.polynomial import Polynomial  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

import jaxctc  # noqa: E402
from jaxctc import Status  # noqa: E402

#: the methods' default tolerance (Discretization(rtol=0.01), DiscretizationCTC(rtol=0.01))
RTOL = 1e-2
#: the steps of the table (s)
STEPS = (16e-3, 4e-3, 1e-3, 0.25e-3)
#: horizon / move duration
HORIZON_FACTOR = 10.0
G = 9.81

# ------------------------------------------------------------------------------------------------
# The rest-to-rest move: a polynomial of degree 13 with zero derivatives 1..6 at both ends (C^6)


def _smoothstep_poly(k: int = 6) -> Polynomial:
    """s(tau) = tau^(k+1) sum_j C(k+j, j) (1 - tau)^j: s(0) = 0, s(1) = 1, s^(1..k) = 0 at both ends
    (degree 2k + 1)."""
    tau, one = Polynomial([0.0, 1.0]), Polynomial([1.0])
    s = sum(math.comb(k + j, j) * (one - tau) ** j for j in range(k + 1)) * tau ** (k + 1)
    return Polynomial(np.round(s.coef))  # integer coefficients


S13 = _smoothstep_poly(6)
_S13_COEF = tuple(float(c) for c in S13.coef)  # ascending powers


def _s13_jnp(tau):
    """S13 on [0, 1], clamped outside (JAX, for the servo-constraints)."""
    x = jnp.minimum(1.0, jnp.maximum(0.0, tau))
    out = _S13_COEF[-1]
    for c in _S13_COEF[-2::-1]:
        out = out * x + c
    return out


def move(t, ref):
    """p(t) = A s(t / T) for the servo-constraints (JAX); ref = {"A", "T"}."""
    return ref["A"] * _s13_jnp(t / ref["T"])


def move_np(t, A, T, k: int = 0, s: Polynomial = S13):
    """p^(k)(t) of A s(t / T) in NumPy (piecewise: 0 before, A after the move)."""
    t = np.asarray(t, float)
    tau = t / T
    inside = (tau > 0) & (tau < 1)
    out = A * s.deriv(k)(np.clip(tau, 0.0, 1.0)) / T**k if k else A * s(np.clip(tau, 0.0, 1.0))
    if k:
        out = np.where(inside, out, 0.0)
    return out


# ------------------------------------------------------------------------------------------------
# Problems


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """A reference problem: model, task, consistent start at rest, horizon and the exact inputs
    (NumPy, independent of jaxctc).  `amplitude` (l,): the move's amplitude per output (the scale of
    a controller's servo error); `fully_actuated`: n = m + l (FullyActuated applies); `tangential`:
    sigma_q N H is singular (Multipliers and LagrangeCTC must refuse); `relative_degree`: the
    largest relative degree of an input (derived by hand: 2 k for the input at the end of a chain of
    k cars; DiscretizationCTC must refuse above its `MAX_RELATIVE_DEGREE`)."""

    name: str
    title: str
    model: jaxctc.Model
    servo: jaxctc.ServoConstraint
    q0: Any
    qd0: Any
    T: float
    horizon: float
    amplitude: np.ndarray
    exact_u: Callable[[np.ndarray], np.ndarray]
    structure: str
    fully_actuated: bool = False
    tangential: bool = False
    relative_degree: int = 2


def _zero_forces(q, qd, t, p):
    return jnp.zeros_like(q)


def _sigma_first(q, t, ref):
    return q[:1] - move(t, ref)


def point_mass(m=2.0, A=0.2, T=0.5) -> Problem:
    """m x'' = u; task x = p(t): u = m p''."""
    model = jaxctc.Model(mass=jnp.array([[m]]), forces=_zero_forces, inputs=jnp.array([[1.0]]))
    servo = jaxctc.ServoConstraint(_sigma_first, {"A": jnp.asarray(A), "T": jnp.asarray(T)})

    def exact(ts):
        return (m * move_np(ts, A, T, 2))[:, None]

    return Problem("point_mass", "Point mass (r = 2, n = l = 1)", model, servo, jnp.zeros(1), jnp.zeros(1), T,
                   HORIZON_FACTOR * T, np.array([A]), exact, "relative degree 2, fully actuated", fully_actuated=True)


def _chain_forces(q, qd, t, p):
    """Springs (stiffness k, rest length d) between neighbouring cars: C = -(spring forces)."""
    stretch = q[1:] - q[:-1] - p["d"]
    f = p["k"] * stretch  # tension of each spring
    zero = jnp.zeros((1,), q.dtype)
    return -(jnp.concatenate([f, zero]) - jnp.concatenate([zero, f]))


def _chain(n_cars, m, k, d, A, T, name, title, structure):
    masses = np.full(n_cars, m, float)
    H = np.zeros((n_cars, 1))
    H[-1, 0] = 1.0
    model = jaxctc.Model(mass=jnp.diag(jnp.asarray(masses)), forces=_chain_forces, inputs=jnp.asarray(H),
                         params={"k": jnp.asarray(k), "d": jnp.asarray(d)})
    servo = jaxctc.ServoConstraint(_sigma_first, {"A": jnp.asarray(A), "T": jnp.asarray(T)})
    q0 = jnp.asarray(np.arange(n_cars) * d, float)

    def exact(ts):
        # flatness: x_{i+1} = x_i + d + (sum_{j <= i} m_j x_j'') / k, F = sum_j m_j x_j''; each car's
        # acceleration as a list of derivatives of p: X[i][j] = x_i^(j), j = 0..2 n_cars
        P = [move_np(ts, A, T, j) for j in range(2 * n_cars + 1)]
        X = [P]
        for i in range(1, n_cars):
            acc = [sum(masses[c] * X[c][j + 2] for c in range(i)) for j in range(2 * (n_cars - i) + 1)]
            X.append([X[i - 1][j] + (d if j == 0 else 0.0) + acc[j] / k for j in range(2 * (n_cars - i) + 1)])
        F = sum(masses[c] * X[c][2] for c in range(n_cars))
        return F[:, None]

    return Problem(name, title, model, servo, q0, jnp.zeros(n_cars), T, HORIZON_FACTOR * T, np.array([A]), exact,
                   structure, tangential=True, relative_degree=2 * n_cars)


def two_cars(m=1.0, k=100.0, d=0.5, A=0.1, T=0.5) -> Problem:
    """m1 x1'' = k (x2 - x1 - d), m2 x2'' = F - k (x2 - x1 - d); output x1 = p:
    x2 = p + d + m1 p'' / k, F = m1 p'' + m2 x2'' = (m1 + m2) p'' + m1 m2 p'''' / k."""
    return _chain(2, m, k, d, A, T, "two_cars", "Two-car chain (r = 4, tangential)",
                  "relative degree 4, flat, tangential (sigma_q N H = 0)")


def three_cars(m=1.0, k=100.0, d=0.5, A=0.1, T=0.5) -> Problem:
    """x2 = x1 + d + m1 x1''/k, x3 = x2 + d + (m1 x1'' + m2 x2'')/k, F = m1 x1'' + m2 x2'' + m3 x3''
    (needs p^(6))."""
    return _chain(3, m, k, d, A, T, "three_cars", "Three-car chain (r = 6, tangential)",
                  "relative degree 6, flat, tangential")


def _pend_forces(q, qd, t, p):
    return jnp.stack([jnp.zeros_like(q[0]), p["m"] * p["g"]])  # gravity, z up


def _pend_phi(q, t, p):
    return jnp.stack([q[0] ** 2 + q[1] ** 2 - p["L"] ** 2])


def _sigma_angle(q, t, ref):
    return jnp.stack([jnp.arctan2(q[0], -q[1])]) - move(t, ref)


def pendulum(m=1.0, L=0.5, A=0.3, T=0.5) -> Problem:
    """Point mass on a rod, natural coordinates (x, z), phi = x^2 + z^2 - L^2, horizontal force u;
    task theta = atan2(x, -z) = p(t): m L theta'' = -m g sin(theta) + u cos(theta)."""
    model = jaxctc.Model(mass=m * jnp.eye(2), forces=_pend_forces, inputs=jnp.array([[1.0], [0.0]]),
                         constraints=_pend_phi, params={"m": jnp.asarray(m), "g": jnp.asarray(G),
                                                        "L": jnp.asarray(L)})
    servo = jaxctc.ServoConstraint(_sigma_angle, {"A": jnp.asarray(A), "T": jnp.asarray(T)})

    def exact(ts):
        th, thdd = move_np(ts, A, T, 0), move_np(ts, A, T, 2)
        return ((m * L * thdd + m * G * np.sin(th)) / np.cos(th))[:, None]

    return Problem("pendulum", "Pendulum, natural coordinates (r = 2, fully actuated)", model, servo,
                   jnp.array([0.0, -L]), jnp.zeros(2), T, HORIZON_FACTOR * T, np.array([A]), exact,
                   "relative degree 2, n = m + l (fully actuated)", fully_actuated=True)


def _cartpend_forces(q, qd, t, p):
    return jnp.stack([jnp.zeros_like(q[0]), jnp.zeros_like(q[0]), p["m"] * p["g"]])


def _cartpend_phi(q, t, p):
    return jnp.stack([(q[1] - q[0]) ** 2 + q[2] ** 2 - p["L"] ** 2])


def cart_pendulum(Mc=2.0, m=0.5, L=0.5, A=0.1, T=0.5) -> Problem:
    """Cart (x_c) with a hanging pendulum (x_p, z_p), force on the cart, task x_c = p(t): the
    pendulum is the internal dynamics, theta'' = -(p'' cos(theta) + g sin(theta)) / L (from rest),
    F = M p'' + m (p'' + L theta'' cos(theta) - L theta'^2 sin(theta))."""
    model = jaxctc.Model(mass=jnp.diag(jnp.array([Mc, m, m])), forces=_cartpend_forces,
                         inputs=jnp.array([[1.0], [0.0], [0.0]]), constraints=_cartpend_phi,
                         params={"m": jnp.asarray(m), "g": jnp.asarray(G), "L": jnp.asarray(L)})
    servo = jaxctc.ServoConstraint(_sigma_first, {"A": jnp.asarray(A), "T": jnp.asarray(T)})
    horizon = HORIZON_FACTOR * T
    end = horizon * max(h / SAME_LENGTH_AS[h] for h in SAME_LENGTH_AS)  # the longest grid of the table

    def rhs(t, y):
        th, w = y
        return [w, -(move_np(t, A, T, 2) * np.cos(th) + G * np.sin(th)) / L]

    # the move and the rest separately (p'' is C^4 at T; the integrator need not step over it)
    segs = [solve_ivp(rhs, span, y0, method="DOP853", rtol=1e-12, atol=1e-12, dense_output=True)
            for span, y0 in [((0.0, T), [0.0, 0.0])]]
    segs.append(solve_ivp(rhs, (T, end * 1.001), segs[0].y[:, -1], method="DOP853", rtol=1e-12, atol=1e-12,
                          dense_output=True))

    def exact(ts):
        ts = np.asarray(ts, float)
        if ts.max() > end * 1.001:
            raise ValueError(f"cart_pendulum: the reference is integrated to {end:g} s, asked for {ts.max():g} s")
        y = np.where(ts <= T, segs[0].sol(np.minimum(ts, T)), segs[1].sol(np.maximum(ts, T)))
        th, w = y
        pdd = move_np(ts, A, T, 2)
        thdd = -(pdd * np.cos(th) + G * np.sin(th)) / L
        return (Mc * pdd + m * (pdd + L * thdd * np.cos(th) - L * w**2 * np.sin(th)))[:, None]

    exact.max_angle = float(max(np.max(np.abs(s.y[0])) for s in segs))
    return Problem("cart_pendulum", "Cart with a hanging pendulum (r = 2, internal dynamics)", model, servo,
                   jnp.array([0.0, 0.0, -L]), jnp.zeros(3), T, horizon, np.array([A]), exact,
                   "relative degree 2, orthogonal, internal dimension 2 (undamped swing)")


def _smoothstep9_poly() -> Polynomial:
    """The shipped models' rest-to-rest polynomial (jaxctc.models.smoothstep9), written out."""
    return Polynomial([0, 0, 0, 0, 0, 126.0, -420.0, 540.0, -315.0, 70.0])


def trolley_crane(T=1.5) -> Problem:
    """The shipped trolley crane, load task (x_p, z_p) = y(t).  Flatness (NumPy polynomials): the
    cable is parallel to y'' + g e_z, so x_t = x_p - z_p x_p'' / (z_p'' + g), T = m_p |y'' + g e_z|,
    F = M_t x_t'' + m_p x_p'' (x_t'' by the quotient rule on polynomials: needs y'''')."""
    ex = jaxctc.models.get("trolley_crane", T=T, t_final=HORIZON_FACTOR * T)
    prm = {k: float(v) for k, v in ex.model.params.items() if k in ("g", "m_trolley", "m_load")}
    g, Mt, mp = prm["g"], prm["m_trolley"], prm["m_load"]
    start = np.asarray(ex.servo.params["start"], float)
    target = np.asarray(ex.servo.params["target"], float)
    s9 = _smoothstep9_poly()
    tau = Polynomial([0.0, 1.0 / T])  # t -> t / T
    xp, zp = (Polynomial([start[i]]) + (target[i] - start[i]) * s9(tau) for i in range(2))
    N, D = zp * xp.deriv(2), zp.deriv(2) + g  # x_t = x_p - N / D on the move

    def exact(ts):
        ts = np.asarray(ts, float)
        tc = np.clip(ts, 0.0, T)
        inside = (ts > 0) & (ts < T)
        n0, n1, n2 = (N.deriv(j)(tc) for j in range(3))
        d0, d1, d2 = (D.deriv(j)(tc) for j in range(3))
        f2 = (n2 * d0**2 - 2 * n1 * d1 * d0 - n0 * d2 * d0 + 2 * n0 * d1**2) / d0**3  # (N / D)''
        ax = np.where(inside, xp.deriv(2)(tc), 0.0)
        az = np.where(inside, zp.deriv(2)(tc), 0.0)
        xt2 = ax - np.where(inside, f2, 0.0)
        return np.stack([Mt * xt2 + mp * ax, mp * np.sqrt(ax**2 + (az + g) ** 2)], axis=1)

    q0 = jnp.asarray([start[0], 0.0, start[0], start[1]])
    return Problem("trolley_crane", "Trolley crane, shipped model (r = (4, 2), tangential)", ex.model, ex.servo,
                   q0, jnp.zeros(4), T, HORIZON_FACTOR * T, np.abs(target - start), exact,
                   "relative degrees (4, 2), mixed: F reaches the load through the cable only", tangential=True,
                   relative_degree=4)


def planar_arm(T=1.0) -> Problem:
    """The shipped two-link arm (uniform bars m_i, L_i, J = m L^2 / 12, tip mass m_tip; torques tau1
    on link 1 from the ground, tau2 on link 2 from link 1), tip task.  Reference in absolute link
    angles phi_1, phi_2 (from +x towards +z): closed-form inverse kinematics of the tip path (elbow
    up), phi' = J^-1 p', phi'' = J^-1 (p'' - J' phi'), then the textbook two-link equations
        M11 phi1'' + M12 phi2'' + b L1 sin(phi1 - phi2) phi2'^2 + G1 = tau1 - tau2
        M12 phi1'' + M22 phi2'' - b L1 sin(phi1 - phi2) phi1'^2 + G2 = tau2
    with M11 = m1 L1^2 / 3 + (m2 + mt) L1^2, M22 = m2 L2^2 / 3 + mt L2^2, b = m2 L2 / 2 + mt L2,
    M12 = b L1 cos(phi1 - phi2), G1 = g cos(phi1) (m1 L1 / 2 + (m2 + mt) L1), G2 = g b cos(phi2)."""
    m1, m2, mt, L1, L2 = 2.0, 1.0, 0.5, 0.5, 0.4  # the shipped defaults (jaxctc.models.planar_arm)
    ex = jaxctc.models.get("planar_arm", m1=m1, m2=m2, m_tip=mt, L1=L1, L2=L2, g=G, T=T,
                           t_final=HORIZON_FACTOR * T)
    start = np.asarray(ex.servo.params["start"], float)
    target = np.asarray(ex.servo.params["target"], float)
    s9 = _smoothstep9_poly()

    def tip(ts, k):
        ts = np.asarray(ts, float)
        tau = np.clip(ts / T, 0.0, 1.0)
        inside = (ts > 0) & (ts < T)
        val = s9.deriv(k)(tau) / T**k if k else s9(tau)
        val = np.where(inside, val, 0.0) if k else val
        return (start if k == 0 else 0.0) + (target - start)[None, :] * val[:, None]

    def angles(P):
        x, z = P[:, 0], P[:, 1]
        c2 = (x**2 + z**2 - L1**2 - L2**2) / (2 * L1 * L2)  # cos of the relative angle
        rel = -np.arccos(np.clip(c2, -1.0, 1.0))  # elbow up: the elbow counterclockwise of base-tip
        ph1 = np.arctan2(z, x) - np.arctan2(L2 * np.sin(rel), L1 + L2 * np.cos(rel))
        return ph1, ph1 + rel

    def exact(ts):
        P, V, Acc = tip(ts, 0), tip(ts, 1), tip(ts, 2)
        ph1, ph2 = angles(P)
        J = np.stack([np.stack([-L1 * np.sin(ph1), -L2 * np.sin(ph2)], -1),
                      np.stack([L1 * np.cos(ph1), L2 * np.cos(ph2)], -1)], -2)  # d tip / d (phi1, phi2)
        w = np.linalg.solve(J, V[..., None])[..., 0]
        w1, w2 = w[:, 0], w[:, 1]
        Jd_w = np.stack([-L1 * np.cos(ph1) * w1**2 - L2 * np.cos(ph2) * w2**2,
                         -L1 * np.sin(ph1) * w1**2 - L2 * np.sin(ph2) * w2**2], -1)
        a = np.linalg.solve(J, (Acc - Jd_w)[..., None])[..., 0]
        a1, a2 = a[:, 0], a[:, 1]
        b = m2 * L2 / 2 + mt * L2
        M11, M22, M12 = m1 * L1**2 / 3 + (m2 + mt) * L1**2, m2 * L2**2 / 3 + mt * L2**2, b * L1 * np.cos(ph1 - ph2)
        s12 = np.sin(ph1 - ph2)
        Q1 = M11 * a1 + M12 * a2 + b * L1 * s12 * w2**2 + G * np.cos(ph1) * (m1 * L1 / 2 + (m2 + mt) * L1)
        Q2 = M12 * a1 + M22 * a2 - b * L1 * s12 * w1**2 + G * b * np.cos(ph2)
        return np.stack([Q1 + Q2, Q2], axis=1)  # tau2 = Q2, tau1 - tau2 = Q1

    ph1, _ = angles(start[None, :])
    elbow = L1 * np.array([np.cos(ph1[0]), np.sin(ph1[0])])
    q0 = jnp.asarray(np.concatenate([elbow, start]))
    return Problem("planar_arm", "Planar arm, shipped model (r = 2, fully actuated)", ex.model, ex.servo, q0,
                   jnp.zeros(4), T, HORIZON_FACTOR * T, np.abs(target - start), exact,
                   "relative degrees (2, 2), orthogonal, n = m + l (fully actuated)", fully_actuated=True)


#: the problems of the table, in its order
PROBLEMS: dict[str, Callable[[], Problem]] = {
    "point_mass": point_mass,
    "two_cars": two_cars,
    "three_cars": three_cars,
    "pendulum": pendulum,
    "cart_pendulum": cart_pendulum,
    "trolley_crane": trolley_crane,
    "planar_arm": planar_arm,
}

# ------------------------------------------------------------------------------------------------
# Methods and controllers


def _inverse(method_factory):
    return ("inverse", method_factory)


def _controller(factory):
    return ("controller", factory)


#: row name -> (kind, factory(problem, h)); the inverse-dynamics factories return a method object
#: (or None: inverse_dynamics' default), the controllers a Controller
METHODS: dict[str, tuple[str, Callable]] = {
    "Multipliers": _inverse(lambda p, h: jaxctc.Multipliers()),
    "Discretization (BE)": _inverse(lambda p, h: jaxctc.Discretization()),
    "Discretization (BDF2)": _inverse(lambda p, h: jaxctc.Discretization(scheme="bdf2")),
    "DerivativeArray": _inverse(lambda p, h: jaxctc.DerivativeArray()),
    "FullyActuated": _inverse(lambda p, h: jaxctc.FullyActuated()),
    "default (method=None)": _inverse(lambda p, h: None),
    "LagrangeCTC": _controller(lambda p, h: jaxctc.LagrangeCTC(p.model, p.servo)),
    "DiscretizationCTC": _controller(lambda p, h: jaxctc.DiscretizationCTC(p.model, p.servo, dt=h)),
    "DerivativeArrayCTC": _controller(lambda p, h: jaxctc.DerivativeArrayCTC.for_task(p.model, p.servo, p.q0, p.qd0,
                                                                                        0.0)),
}

# ------------------------------------------------------------------------------------------------
# One cell

_ABBREV = {"SUCCESS": "S", "NOT_CONVERGED": "NC", "SINGULAR": "SG", "TANGENTIAL": "TG", "INCONSISTENT": "IC",
           "NONFINITE": "NF", "ACCURACY_LOST": "AL", "DIVERGED": "DV"}


@dataclasses.dataclass
class Cell:
    """The calibration figures of one (problem, method, h).

    error: per sample, the true error (inverse dynamics: max_i |u_i - u_i^exact| / max |u_i^exact|;
    controllers: the larger of the tracking error, max_i |sigma_i| / amplitude_i over the sample's
    hold interval, and the input deviation max_i |u_i - u_i^exact(t_k)| / max |u_i^exact|);
    max_error its max.  silent_wrong: samples with status SUCCESS and error > rtol that are not a
    sampling lag; lag (controllers): such samples where the cell's errors above rtol shrink at first
    order in h (`LAG_RATIO`, against `lag_partner`; lag_ratio: (tracking, input) coarse over fine);
    false_alarms: samples not SUCCESS
    with error < rtol / 3; raises: any sample not SUCCESS (throw=True would raise);
    run_false_alarm: raises while every flagged sample's error is < rtol / 3 (it raises on false
    flags alone; in particular when every sample is within rtol / 3).  refused: the reason when
    the method declined the cell eagerly (an exception) or wholesale (every sample TANGENTIAL);
    not_applicable: the method does not apply (FullyActuated on an underactuated model).
    tracking, input_deviation (controllers): the largest of each over the run, for
    information.  ran: the method the default (method=None) chose; when: {"silent", "flagged",
    "false alarm": (count, first t, last t, max error)} of those samples; seconds: wall time of the
    run (compilation included)."""

    problem: str
    method: str
    h: float
    kind: str
    n: int = 0
    max_error: float = float("nan")
    silent_wrong: int = 0
    false_alarms: int = 0
    raises: bool = False
    run_false_alarm: bool = False
    status_mix: dict = dataclasses.field(default_factory=dict)
    refused: Optional[str] = None
    not_applicable: Optional[str] = None
    input_deviation: Optional[float] = None
    tracking: Optional[float] = None
    lag: int = 0
    lag_ratio: Optional[float] = None
    ran: Optional[str] = None
    when: dict = dataclasses.field(default_factory=dict)
    seconds: float = 0.0
    error: Any = dataclasses.field(default=None, repr=False)
    status: Any = dataclasses.field(default=None, repr=False)

    @property
    def calibrated(self) -> bool:
        """No silent-wrong sample and no run-level false alarm (a refusal is calibrated)."""
        return self.silent_wrong == 0 and not self.run_false_alarm

    @property
    def usable(self) -> bool:
        """Every sample SUCCESS and within rtol."""
        return self.refused is None and self.not_applicable is None and not self.raises and self.max_error <= RTOL

    def mix(self) -> str:
        return ", ".join(f"{_ABBREV.get(k, k)} {v}" for k, v in self.status_mix.items())


#: steps whose grid has as many samples as another step's (the horizon stretched accordingly,
#: so at least HORIZON_FACTOR T): runs of the same length share one compiled program, so the 16 ms
#: cell (horizon 40 T) costs no compilation after the 4 ms one (horizon 10 T)
SAME_LENGTH_AS = {16e-3: 4e-3}


def horizon_of(problem: Problem, h: float) -> float:
    """The horizon of the (problem, h) cell: problem.horizon (10 T), stretched for the steps of
    `SAME_LENGTH_AS` to the sample count of their partner step."""
    return problem.horizon * h / SAME_LENGTH_AS[h] if h in SAME_LENGTH_AS else problem.horizon


def grid(problem: Problem, h: float, horizon: Optional[float] = None) -> np.ndarray:
    horizon = horizon_of(problem, h) if horizon is None else horizon
    return np.arange(int(round(horizon / h)) + 1) * h


def _short_reason(e: BaseException) -> str:
    msg = str(e).split(". ")[0].split("\n")[0]
    if len(msg) > 240:
        msg = msg[:240].rsplit(" ", 1)[0] + " ..."
    return f"{type(e).__name__}: {msg}"


def _status_mix(status) -> dict:
    codes, counts = np.unique(np.asarray(status), return_counts=True)
    return {Status(int(c)).name: int(k) for c, k in zip(codes, counts)}


#: a controller cell's errors above rtol (tracking, input deviation) count as the sampling lag of
#: its zero-order hold, not as a silent-wrong answer, when each shrinks by at least this factor
#: from the coarser to the finer of h and its `lag_partner` (4x apart): first order in h, 4^0.8
LAG_RATIO = 4 ** 0.8


def _controller_errors(problem: Problem, tr, ue: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per sample of a closed loop: (tracking, input deviation): max_i |sigma_i| / amplitude_i over
    the hold interval [t_k, t_k+1], and max_i |u_i[k] - u_i^exact(t_k)| / max |u_i^exact|."""
    se = np.abs(np.asarray(tr.servo_error)) / problem.amplitude[None, :]
    se = np.where(np.isfinite(se), se, np.inf).max(axis=1)
    tracking = np.maximum(se, np.concatenate([se[1:], se[-1:]]))
    udev = np.max(np.abs(np.asarray(tr.u) - ue) / np.max(np.abs(ue), axis=0)[None, :], axis=1)
    return tracking, np.where(np.isfinite(udev), udev, np.inf)


def lag_partner(h: float) -> float:
    """The step a controller cell at h is compared with to tell a sampling lag: h / 4 for 16 ms (the
    same compiled program), 4 h otherwise (fewer samples than the cell)."""
    return h / 4 if h >= 16e-3 else 4 * h


#: statuses of a run that went unstable: no lag there
_RUNAWAY = (Status.DIVERGED, Status.NONFINITE)


def _partner_errors(problem: Problem, method: str, h: float) -> tuple[float, float]:
    """(max tracking, max input deviation) of the same controller at step h on its standard grid
    (inf where that run went unstable)."""
    kind, factory = METHODS[method]
    ts = grid(problem, h)
    tr = jaxctc.closed_loop(problem.model, factory(problem, h), problem.q0, problem.qd0, jnp.asarray(ts), throw=False)
    if np.isin(np.asarray(tr.status), _RUNAWAY).any():
        return math.inf, math.inf
    tracking, udev = _controller_errors(problem, tr, problem.exact_u(ts))
    return float(np.max(tracking)), float(np.max(udev))


def run_cell(problem: Problem, method: str, h: float, *, horizon: Optional[float] = None, rtol: float = RTOL) -> Cell:
    """Run `method` (a key of `METHODS`) on `problem` at step h and return its `Cell`."""
    kind, factory = METHODS[method]
    cell = Cell(problem.name, method, h, kind)
    if method == "FullyActuated" and not problem.fully_actuated:
        cell.not_applicable = "underactuated (n > m + l)"
        return cell
    ts = grid(problem, h, horizon)
    cell.n = len(ts)
    ue = problem.exact_u(ts)
    peak = np.max(np.abs(ue), axis=0)
    t0 = time.perf_counter()
    try:
        obj = factory(problem, h)
        if kind == "inverse":
            tr = jaxctc.inverse_dynamics(problem.model, problem.servo, jnp.asarray(ts), problem.q0, problem.qd0,
                                         method=obj, throw=False)
        else:
            tr = jaxctc.closed_loop(problem.model, obj, problem.q0, problem.qd0, jnp.asarray(ts), throw=False)
        status = np.asarray(tr.status)
        u = np.asarray(tr.u)
    except (ValueError, jaxctc.SolverError) as e:  # an eager refusal (a TypeError is a bug: raised)
        cell.refused = _short_reason(e)
        cell.seconds = time.perf_counter() - t0
        return cell
    cell.seconds = time.perf_counter() - t0
    if kind == "inverse" and obj is None:
        cell.ran = str(tr.stats.get("method", "Discretization"))  # the method the default chose
    if kind == "inverse":
        err = np.max(np.abs(u - ue) / peak[None, :], axis=1)
        err = np.where(np.isfinite(err), err, np.inf)
    else:
        tracking, udev = _controller_errors(problem, tr, ue)
        err = np.maximum(tracking, udev)
        cell.tracking, cell.input_deviation = float(np.max(tracking)), float(np.max(udev))
    ok = status == Status.SUCCESS
    cell.error, cell.status = err, status
    cell.max_error = float(np.max(err))
    silent = ok & (err > rtol)
    if kind == "controller" and silent.any() and not np.isin(status, _RUNAWAY).any():
        # a sampling lag, not a wrong answer, where both errors over rtol shrink at first order in h
        hp = lag_partner(h)
        pt, pu = _partner_errors(problem, method, hp)
        mine = np.array([cell.tracking, cell.input_deviation])
        partner = np.array([pt, pu])
        ratios = mine / partner if hp < h else partner / mine  # coarse over fine: 4 at first order
        cell.lag_ratio = tuple(float(r) for r in ratios)
        if all(r >= LAG_RATIO for r, e in zip(ratios, mine) if e > rtol):
            lag = silent
            cell.lag = int(lag.sum())
            silent = silent & ~lag
            ix = np.flatnonzero(lag)
            cell.when["lag"] = (cell.lag, float(ts[ix[0]]), float(ts[ix[-1]]), float(np.max(err[ix])))
    cell.silent_wrong = int(np.sum(silent))
    cell.false_alarms = int(np.sum(~ok & (err < rtol / 3)))
    cell.raises = bool(np.any(~ok))
    cell.run_false_alarm = cell.raises and bool(np.all(err[~ok] < rtol / 3))  # it raises on false flags alone
    for name, sel in (("silent", silent), ("flagged", ~ok), ("false alarm", ~ok & (err < rtol / 3))):
        if sel.any():
            ix = np.flatnonzero(sel)
            cell.when[name] = (int(sel.sum()), float(ts[ix[0]]), float(ts[ix[-1]]), float(np.max(err[ix])))
    cell.status_mix = _status_mix(status)
    if not ok.any() and status[0] == Status.TANGENTIAL:
        rest = sorted(set(cell.status_mix) - {"TANGENTIAL"})
        cell.refused = ("TANGENTIAL at the start (sigma_q N H singular: acceleration-level CTC impossible)"
                        + (f", no sample SUCCESS (then {', '.join(rest)})" if rest else ", at every sample"))
    return cell


# ------------------------------------------------------------------------------------------------
# The table


def _fmt_h(h):
    return f"{h * 1e3:g} ms"


def cell_text(c: Cell) -> str:
    if c.not_applicable:
        return "n/a"
    if c.refused:
        return "refused" + (f" · {c.mix()}" if c.status_mix else "")
    err = "inf" if not np.isfinite(c.max_error) else f"{c.max_error:.1e}"
    mark = "" if c.calibrated else " **✗**"
    text = (f"{c.ran}: " if c.ran else "") + f"{err} · {c.silent_wrong} · {c.false_alarms} · {c.mix()}"
    if c.run_false_alarm:
        text += " · **run FA**"
    if c.tracking is not None:
        text += f" · track {c.tracking:.0e}" + (f" · lag {c.lag}" if c.lag else "")
    return text + mark


def row_causes(row) -> list:
    """Per cell of a row (steps in decreasing order), the cause of an inverse-dynamics cell's error
    above rtol where ACCURACY_LOST flags it, from how the true error moves with h: "round-off"
    where it is larger than at a larger step of the same row (it grows as h shrinks: the
    numerically differentiated task's round-off), "truncation" otherwise (it shrinks with h).
    None for other cells."""
    out = []
    for i, c in enumerate(row):
        if c is None or c.kind != "inverse" or "ACCURACY_LOST" not in c.status_mix or not c.max_error > RTOL:
            out.append(None)
            continue
        larger = [r.max_error for r in row[:i] if r is not None and r.status_mix and np.isfinite(r.max_error)]
        out.append("round-off" if larger and c.max_error > min(larger) else "truncation")
    return out


_WHY = {
    "round-off": "the error grows as h shrinks: the task is differentiated r times numerically and the round-off, "
                 "amplified about 2^r / h^r, exceeds rtol",
    "truncation": "the error shrinks with h: the scheme's truncation error exceeds rtol at this step",
}


def _flag_reason(c: Cell, cause: Optional[str]) -> str:
    if cause in _WHY:
        return _WHY[cause]
    names = [k for k in c.status_mix if k != "SUCCESS"]
    return "; ".join(f"{k}: {Status[k].explanation.split(';')[0].split(' (')[0]}" for k in names)


def _span(t0, t1) -> str:
    return f"{t0:.3g} s" if t0 == t1 else f"{t0:.3g}..{t1:.3g} s"


def row_notes(method: str, row, causes) -> list[str]:
    """The notes of one row: each cell that is not calibrated (silent wrong, run-level false
    alarm), and, grouped by reason, the cells that are calibrated but not usable (true error above
    rtol, every such sample flagged: the method cannot be calibrated to rtol there and says so)."""
    notes, flagged = [], collections.OrderedDict()
    for c, cause in zip(row, causes):
        if c is None or c.not_applicable or c.refused:
            continue
        where = f"{method} at {_fmt_h(c.h)}"
        nflag = c.n - c.status_mix.get("SUCCESS", 0)
        if c.silent_wrong:
            n, t0, t1, e = c.when.get("silent", (c.silent_wrong, math.nan, math.nan, c.max_error))
            notes.append(f"{where}: **NOT CALIBRATED**: {c.silent_wrong} of {c.n} samples say SUCCESS with a true "
                         f"error above rtol (up to {e:.1e} there, at t = {_span(t0, t1)}).")
        if c.run_false_alarm:
            n, t0, t1, e = c.when.get("flagged", (nflag, math.nan, math.nan, c.max_error))
            notes.append(f"{where}: **NOT CALIBRATED**: run-level false alarm: {nflag} "
                         f"{'sample is' if nflag == 1 else 'samples are'} flagged ({c.mix()}, at t = {_span(t0, t1)}), "
                         f"every one within rtol/3 (up to {e:.1e}; run max {c.max_error:.1e}).")
        if c.calibrated and c.raises and c.max_error > RTOL:
            flagged.setdefault(_flag_reason(c, cause), []).append(
                f"{_fmt_h(c.h)} (true error {c.max_error:.1e}, {nflag} of {c.n} flagged)")
    lagging = [c for c in row if c is not None and c.lag]
    if lagging:
        cells_ = ", ".join(f"{_fmt_h(c.h)} ({c.lag} of {c.n}, up to {c.when['lag'][3]:.1e}; x{min(c.lag_ratio):.1f} "
                           f"from {_fmt_h(max(c.h, lag_partner(c.h)))} to {_fmt_h(min(c.h, lag_partner(c.h)))})"
                           for c in lagging)
        notes.append(f"{method}: sampling lag at {cells_}: SUCCESS samples whose tracking or input deviation exceeds "
                     "rtol, both shrinking at first order in h: the zero-order hold of a consistent sampled "
                     "controller, not a wrong input (a status certifies the input's computation, "
                     "not the tracking of a loop sampled this coarsely: choose a shorter sample time).")
    for why, where in flagged.items():
        notes.append(f"{method}: cannot be calibrated to rtol at {', '.join(where)}; every sample above rtol is "
                     f"flagged (a correct answer: not usable there): {why}.")
    return notes


COLUMNS_TEXT = f"""\
**Reading a cell.** `true error · silent wrong · false alarms · status mix` (controllers add
`track` and `lag`), rtol = {RTOL:g} (the methods' default).

* *true error*: the largest error over the grid, against the exact answer computed in NumPy/SciPy
  (independent of jaxctc).  Inverse dynamics: max_i |u_i[k] - u_i^exact(t_k)| / max_t |u_i^exact|
  (u[k] is the input acting at t_k).  Controllers (closed loop against the exact plant = the same
  model): the larger of the *input deviation* max_i |u_i[k] - u_i^exact(t_k)| / max |u_i^exact|
  and the *tracking error*, the servo error relative to the move's amplitude,
  max_i |sigma_i| / amplitude_i, over the sample's hold interval (at t_k and t_k+1); *track*: the
  largest tracking error alone.
* *lag* (controllers): SUCCESS samples whose true error exceeds rtol while both the tracking
  error and the input deviation of the run, where above rtol, shrink by at least 4^0.8 = 3.0
  between this step and its partner 4x apart (16 ms with 4 ms, otherwise h with 4 h), i.e. at
  first order in h, in a run that stays bounded: the lag of the zero-order hold of a consistent
  sampled controller, whose feedback reacts to the state it measures.  A controller's status
  certifies the input computed at the measured state; it does not certify the tracking of a loop
  sampled too coarsely for rtol (that is in `Trajectory.servo_error` at every sample).  Lag
  samples are not counted as silent wrong; the notes list them.
* *silent wrong*: samples whose status is SUCCESS while their true error exceeds rtol.  Must be 0:
  a cell with a silent-wrong sample is marked **✗**.
* *false alarms*: samples flagged (not SUCCESS) while their true error is below rtol / 3.  The
  target is 0 at run level: **run FA** marks a run that would raise with `throw=True` on false
  flags alone, every flagged sample being within rtol / 3 (as when every sample is; also **✗**).
* *status mix*: samples per `jaxctc.Status`: S SUCCESS, NC NOT_CONVERGED, SG SINGULAR,
  TG TANGENTIAL, IC INCONSISTENT, NF NONFINITE, AL ACCURACY_LOST, DV DIVERGED.
* *refused*: the method declined eagerly (an exception, e.g. `LagrangeCTC` on a tangential task,
  `DiscretizationCTC` on an input of relative degree above 4) or
  said TANGENTIAL at the start and SUCCESS nowhere (`Multipliers` on a tangential task): a correct
  answer, not a silent one.  *n/a*: `FullyActuated` on an underactuated model.

A cell can be calibrated and still useless: when the true error exceeds rtol but every such
sample is flagged, the status is right (the method cannot deliver the accuracy there and says
so); the notes under each table say why.  A method is trustworthy in a cell when it is
calibrated: where it says SUCCESS the answer is within rtol.
"""


def problem_section(problem: Problem, cells: dict, steps) -> list[str]:
    lines = [f"### {problem.title}", "", f"`{problem.name}`: {problem.structure}.  Move T = {problem.T:g} s; "
             "horizon (samples): " + ", ".join(
                 f"{_fmt_h(h)}: {horizon_of(problem, h):g} s ({len(grid(problem, h))})" for h in steps) + ".", ""]
    doc = PROBLEM_NOTES.get(problem.name)
    if doc:
        lines += [doc, ""]
    lines += ["| method | " + " | ".join(_fmt_h(h) for h in steps) + " |", "|---|" + "---|" * len(steps)]
    notes = []
    for method in METHODS:
        row = [cells.get((problem.name, method, h)) for h in steps]
        if all(c is None for c in row):
            continue
        if all(c is not None and c.not_applicable for c in row):
            continue
        lines.append(f"| {method} | " + " | ".join("" if c is None else cell_text(c) for c in row) + " |")
        if method == "default (method=None)":
            chosen = {c.ran for c in row if c is not None and c.ran}
            same = len(chosen) == 1 and all(
                c is None or (o is not None and o.max_error == c.max_error and o.status_mix == c.status_mix)
                for c, o in ((c, cells.get((problem.name, next(iter(chosen)), c.h)) if c is not None else None)
                             for c in row))
            if same:
                notes.append(f"default (method=None): `inverse_dynamics` chooses {next(iter(chosen))}() here; its "
                             "figures are that row's.")
                continue
        refused = [c for c in row if c is not None and c.refused]
        if refused:
            where = "every step" if len(refused) == len([c for c in row if c is not None]) else ", ".join(
                _fmt_h(c.h) for c in refused)
            notes.append(f"{method}: refused at {where} ({refused[0].refused}); a correct answer.")
        notes += row_notes(method, row, row_causes(row))
    if notes:
        lines += [""] + [f"* {n}" for n in notes]
    return lines + [""]


PROBLEM_NOTES = {
    "point_mass": "m x'' = u with m = 2 kg, task x = p(t) (A = 0.2 m): u = m p''.",
    "two_cars": "m1 = m2 = 1 kg, spring k = 100 N/m, rest length d = 0.5 m, force F on car 2, output x1 = p "
                "(A = 0.1 m): m1 x1'' = k (x2 - x1 - d) gives x2 = p + d + m1 p''/k, and F = m1 x1'' + m2 x2''.",
    "three_cars": "Three 1 kg cars, two springs (k = 100 N/m, d = 0.5 m), force on car 3, output x1 = p "
                  "(A = 0.1 m): x2 = x1 + d + m1 x1''/k, x3 = x2 + d + (m1 x1'' + m2 x2'')/k, "
                  "F = m1 x1'' + m2 x2'' + m3 x3'' (needs p^(6)).",
    "pendulum": "Point mass m = 1 kg on a rod L = 0.5 m, q = (x, z), phi = x^2 + z^2 - L^2, horizontal force u; "
                "task theta = atan2(x, -z) = p(t) (A = 0.3 rad): u = (m L theta'' + m g sin theta) / cos theta.",
    "cart_pendulum": "Cart M = 2 kg with a pendulum (m = 0.5 kg, L = 0.5 m) in natural coordinates "
                     "q = (x_c, x_p, z_p), force on the cart, task x_c = p(t) (A = 0.1 m).  Internal dynamics "
                     "theta'' = -(p'' cos theta + g sin theta)/L from rest, integrated by SciPy (DOP853, "
                     "rtol = atol = 1e-12); F = M p'' + m (p'' + L theta'' cos theta - L theta'^2 sin theta).  "
                     "The pendulum swings on, undamped, after the move: the exact input keeps oscillating.",
    "trolley_crane": "`jaxctc.models.get(\"trolley_crane\", T=1.5)`; load (x_p, z_p) = y(t) from (0, -1) to "
                     "(1, -0.6) m.  Flatness in NumPy: x_t = x_p - z_p x_p''/(z_p'' + g), tension "
                     "m_p |y'' + g e_z|, F = M_t x_t'' + m_p x_p''.",
    "planar_arm": "`jaxctc.models.get(\"planar_arm\", T=1.0)`; tip from (0.6, 0.1) to (0.3, 0.5) m.  "
                  "Reference in absolute link angles: inverse kinematics (elbow up), phi' = J^-1 p', "
                  "phi'' = J^-1 (p'' - J' phi'), and the two-link equations (uniform bars, J = m L^2/12, "
                  "tip mass) for tau2 and tau1 - tau2.",
}


#: problems whose 1 ms and 0.25 ms cells are in the test suite (tests/test_calibration.py): cheap
#: ones (a few thousand samples, n <= 2); the suite has every problem at 16 and 4 ms
SUITE_SHORT = ("point_mass", "two_cars")


def suite_cells():
    """(problem, method, h) of the fast subset asserted by tests/test_calibration.py: every problem
    and method at 16 and 4 ms (long horizon), plus 1 and 0.25 ms on `SUITE_SHORT`; without the
    cells where FullyActuated does not apply and without the default row (it runs one of the
    other rows' methods with its default options)."""
    fully = {"point_mass", "pendulum", "planar_arm"}  # the fully actuated problems (n = m + l)
    for problem in PROBLEMS:
        for method in METHODS:
            if (method == "FullyActuated" and problem not in fully) or method == "default (method=None)":
                continue
            for h in STEPS if problem in SUITE_SHORT else STEPS[:2]:
                yield problem, method, h


def known_failures(cells: dict) -> dict:
    """{(problem, method, h): reason} for the suite's cells that are not calibrated in `cells`
    (the strict xfails of tests/test_calibration.py), the reason naming the measured figures."""
    out = {}
    for key in suite_cells():
        c = cells.get(key)
        if c is None or c.calibrated:
            continue
        parts = []
        if c.silent_wrong:
            n, t0, t1, e = c.when["silent"]
            parts.append(f"{n} of {c.n} samples SUCCESS with a true error above rtol (up to {e:.1e}, "
                         f"t = {t0:.3g}..{t1:.3g} s)")
        if c.run_false_alarm:
            n, t0, t1, e = c.when["flagged"]
            parts.append(f"run-level false alarm: {n} of {c.n} flagged ({c.mix()}, t = {t0:.3g}..{t1:.3g} s) "
                         f"every flagged sample within rtol/3 (up to {e:.1e}; run max {c.max_error:.1e})")
        out[key] = f"{c.method} at {_fmt_h(c.h)} on {c.problem}: " + "; ".join(parts)
    return out


def reference_checks(names, log=print) -> list[str]:
    """Checks of the references themselves (not of the methods): each exact input, applied open loop
    to its model (`jaxctc.simulate`, RK4 at 0.1 ms, the input at each interval's midpoint), must
    realise the task over the move and a little after it; and the trolley crane's NumPy flatness
    must equal the shipped closed form (`jaxctc.models.trolley_crane.exact_inputs`, JAX autodiff)."""
    lines = []
    for name in names:
        p = PROBLEMS[name]()
        h = 1e-4
        ts = np.arange(int(round(1.5 * p.T / h)) + 1) * h
        tr = jaxctc.simulate(p.model, p.q0, p.qd0, jnp.asarray(ts), jnp.asarray(p.exact_u(ts + h / 2)), servo=p.servo,
                             throw=False)
        e = float(np.max(np.abs(np.asarray(tr.servo_error)) / p.amplitude))
        lines.append(f"`{name}`: the exact input applied open loop realises the task to {e:.1e} of the amplitude "
                     f"over 1.5 T.")
        if name == "cart_pendulum":
            lines[-1] += f"  Largest pendulum angle {np.degrees(p.exact_u.max_angle):.1f} deg."
        if name == "trolley_crane":
            ex = jaxctc.models.get("trolley_crane", T=p.T, t_final=p.horizon)
            tt = np.linspace(0.0, 1.2 * p.T, 241)
            shipped = np.asarray(jax.vmap(lambda t: ex.extras["exact_inputs"](t, ex.model.params, ex.servo.params))(
                jnp.asarray(tt)))
            d = float(np.max(np.abs(p.exact_u(tt) - shipped) / np.abs(shipped).max(axis=0)))
            lines[-1] += f"  NumPy flatness vs the shipped closed form: {d:.1e} (relative to the peaks)."
        if log is not None:
            log(lines[-1])
    return lines


def run_all(problems, methods, steps, log=print) -> dict:
    cells = {}
    for pname in problems:
        problem = PROBLEMS[pname]() if isinstance(pname, str) else pname
        for method in methods:
            for h in steps:
                c = run_cell(problem, method, h)
                cells[(problem.name, method, h)] = c
                if log is not None:
                    log(f"{problem.name:14s} {method:22s} {_fmt_h(h):>8s} {c.seconds:7.2f} s  {cell_text(c)}"
                        + (f"  [{c.refused}]" if c.refused else ""))
    return cells


def source_revision() -> Optional[str]:
    """The git commit of jaxctc's source and whether jaxctc/ had uncommitted changes (None outside
    a git checkout)."""
    import subprocess

    root = pathlib.Path(jaxctc.__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "jaxctc"], cwd=root, capture_output=True,
                               text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return f"git {head}" + (" with uncommitted changes in jaxctc/" if dirty else "")


def glance_mark(c: Optional[Cell]) -> str:
    if c is None:
        return " "
    if c.not_applicable or c.refused:
        return "–"
    if not c.calibrated:
        return "✗"
    if c.usable:
        return "✓"
    return "≈" if c.lag and c.raises is False else "⚑"


def glance(problems, cells: dict, steps) -> list[str]:
    """The overview: per method and problem one mark per step."""
    lines = ["## At a glance", "",
             f"One mark per step ({', '.join(_fmt_h(h) for h in steps)}): **✓** trustworthy and accurate (every "
             "sample SUCCESS and within rtol); **⚑** trustworthy, with flags (SUCCESS only where the answer is "
             "within rtol; flagged samples are inaccurate, or harmless false alarms); **≈** a controller sampled too "
             "coarsely for rtol (no flag, a sampling lag: its errors above rtol shrink at first order in h); "
             "**✗** not calibrated (a "
             "silent-wrong sample, or a run-level false alarm); **–** refused (a correct answer) or not applicable.",
             "", "| method | " + " | ".join(f"`{p.name}`" for p in problems) + " |", "|---|" + "---|" * len(problems)]
    for method in METHODS:
        marks = ["".join(glance_mark(cells.get((p.name, method, h))) for h in steps) for p in problems]
        if all(not m.strip() for m in marks):
            continue
        lines.append(f"| {method} | " + " | ".join(f"`{m}`" for m in marks) + " |")
    return lines + [""]


def report(cells: dict, steps, *, seconds: float, quick: bool, checks=(), revision: Optional[str] = None) -> str:
    problems = [PROBLEMS[name]() for name in PROBLEMS if any(k[0] == name for k in cells)]
    bad = [c for c in cells.values() if not c.calibrated]
    lines = [
        "# Calibration table",
        "",
        "Where each inverse-dynamics method and controller is trustworthy: a status is *calibrated* when "
        "SUCCESS holds exactly where the answer is right.  Written by `python docs/calibration.py"
        + (" --quick" if quick else "") + "` (issue 33); the fast subset is asserted by "
        "`tests/test_calibration.py`.  Every problem starts at rest, makes one rest-to-rest move of duration T "
        f"and rests for {HORIZON_FACTOR - 1:g} T (horizon {HORIZON_FACTOR:g} T; at 16 ms the horizon is four "
        "times as long, 40 T, so that its grid has the 4 ms grid's length and both share one compiled program); "
        "the move is "
        "p(t) = A s(t/T) with s the degree-13 polynomial with zero derivatives 1..6 at both ends (the shipped "
        "models keep their own degree-9 move).  The exact inputs are computed independently in NumPy "
        "(numpy.polynomial for the derivatives of the task, SciPy for the internal dynamics).",
        "",
        COLUMNS_TEXT,
        f"Summary: {len(cells)} cells, {sum(1 for c in cells.values() if c.calibrated)} calibrated, "
        f"{len(bad)} not calibrated (**✗**: "
        f"{sum(1 for c in bad if c.silent_wrong)} with silent-wrong samples, "
        f"{sum(1 for c in bad if c.run_false_alarm)} run-level false alarms).",
        "",
    ]
    lines += glance(problems, cells, steps)
    for p in problems:
        lines += problem_section(p, cells, steps)
    if checks:
        lines += ["## Checks of the references", ""] + [f"* {c}" for c in checks] + [""]
    lines += [
        "## How this table was made",
        "",
        f"`python docs/calibration.py{' --quick' if quick else ''}`: {len(cells)} cells in {seconds / 60:.1f} min on "
        f"{platform.machine()} ({platform.python_version()}, jax {jax.__version__}, CPU), jaxctc "
        f"{jaxctc.__version__}" + (f", source {revision}" if revision else "") + ".",
        "",
    ]
    return "\n".join(lines)


def print_known(cells: dict) -> None:
    print("KNOWN = {")
    for (problem, method, h), reason in known_failures(cells).items():
        print(f"    ({problem!r}, {method!r}, {h!r}):\n        {reason!r},")
    print("}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="h = 16 and 4 ms only")
    ap.add_argument("--out", default=str(pathlib.Path(__file__).with_name("calibration.md")))
    ap.add_argument("--problems", nargs="*", default=list(PROBLEMS))
    ap.add_argument("--methods", nargs="*", default=list(METHODS))
    ap.add_argument("--save", help="also store the figures (JSON) here, for --render")
    ap.add_argument("--render", help="write the page from figures stored by --save, running nothing")
    ap.add_argument("--known", action="store_true",
                    help="print the test suite's xfail table (KNOWN of tests/test_calibration.py) from the figures")
    args = ap.parse_args(argv)
    steps = STEPS[:2] if args.quick else STEPS
    if args.render:
        import json

        data = json.loads(pathlib.Path(args.render).read_text())
        fields = {f.name for f in dataclasses.fields(Cell)}
        cells = {(c["problem"], c["method"], c["h"]): Cell(**{k: v for k, v in c.items() if k in fields})
                 for c in data["cells"]}
        steps = tuple(data["steps"])
        if args.known:
            print_known(cells)
            return cells
        text = report(cells, steps, seconds=data["seconds"], quick=data["quick"], checks=data["checks"],
                      revision=data.get("revision"))
        pathlib.Path(args.out).write_text(text, encoding="utf-8")
        print(f"wrote {args.out} from {args.render}")
        return cells
    revision = source_revision()
    t0 = time.perf_counter()
    log = lambda s: print(s, flush=True)  # noqa: E731
    checks = reference_checks(args.problems, log=log)
    cells = run_all(args.problems, args.methods, steps, log=log)
    seconds = time.perf_counter() - t0
    if args.save:
        import json

        rows = [{f.name: getattr(c, f.name) for f in dataclasses.fields(Cell) if f.name not in ("error", "status")}
                for c in cells.values()]
        pathlib.Path(args.save).write_text(json.dumps(dict(cells=rows, steps=list(steps), seconds=seconds,
                                                           quick=args.quick, checks=checks, revision=revision),
                                                      default=float))
    text = report(cells, steps, seconds=seconds, quick=args.quick, checks=checks, revision=revision)
    if args.known:
        print_known(cells)
    pathlib.Path(args.out).write_text(text, encoding="utf-8")
    print(f"wrote {args.out} ({len(cells)} cells, {seconds:.0f} s)")
    return cells


if __name__ == "__main__":
    main(sys.argv[1:])
