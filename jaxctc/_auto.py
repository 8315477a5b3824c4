"""The one rule that picks a task's inverse-dynamics method and controller from its structure
(`task_structure`; docs/theory.md, section 4 (choosing a method) and section 8), shared by
`inverse_dynamics` without ``method=``, `auto_controller` and the command line's
``--controller auto`` (and, on a model's stored structure, by ``jaxctc models``).

The rule, at a concrete start (q0, qd0, t0):

    zero dynamics non-minimum phase     ValueError naming the unstable eigenvalue (causal
                                        inversion diverges; it points to jaxctc.stable_inversion)
    orthogonal, fully actuated n = m + l   FullyActuated()   / LagrangeCTC
    orthogonal (all r_i = 2, regular)      Multipliers()     / LagrangeCTC
    tangential or mixed (some r_i > 2)     DerivativeArray() / DerivativeArrayCTC

Marginal zero dynamics (on the imaginary axis, e.g. an undamped load swing) do not stop the
choice; the reason says so.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from . import _checks as checks, _config
from ._model import validate_servo
from ._structure import TaskStructure, _fmt, task_structure

__all__ = ["rule", "choose", "auto_controller", "CLI_NAMES"]

#: the command line's names (``--controller``, `jaxctc._cli._common.controller_class`) of the
#: controllers the rule picks
CLI_NAMES = {"LagrangeCTC": "lagrange", "DerivativeArrayCTC": "derivative_array"}


def rule(realisation: str, relative_degree, *, fully_actuated: bool = False) -> tuple[str, str, str]:
    """The rule on the realisation alone (all that a model's stored structure holds; no
    compilation): (method class name, controller class name, reason)."""
    rd = tuple(int(r) for r in relative_degree)
    if realisation == "orthogonal":
        why = f"orthogonal realisation, relative degrees {rd}: acceleration-level CTC applies"
        if fully_actuated:
            return ("FullyActuated", "LagrangeCTC",
                    why + "; fully actuated (n = m + l): [phi; sigma](q, t) = 0 gives q(t) without integrating")
        return "Multipliers", "LagrangeCTC", why
    if realisation in ("tangential", "mixed"):
        return ("DerivativeArray", "DerivativeArrayCTC",
                f"{realisation} realisation, relative degrees {rd}: sigma_q N H is singular, LagrangeCTC "
                "cannot produce the input")
    raise ValueError(f"unknown realisation {realisation!r}; expected 'orthogonal', 'tangential' or 'mixed'")


def _phase_clause(st: TaskStructure) -> str:
    ev = st.zero_dynamics_eigenvalues
    if st.phase is None:
        return "zero dynamics not computed (decoupling matrix of the linearisation singular)"
    if st.phase == "none":
        return "no zero dynamics"
    if st.phase == "marginal":
        return (f"zero dynamics marginal (eigenvalues [{_fmt(ev)}] 1/s on the imaginary axis: an undamped "
                "internal motion that the inversion does not damp)")
    return f"zero dynamics minimum phase (eigenvalues [{_fmt(ev)}] 1/s)"


def _require_concrete(where: str, *trees) -> None:
    leaves = jax.tree_util.tree_leaves(trees)
    if _config.staging() or any(isinstance(x, jax.core.Tracer) for x in leaves):
        raise ValueError(
            f"{where}: the automatic choice reads jaxctc.task_structure at the concrete start, but the "
            "arguments are traced (jax.jit / vmap / grad); pass the method explicitly, e.g. "
            "method=jaxctc.Multipliers() (orthogonal task), jaxctc.DerivativeArray() (tangential or mixed) or "
            "jaxctc.FullyActuated() (n = m + l); the automatic choice outside the transformation is recorded "
            "in traj.stats['method'] and traj.stats['method_reason']")


def _choose(model, servo, q0, qd0, t0, where: str):
    """`choose` plus the `TaskStructure` it read."""
    from ._method.derivative_array import DerivativeArray, DerivativeArrayCTC
    from ._method.fully_actuated import FullyActuated
    from ._method.multipliers import LagrangeCTC, Multipliers

    _require_concrete(where, model, servo, q0, qd0, t0)
    q0, qd0 = checks.state(model, q0, qd0, where)
    dims = model.dims(q0)
    validate_servo(servo, q0, dims, where)
    try:
        st = task_structure(model, servo, q0, qd0, t0)
    except ValueError as e:
        raise ValueError(f"{where}: no method can be chosen: {e}") from e
    if st.phase == "non-minimum":
        ev = st.unstable_eigenvalues
        top = ev[int(np.argmax(ev.real))]
        raise ValueError(
            f"{where}: the task is non-minimum phase at the start: its zero dynamics (the internal motion "
            f"with sigma = 0) have the unstable eigenvalue {_fmt([top])} 1/s (largest real part; unstable: "
            f"[{_fmt(ev)}]), so causal inversion (inverse dynamics by any method, computed torque control) "
            f"integrates an internal motion growing like exp({top.real:.4g} t) and diverges. Use stable "
            f"(non-causal) inversion, jaxctc.stable_inversion(model, servo, ts, q0, qd0, preview=...), which "
            f"solves the whole move as one boundary-value problem (the input acts before the output moves), "
            f"or change the task (output) to one whose zero dynamics are stable (jaxctc.task_structure; "
            f"docs/theory.md, section 8 and \"Stable inversion\")")
    method, ctrl, why = rule(st.realisation, st.relative_degree, fully_actuated=dims.n == dims.m + dims.l)
    objects = {"Multipliers": Multipliers, "FullyActuated": FullyActuated, "DerivativeArray": DerivativeArray}
    controllers = {"LagrangeCTC": LagrangeCTC, "DerivativeArrayCTC": DerivativeArrayCTC}
    reason = f"{why} ({method}, {ctrl}); {_phase_clause(st)}"
    return objects[method](), controllers[ctrl], reason, st


def choose(model, servo, q0, qd0, t0=0.0, *, where: str = "jaxctc._auto.choose"):
    """The method and controller for a task at a concrete start (the rule of this module).

    Arguments:
        model, servo: the `Model` (3.1)-(3.2) and the task (3.3).
        q0, qd0, t0: a concrete start (not traced).
        where: the caller's name in error messages.

    Returns:
        (method object, controller class, reason): e.g. ``(Multipliers(), LagrangeCTC, "orthogonal
        realisation, relative degrees (2, 2, 2, 2): ...")``; the reason is one line.

    Raises:
        ValueError for traced arguments (asking for an explicit method), for a non-minimum-phase
        task (naming the unstable eigenvalue with the largest real part) and where
        `task_structure` finds no structure.
    """
    method, cls, reason, _ = _choose(model, servo, q0, qd0, t0, where)
    return method, cls, reason


def auto_controller(model, servo, q0, qd0, t0=0.0, **gains):
    """The controller for a task, chosen at its start by the rule `inverse_dynamics` uses without
    ``method=`` and the command line's ``--controller auto``: `LagrangeCTC` for an orthogonal
    realisation, `DerivativeArrayCTC` (with the relative degrees found at the start) for a
    tangential or mixed one (docs/theory.md, section 4).

    Arguments:
        model, servo: the controller's model (3.1)-(3.2) and the task (3.3).
        q0, qd0, t0: a concrete start (not traced; e.g. the start of the closed loop).
        gains: keyword arguments of the chosen class (e.g. ``k_alpha=10.0`` for LagrangeCTC,
            ``bandwidth=12.0`` for DerivativeArrayCTC).

    Returns:
        the controller object.

    Raises:
        TypeError naming the chosen class and its gains for a keyword it does not take;
        ValueError as `choose` (traced arguments, a non-minimum-phase task).
    """
    _, cls, reason, st = _choose(model, servo, q0, qd0, t0, "auto_controller")
    names = [f.name for f in dataclasses.fields(cls) if f.name not in ("model", "servo")]
    bad = [k for k in gains if k not in names]
    if bad:
        raise TypeError(f"auto_controller: {', '.join(map(repr, bad))} is not a gain of {cls.__name__} (chosen: "
                        f"{reason}); its gains: {', '.join(names)}")
    if cls.__name__ == "DerivativeArrayCTC" and gains.get("relative_degree") is None:
        gains = dict(gains, relative_degree=st.relative_degree)
    return cls(model, servo, **gains)
