"""Gradient tuning of stabilisation and servo gains with optax (DESIGN section 5, "Gradients").

The closed loop `jaxctc.closed_loop` is one `lax.scan`, so a loss of its `Rollout` differentiates
with `jax.grad` all the way back to the gains: the plant's Baumgarte gains alpha, beta (3.27),
the servo gains K_alpha, K_beta of `LagrangeCTC` (3.31), or the PD gains K_P, K_D of
`DiscretizationCTC` (DESIGN 4B).  `tune` runs `optax` on the batch-mean loss over a task set
(`jax.vmap` of `closed_loop` over tasks) and returns a `TuneResult`.

How the gradient is computed
----------------------------
- Newton solves (`DiscretizationCTC`, one per sample) are differentiated implicitly: `newton`
  wraps its iterations in `jax.lax.custom_root`, so reverse mode does one linear solve with the
  Jacobian at the root per step; the while loop is never unrolled (it cannot be: reverse mode
  through `lax.while_loop` is not defined, so a working gradient is the proof).
- Mode (`gradient=`): "reverse" is `jax.value_and_grad` per task; "forward" is `jax.jacfwd`, one
  JVP per scalar of theta, batched with `jax.vmap` so the primal rollout is computed once and no
  residuals are stored (memory of the order of the forward pass, cost ~ 1 + c p forward passes
  for p parameters).  "auto" (default) takes forward mode for p <= FORWARD_MAX_PARAMS without
  `checkpoint`, where it beats plain reverse mode in time and memory (bench W3, 2 gains: 3.8 vs
  8.6-9.1 forward passes, 8e7 vs 2e9 B; 4 gains: about equal time, measured before the faster
  tangents of bench/NOTES.md round 5), and reverse mode otherwise; `checkpoint=True` asks for
  checkpointed reverse mode (bench W3: 4.8-5.0 forward passes, memory bounded for any number of
  parameters).  All give the same gradient to round-off (tests/test_tune.py).
- `checkpoint=True` wraps the scan body of `closed_loop` in `jax.checkpoint`: the backward pass
  stores only (q, qd, controller state) per step and recomputes the rest, so memory does not grow
  with horizon x (RK4 stages, Newton iterations, Jacobians) (see bench/tune_memory.py).
- Gains stay positive by parametrisation: the optimiser works on unconstrained theta, and
      "log":      g = g0 exp(theta),                       theta0 = 0
      "softplus": g = g0 softplus(theta + c) / softplus(c), theta0 = 0, c = log(e - 1) (softplus(c) = 1)
  elementwise for scalar and vector gains, so one optimiser step is a *relative* change of every
  gain whatever its size.  Matrix gains (an (l, l) initial value, e.g. K_alpha = 20 I) are
  parametrised as K = L L^T + eps I with L lower triangular, positive diagonal (same map as above
  relative to the Cholesky factor of K0) and free off-diagonal: symmetric positive definite.
- Masking: every task's loss and gradient are computed separately (`jax.vmap` of
  `jax.value_and_grad`); a task whose rollout status is not all SUCCESS, or whose loss or
  gradient is not finite, gets loss 0 and gradient 0 through `jnp.where` *before* the batch
  reduction.  `jnp.where` selects (its transpose is a select, not a multiplication), so a NaN in a
  masked task never reaches the update; the loss is replaced by a safe 0 first and masked again
  after differentiation (the "double where").  The mean is over the unmasked tasks, and the count
  of masked tasks is reported per step (`TuneResult.masked`).  If every task is masked the update
  is zero.

Names of tunable parameters (`params_to_tune`)
----------------------------------------------
"plant.alpha", "plant.beta"          Baumgarte gains of the plant integrator (3.27)-(3.28)
"controller.k_alpha", "controller.k_beta"   servo gains of `LagrangeCTC` (3.31), scalar or (l, l)
"controller.alpha", "controller.beta"       Baumgarte gains of `LagrangeCTC`'s own model (3.27)
"controller.kp", "controller.kd"     PD gains of `DiscretizationCTC`, scalar or (l,)
Any other "plant.<field>" / "controller.<field>" holding a positive array also works
(e.g. "plant.model.params.m_payload"); dotted paths walk dataclass fields and dict keys.

Losses (per task, functions of a `Rollout`; the batch mean is taken by `tune`)
-------------------------------------------------------------------------------
`tracking_loss` (servo error sigma, weighted), `constraint_drift_loss` (phi), `effort_loss`
(u, optionally about a reference), `input_rate_loss` ((u[k+1] - u[k]) / dt) and
`weighted(...)` to combine them; any callable loss(rollout) -> scalar works.

Shipped tuning problems
-----------------------
1. `baumgarte_problem()`: the plant's Baumgarte alpha, beta at a coarse step (dt = 20 ms, one RK4
   step per sample) for the crane under `LagrangeCTC`: minimise the geometric constraint drift
   phi (3.14) over tasks with perturbed initial velocities.  This replaces the text's rules of
   thumb for "the optimal selection of these scalar parameters" by a gradient.
2. `crane_servo_problem()`: servo gains K_alpha, K_beta of the crane `LagrangeCTC` under plant
   parameter mismatch (masses and inertia +-10 %, `TaskSet.sample`), a constant horizontal push
   on the payload plus a random held disturbance: minimise tracking error plus a small input-rate
   penalty over a train task set; validation on a held-out task set (different seed).
Each returns a `TuningProblem`; ``problem.run(steps=...)`` calls `tune`.

Command line: ``jaxctc tune --model crane --controller lagrange --tasks 8 --steps 40 --out DIR``
(`add_tune_parser`, `tune_main`) writes gains.json, history.json, history.csv and loss.png.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from typing import Any, Callable, Mapping, Optional, Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._simulate import Plant, Rollout, closed_loop
from ._status import Status

__all__ = [
    "TuneResult",
    "TuningProblem",
    "tune",
    "tuning_objective",
    "gradient_mode",
    "FORWARD_MAX_PARAMS",
    "GainMap",
    "tracking_loss",
    "constraint_drift_loss",
    "effort_loss",
    "input_rate_loss",
    "weighted",
    "baumgarte_problem",
    "crane_servo_problem",
    "servo_problem",
    "add_tune_parser",
    "tune_arguments",
    "tune_main",
]

Array = jax.Array

#: `gradient="auto"` uses forward mode up to this many scalar parameters (reverse mode costs a few
#: forward passes whatever their number; forward mode about one or two more per parameter).
FORWARD_MAX_PARAMS = 4

#: eps of the positive definite matrix parametrisation K = L L^T + eps I.
MATRIX_EPS = 1e-8
_SOFTPLUS_C = math.log(math.e - 1.0)  # softplus(_SOFTPLUS_C) = 1


# ------------------------------------------------------------------------------------------------
# Losses


def _time_mean(x: Array) -> Array:
    """Mean over the time axis (axis 0) of a per-step quantity."""
    return jnp.mean(x, axis=0)


def tracking_loss(rollout: Rollout, weights=None) -> Array:
    """Time-mean weighted squared servo error: mean_k sum_i w_i sigma_i(q_k, t_k)^2 (3.3).

    Arguments:
        rollout: a `Rollout` (one task).
        weights: None (all ones), an (l,) vector or an (l, l) matrix W (then sigma^T W sigma).
    Returns:
        scalar.
    """
    e = rollout.servo_error
    if weights is None:
        per = jnp.sum(e * e, axis=-1)
    else:
        w = jnp.asarray(weights, e.dtype)
        per = jnp.einsum("ki,ij,kj->k", e, w, e) if w.ndim == 2 else jnp.sum(w * e * e, axis=-1)
    return _time_mean(per)


def constraint_drift_loss(rollout: Rollout, weights=None) -> Array:
    """Time-mean squared geometric constraint drift mean_k sum_j w_j phi_j(q_k, t_k)^2 (3.2).

    Arguments:
        rollout: a `Rollout`; weights: None or (m,).
    Returns:
        scalar.
    """
    c = rollout.constraint_error
    w = 1.0 if weights is None else jnp.asarray(weights, c.dtype)
    return _time_mean(jnp.sum(w * c * c, axis=-1))


def effort_loss(rollout: Rollout, weights=None, u_ref=None) -> Array:
    """Time-mean weighted squared input mean_k sum_i w_i (u_i - u_ref_i)^2.

    Arguments:
        rollout: a `Rollout`; weights: None or (l,).
        u_ref: None (zero), an (l,) array, or "mean" (the rollout's own time-mean input, i.e. the
            input variance: penalises effort beyond the static load, e.g. gravity compensation).
    Returns:
        scalar.
    """
    u = rollout.u
    if isinstance(u_ref, str):
        if u_ref != "mean":
            raise ValueError(f"effort_loss: u_ref must be None, an array or 'mean', got {u_ref!r}")
        u = u - jnp.mean(u, axis=0, keepdims=True)
    elif u_ref is not None:
        u = u - jnp.asarray(u_ref, u.dtype)
    w = 1.0 if weights is None else jnp.asarray(weights, u.dtype)
    return _time_mean(jnp.sum(w * u * u, axis=-1))


def input_rate_loss(rollout: Rollout, weights=None) -> Array:
    """Time-mean weighted squared input rate mean_k sum_i w_i ((u_i[k+1] - u_i[k]) / dt_k)^2.

    Penalises aggressive gains (chattering, large jumps of the zero-order-held input).

    Arguments:
        rollout: a `Rollout` (N >= 2 samples); weights: None or (l,).
    Returns:
        scalar.
    """
    du = jnp.diff(rollout.u, axis=0) / jnp.diff(rollout.t)[:, None]
    w = 1.0 if weights is None else jnp.asarray(weights, du.dtype)
    return _time_mean(jnp.sum(w * du * du, axis=-1))


class _Weighted:
    """sum_i w_i loss_i(rollout): hashable (jit caches on the terms)."""

    def __init__(self, terms):
        self.terms = tuple((float(w), fn) for w, fn in terms)

    def __call__(self, rollout):
        total = 0.0
        for w, fn in self.terms:
            total = total + w * fn(rollout)
        return total

    def __hash__(self):
        return hash(self.terms)

    def __eq__(self, other):
        return isinstance(other, _Weighted) and self.terms == other.terms

    def __repr__(self):
        return " + ".join(f"{w:g} * {getattr(fn, '__name__', repr(fn))}" for w, fn in self.terms)


def weighted(*terms, **options) -> Callable[[Rollout], Array]:
    """Weighted sum of losses: ``weighted((1.0, tracking_loss), (1e-6, input_rate_loss))``.

    Arguments:
        terms: (weight, loss) pairs; a loss is any callable loss(rollout) -> scalar (use
            `functools.partial` for options, e.g. ``partial(effort_loss, u_ref="mean")``).
    Returns:
        callable loss(rollout) -> scalar.
    """
    if options:
        raise TypeError(f"weighted: unexpected keyword arguments {sorted(options)}; pass (weight, loss) pairs")
    if not terms:
        raise ValueError("weighted: give at least one (weight, loss) pair")
    for t in terms:
        if not (isinstance(t, tuple) and len(t) == 2 and callable(t[1])):
            raise TypeError(f"weighted: each term must be a (weight, loss) pair, got {t!r}")
    return _Weighted(terms)


# ------------------------------------------------------------------------------------------------
# Parameter paths and positive parametrisation


def _get(obj, parts):
    for p in parts:
        obj = obj[p] if isinstance(obj, Mapping) else getattr(obj, p)
    return obj


def _set(obj, parts, value):
    if not parts:
        return value
    head, rest = parts[0], parts[1:]
    if isinstance(obj, Mapping):
        new = dict(obj)
        new[head] = _set(obj[head], rest, value)
        return new
    if not hasattr(obj, head):
        raise ValueError(f"tune: {type(obj).__name__} has no field {head!r}")
    child = _set(getattr(obj, head), rest, value)
    if hasattr(obj, "replace"):
        return obj.replace(**{head: child})
    return dataclasses.replace(obj, **{head: child})


def _split_name(name: str) -> tuple[str, tuple[str, ...]]:
    parts = tuple(name.split("."))
    if len(parts) < 2 or parts[0] not in ("plant", "controller"):
        raise ValueError(
            f"tune: parameter names are 'plant.<field>' or 'controller.<field>' (e.g. 'controller.k_beta', "
            f"'plant.alpha'), got {name!r}"
        )
    return parts[0], parts[1:]


@dataclasses.dataclass(frozen=True)
class GainMap:
    """The map theta (unconstrained, dict name -> array) <-> positive gains (dict name -> array).

    Built by `GainMap.create(plant, controller, names, parametrization)`; `value(theta)` gives the
    gains, `apply(theta, plant, controller)` the plant and controller with those gains set.
    """

    names: tuple
    shapes: tuple
    g0: tuple  # initial gains (numpy), scalar/vector: the reference values; matrix: the Cholesky factor
    parametrization: str = "log"

    @classmethod
    def create(cls, plant, controller, names: Sequence[str], parametrization: str = "log") -> "GainMap":
        if parametrization not in ("log", "softplus"):
            raise ValueError(f"tune: parametrization must be 'log' or 'softplus', got {parametrization!r}")
        if isinstance(names, str):
            names = (names,)
        names = tuple(names)
        if not names:
            raise ValueError("tune: 'params_to_tune' is empty")
        if len(set(names)) != len(names):
            raise ValueError(f"tune: duplicate names in 'params_to_tune': {names}")
        shapes, g0 = [], []
        for name in names:
            root, parts = _split_name(name)
            try:
                v = _get(plant if root == "plant" else controller, parts)
            except (AttributeError, KeyError) as e:
                raise ValueError(f"tune: {name!r} does not name a field of the {root} ({e})") from None
            v = np.asarray(v, dtype=np.float64)
            if v.ndim == 2:
                if v.shape[0] != v.shape[1] or not np.allclose(v, v.T):
                    raise ValueError(f"tune: matrix gain {name!r} must be square and symmetric, got {v}")
                w = np.linalg.eigvalsh(v)
                if not np.all(w > MATRIX_EPS):
                    raise ValueError(f"tune: matrix gain {name!r} must be positive definite (eigenvalues {w})")
                g0.append(np.linalg.cholesky(v - MATRIX_EPS * np.eye(v.shape[0])))
            elif v.ndim <= 1:
                if not np.all(np.isfinite(v)) or not np.all(v > 0):
                    raise ValueError(f"tune: gain {name!r} must be positive and finite to start from, got {v}")
                g0.append(v)
            else:
                raise ValueError(f"tune: gain {name!r} must be a scalar, vector or matrix, got shape {v.shape}")
            shapes.append(v.shape)
        return cls(names, tuple(shapes), tuple(g0), parametrization)

    def _pos(self, theta, ref):
        if self.parametrization == "log":
            return ref * jnp.exp(theta)
        return ref * jax.nn.softplus(theta + _SOFTPLUS_C)

    def init(self) -> dict:
        """theta0 (all zeros; the free off-diagonal of a matrix gain starts at its Cholesky factor)."""
        out = {}
        for name, shape, g in zip(self.names, self.shapes, self.g0):
            if len(shape) == 2:
                n = shape[0]
                off = np.tril(g, -1) / _scale(g)
                out[name] = jnp.asarray(np.where(np.eye(n, dtype=bool), 0.0, off))
            else:
                out[name] = jnp.zeros(shape, jnp.float64)
        return out

    def value(self, theta: Mapping[str, Array]) -> dict:
        """The gains for theta (dict name -> array, positive / positive definite)."""
        out = {}
        for name, shape, g in zip(self.names, self.shapes, self.g0):
            th = theta[name]
            if len(shape) == 2:
                n = shape[0]
                d = self._pos(jnp.diag(th), jnp.asarray(np.diag(g)))
                L = jnp.diag(d) + _scale(g) * jnp.tril(th, -1)
                out[name] = L @ L.T + MATRIX_EPS * jnp.eye(n, dtype=L.dtype)
            else:
                out[name] = self._pos(th, jnp.asarray(g))
        return out

    def apply(self, theta, plant, controller):
        """(plant, controller) with the gains for theta set."""
        for name, v in self.value(theta).items():
            root, parts = _split_name(name)
            if root == "plant":
                plant = _set(plant, parts, v)
            else:
                controller = _set(controller, parts, v)
        return plant, controller


def _scale(L) -> float:
    d = np.abs(np.diag(L))
    return float(np.mean(d)) if d.size and np.mean(d) > 0 else 1.0


# ------------------------------------------------------------------------------------------------
# Tasks


def _task_arrays(tasks, n_default: int | None = None):
    """(q0, qd0, servo_params, plant_params, keys) with a leading batch axis from a `TaskSet`,
    a mapping with those keys, or any object with those attributes."""
    if tasks is None:
        raise ValueError("tune: a task set is required (jaxctc.TaskSet or a dict with 'q0', 'qd0')")
    get = (lambda k: tasks.get(k)) if isinstance(tasks, Mapping) else (lambda k: getattr(tasks, k, None))
    q0, qd0 = get("q0"), get("qd0")
    if q0 is None or qd0 is None:
        raise ValueError("tune: the task set needs 'q0' and 'qd0' with a leading batch axis (B, n)")
    q0 = jnp.asarray(q0, jnp.float64)
    qd0 = jnp.asarray(qd0, jnp.float64)
    if q0.ndim != 2 or qd0.shape != q0.shape:
        raise ValueError(f"tune: task 'q0', 'qd0' must both be (B, n), got {q0.shape} and {qd0.shape}")
    return q0, qd0, get("servo_params"), get("plant_params"), get("keys")


def _configure(plant, controller, sp, pp):
    if pp is not None:
        plant = dataclasses.replace(plant, model=plant.model.replace(params=pp))
    if sp is not None:
        controller = dataclasses.replace(controller, servo=controller.servo.replace(params=sp))
    return plant, controller


# ------------------------------------------------------------------------------------------------
# Objective and optimisation


def _rollout_fn(ts, substeps, disturbance, disturbance_std, noise_std, checkpoint):
    def run(plant, controller, q0, qd0, key):
        return closed_loop(plant, controller, q0, qd0, ts, substeps=substeps, disturbance=disturbance,
                           disturbance_std=disturbance_std, noise_std=noise_std, key=key, checkpoint=checkpoint)

    return run


def tuning_objective(
    plant: Plant,
    controller: Any,
    tasks,
    ts: Array,
    *,
    params_to_tune: Sequence[str],
    loss: Callable[[Rollout], Array] = tracking_loss,
    substeps: int = 1,
    disturbance: Callable | None = None,
    disturbance_std=0.0,
    noise_std=0.0,
    seed: int = 0,
    checkpoint: bool = False,
    parametrization: str = "log",
    gradient: str = "auto",
):
    """The masked batch-mean loss of `tune` and its gradient, as pure functions of theta.

    Arguments: as `tune`.

    Returns:
        (gain_map, theta0, value_and_grad, batch_loss, data):
            data: the task arrays (q0, qd0, servo_params, plant_params, keys), leading axis B;
            value_and_grad(theta, data) -> (mean_loss, grad, per_task_loss, ok): per-task
            gradient (`jax.value_and_grad` or `jax.jacfwd`, see `gradient_mode`) under
            `jax.vmap`, masked with `jnp.where` before the mean (ok: (B,) bool, False for
            masked tasks); batch_loss(theta, data) -> (mean_loss, per_task, ok) is the forward
            pass only.  Neither is jitted; the task arrays are arguments, so one compilation
            serves every task set of the same shapes.
    """
    if isinstance(plant, Plant) is False and hasattr(plant, "phi"):
        plant = Plant(plant)
    gmap = GainMap.create(plant, controller, params_to_tune, parametrization)
    theta0 = gmap.init()
    mode = gradient_mode(gradient, theta0, checkpoint)
    q0, qd0, sp, pp, keys = _task_arrays(tasks)
    if keys is None:
        keys = jax.random.split(jax.random.PRNGKey(int(seed)), q0.shape[0])
    data = (q0, qd0, sp, pp, keys)
    ts = jnp.asarray(ts, jnp.float64)
    run = _rollout_fn(ts, int(substeps), disturbance, disturbance_std, noise_std, bool(checkpoint))

    def task_loss(theta, q0_i, qd0_i, sp_i, pp_i, key_i):
        pl, ct = _configure(plant, controller, sp_i, pp_i)
        pl, ct = gmap.apply(theta, pl, ct)
        roll = run(pl, ct, q0_i, qd0_i, key_i)
        value = jnp.asarray(loss(roll), jnp.float64)
        if value.shape != ():
            raise ValueError(f"tune: the loss must return a scalar per task, got shape {value.shape}")
        ok = jnp.all(roll.status == Status.SUCCESS) & jnp.isfinite(value)
        # first where: a masked task contributes a safe constant (no NaN in the forward value)
        return jnp.where(ok, value, 0.0), ok

    def task_value_and_grad(theta, *task):
        if mode == "reverse":
            return jax.value_and_grad(task_loss, has_aux=True)(theta, *task)

        def with_value(th):
            value, ok = task_loss(th, *task)
            return value, (value, ok)

        # jacfwd: vmap of a JVP over the unit tangents of theta; the primal (and aux) do not
        # depend on the tangent, so the rollout itself runs once
        grads, (value, ok) = jax.jacfwd(with_value, has_aux=True)(theta)
        return (value, ok), grads

    def value_and_grad(theta, data):
        B = data[0].shape[0]
        vg = jax.vmap(task_value_and_grad, in_axes=(None, 0, 0, 0, 0, 0))
        (vals, ok), grads = vg(theta, *data)
        finite_g = jnp.all(jnp.stack([jnp.all(jnp.isfinite(g.reshape(B, -1)), axis=1)
                                      for g in jax.tree_util.tree_leaves(grads)]), axis=0)
        ok = ok & finite_g
        # second where (after differentiation, before reduction): select, so NaN cannot leak
        vals = jnp.where(ok, vals, 0.0)
        grads = jax.tree_util.tree_map(lambda g: jnp.where(ok.reshape((B,) + (1,) * (g.ndim - 1)), g, 0.0), grads)
        count = jnp.maximum(jnp.sum(ok), 1).astype(jnp.float64)
        mean = jnp.sum(vals) / count
        grad = jax.tree_util.tree_map(lambda g: jnp.sum(g, axis=0) / count, grads)
        return mean, grad, vals, ok

    def batch_loss(theta, data):
        vals, ok = jax.vmap(task_loss, in_axes=(None, 0, 0, 0, 0, 0))(theta, *data)
        vals = jnp.where(ok, vals, 0.0)
        count = jnp.maximum(jnp.sum(ok), 1).astype(jnp.float64)
        return jnp.sum(vals) / count, vals, ok

    return gmap, theta0, value_and_grad, batch_loss, data


def gradient_mode(gradient: str, theta, checkpoint: bool = False) -> str:
    """"forward" or "reverse" for `tune(gradient=..., checkpoint=...)`: "auto" is forward mode for
    at most `FORWARD_MAX_PARAMS` scalar parameters in theta unless `checkpoint` (a reverse-mode
    setting) is asked for, reverse mode otherwise."""
    if gradient not in ("auto", "forward", "reverse"):
        raise ValueError(f"tune: 'gradient' must be 'auto', 'forward' or 'reverse', got {gradient!r}")
    if gradient != "auto":
        return gradient
    if checkpoint:
        return "reverse"
    p = sum(int(np.size(leaf)) for leaf in jax.tree_util.tree_leaves(theta))
    return "forward" if p <= FORWARD_MAX_PARAMS else "reverse"


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """Outcome of `tune`.

    Fields:
        gains: dict name -> tuned value (numpy) after the last step.
        initial_gains: dict name -> starting value.
        loss_history: (steps,) train batch-mean loss at the gains *before* each update.
        final_loss: train loss at the final gains.
        val_steps: steps at which the validation loss was evaluated (0 = initial gains, `steps` =
            final gains); empty without validation tasks.
        val_history: validation batch-mean loss at those steps.
        masked: (steps,) number of masked train tasks (non-converged / non-finite) per step.
        val_masked: number of masked validation tasks at each validation step.
        wall_time: seconds spent in `tune` (compilation included).
        compile_time: seconds of the first step (trace + compile + run).
        theta: final unconstrained parameters; plant, controller: with the tuned gains set.
    """

    gains: dict
    initial_gains: dict
    loss_history: np.ndarray
    final_loss: float
    val_steps: np.ndarray
    val_history: np.ndarray
    masked: np.ndarray
    val_masked: np.ndarray
    wall_time: float
    compile_time: float
    theta: dict
    plant: Any = None
    controller: Any = None

    @property
    def val_initial(self) -> float:
        """Validation loss at the initial gains (NaN without validation)."""
        return float(self.val_history[0]) if self.val_history.size else float("nan")

    @property
    def val_final(self) -> float:
        """Validation loss at the final gains (NaN without validation)."""
        return float(self.val_history[-1]) if self.val_history.size else float("nan")

    @property
    def val_factor(self) -> float:
        """val_initial / val_final: how many times the tuned gains lower the validation loss."""
        return self.val_initial / self.val_final

    def to_dict(self) -> dict:
        """JSON-able summary (gains as nested lists)."""
        tolist = lambda d: {k: np.asarray(v).tolist() for k, v in d.items()}  # noqa: E731
        return dict(
            gains=tolist(self.gains), initial_gains=tolist(self.initial_gains),
            loss_history=self.loss_history.tolist(), final_loss=self.final_loss,
            val_steps=self.val_steps.tolist(), val_history=self.val_history.tolist(),
            masked=self.masked.tolist(), val_masked=self.val_masked.tolist(),
            wall_time=self.wall_time, compile_time=self.compile_time,
        )


def tune(
    plant: Plant,
    controller: Any,
    train_tasks,
    ts: Array,
    *,
    params_to_tune: Sequence[str],
    loss: Callable[[Rollout], Array] = tracking_loss,
    optimizer: optax.GradientTransformation | None = None,
    steps: int = 50,
    val_tasks=None,
    val_every: int = 0,
    seed: int = 0,
    substeps: int = 1,
    disturbance: Callable | None = None,
    disturbance_std=0.0,
    noise_std=0.0,
    checkpoint: bool = False,
    parametrization: str = "log",
    gradient: str = "auto",
    callback: Callable | None = None,
) -> TuneResult:
    """Tune gains by gradient descent on the batch-mean closed-loop loss (DESIGN section 5).

    Each step runs `closed_loop` for every train task (`jax.vmap`), takes per-task losses and
    their gradients (forward or reverse mode, `gradient_mode`; through the RK4 plant, the
    controller's linear solves and, for `DiscretizationCTC`, its Newton solves by implicit
    differentiation), masks failed tasks, averages and applies one optax update to the
    unconstrained parameters theta.

    Arguments:
        plant: the `Plant` (its model's params are replaced per task by the task's plant params).
        controller: `LagrangeCTC`, `DiscretizationCTC` or any `closed_loop` controller dataclass
            (its servo params are replaced per task by the task's servo params).
        train_tasks: a `jaxctc.TaskSet` (or a mapping / object with "q0", "qd0" (B, n) and
            optional "servo_params", "plant_params", "keys" with leading axis B).
        ts: (N,) control sample times.
        params_to_tune: names like "controller.k_beta", "plant.alpha" (see the module docstring);
            the initial values are the plant's / controller's current values (must be positive;
            (l, l) values are tuned as positive definite matrices).
        loss: per-task loss(rollout) -> scalar (`tracking_loss`, `weighted(...)`, ...).
        optimizer: an optax transformation on theta (default ``optax.adam(0.05)``: with the
            default log parametrisation about 5 % relative change per step).
        steps: number of updates.
        val_tasks: optional held-out task set, evaluated (forward only) before the first step,
            every `val_every` steps (0: only at the start and the end) and after the last step.
        seed: seed of the per-task disturbance / noise keys when the task set has none.
        substeps: plant RK4 steps per control interval.
        disturbance, disturbance_std, noise_std: passed to `closed_loop` (same for every task;
            the random parts use the task's key, fixed over the steps, so the loss is smooth).
        checkpoint: `jax.checkpoint` the scan body of `closed_loop` (bounded gradient memory on
            long rollouts in reverse mode; same values; with gradient="auto" it selects reverse
            mode).
        parametrization: "log" (default) or "softplus", see the module docstring.
        gradient: "auto" (default), "forward" or "reverse" (module docstring, "Mode").
        callback: optional callback(step, loss, gains, masked) called after every step.

    Returns:
        `TuneResult`.
    """
    t_start = time.perf_counter()
    if isinstance(plant, Plant) is False and hasattr(plant, "phi"):
        plant = Plant(plant)
    steps = int(steps)
    if steps < 0:
        raise ValueError(f"tune: 'steps' must be >= 0, got {steps}")
    common = dict(params_to_tune=params_to_tune, loss=loss, substeps=substeps, disturbance=disturbance,
                  disturbance_std=disturbance_std, noise_std=noise_std, seed=seed, checkpoint=checkpoint,
                  parametrization=parametrization, gradient=gradient)
    gmap, theta, value_and_grad, batch_loss, data = tuning_objective(plant, controller, train_tasks, ts, **common)
    opt = optax.adam(0.05) if optimizer is None else optimizer
    with jax.numpy_dtype_promotion("standard"):
        opt_state = opt.init(theta)

    @jax.jit
    def step(theta, opt_state, data):
        mean, grad, _, ok = value_and_grad(theta, data)
        grad = jax.tree_util.tree_map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grad)
        with jax.numpy_dtype_promotion("standard"):  # optax mixes int step counts and floats
            updates, opt_state = opt.update(grad, opt_state, theta)
            theta = optax.apply_updates(theta, updates)
        return theta, opt_state, mean, jnp.sum(~ok)

    val_eval = None
    if val_tasks is not None:
        _, _, _, _, val_data = tuning_objective(plant, controller, val_tasks, ts, **{**common, "seed": seed + 1})
        same = jax.tree_util.tree_structure(val_data) == jax.tree_util.tree_structure(data) and all(
            a.shape == b.shape for a, b in zip(jax.tree_util.tree_leaves(val_data), jax.tree_util.tree_leaves(data)))
        if same:
            # same shapes: reuse the compiled train step (its update is discarded); a compilation
            # costs far more than a gradient on a small validation set
            def val_eval(th):
                _, _, v, nm = step(th, opt_state, val_data)
                return v, nm
        else:
            fwd = jax.jit(batch_loss)

            def val_eval(th):
                v, _, ok = fwd(th, val_data)
                return v, jnp.sum(~ok)

    val_steps, val_hist, val_masked = [], [], []

    def validate(k, th):
        if val_eval is not None:
            v, nm = val_eval(th)
            val_steps.append(k), val_hist.append(float(v)), val_masked.append(int(nm))

    validate(0, theta)
    losses, masked = [], []
    compile_time = 0.0
    for k in range(steps):
        t0 = time.perf_counter()
        theta, opt_state, mean, nm = step(theta, opt_state, data)
        losses.append(float(mean)), masked.append(int(nm))
        if k == 0:
            compile_time = time.perf_counter() - t0
        if callback is not None:
            callback(k, float(mean), {n: np.asarray(v) for n, v in gmap.value(theta).items()}, int(nm))
        if val_every and (k + 1) % val_every == 0 and k + 1 < steps:
            validate(k + 1, theta)
    if steps > 0:
        validate(steps, theta)
    final = float(step(theta, opt_state, data)[2])  # loss at the final gains (update discarded)
    gains = {n: np.asarray(v) for n, v in gmap.value(theta).items()}
    init_gains = {n: np.asarray(v) for n, v in gmap.value(gmap.init()).items()}
    pl, ct = gmap.apply(theta, plant, controller)
    return TuneResult(
        gains=gains, initial_gains=init_gains, loss_history=np.asarray(losses, np.float64), final_loss=final,
        val_steps=np.asarray(val_steps, np.int64), val_history=np.asarray(val_hist, np.float64),
        masked=np.asarray(masked, np.int64), val_masked=np.asarray(val_masked, np.int64),
        wall_time=time.perf_counter() - t_start, compile_time=compile_time,
        theta={n: np.asarray(v) for n, v in theta.items()}, plant=pl, controller=ct,
    )


# ------------------------------------------------------------------------------------------------
# Shipped problems


@dataclasses.dataclass(frozen=True)
class TuningProblem:
    """A ready-to-run tuning setup: ``problem.run(steps=...)`` is `tune` with these arguments.

    Fields: plant, controller, train_tasks, val_tasks, ts, params_to_tune, loss, substeps,
    disturbance, disturbance_std, optimizer, steps, description.
    """

    plant: Plant
    controller: Any
    train_tasks: Any
    val_tasks: Any
    ts: Array
    params_to_tune: tuple
    loss: Callable
    substeps: int = 1
    disturbance: Optional[Callable] = None
    disturbance_std: Any = 0.0
    optimizer: Any = None
    steps: int = 30
    description: str = ""

    def kwargs(self) -> dict:
        """Keyword arguments of `tune` (beyond plant, controller, train_tasks, ts)."""
        return dict(params_to_tune=self.params_to_tune, loss=self.loss, substeps=self.substeps,
                    disturbance=self.disturbance, disturbance_std=self.disturbance_std,
                    optimizer=self.optimizer, steps=self.steps, val_tasks=self.val_tasks)

    def run(self, **overrides) -> TuneResult:
        """`tune` on this problem; keyword overrides replace any of `kwargs()`."""
        kw = {**self.kwargs(), **overrides}
        return tune(self.plant, self.controller, self.train_tasks, self.ts, **kw)


def _crane_tasks_with_velocity(example, n: int, seed: int, speed: float):
    """n copies of the crane's default task whose payload starts with a random rigid velocity
    (translation + rotation of the bar, projected onto phi' = 0 and sigma' consistent)."""
    from ._simulate import consistent_initial_conditions

    rng = np.random.default_rng(seed)
    q0 = np.asarray(example.q0)
    qs, qds = [], []
    for _ in range(n):
        v = speed * rng.standard_normal(q0.shape[0])
        ps = consistent_initial_conditions(example.model, jnp.asarray(q0), jnp.asarray(v))
        qs.append(np.asarray(ps.q)), qds.append(np.asarray(ps.qd))
    return dict(q0=np.stack(qs), qd0=np.stack(qds))


def baumgarte_problem(*, n_train: int = 4, n_val: int = 4, dt: float = 0.02, t_final: float = 1.0,
                      seed: int = 0, speed: float = 0.5) -> TuningProblem:
    """Tuning problem 1: Baumgarte alpha, beta of the plant integrator at a coarse step.

    The crane (`jaxctc.models.get("crane")`) under `LagrangeCTC` with default gains, sampled and
    integrated at dt = 20 ms with one RK4 step per sample (a coarse step: the default plant
    alpha = beta = 10 leaves a visible drift of the bar-length constraint (3.14)).  Tasks start
    with random consistent velocities of norm ~ `speed` m/s (so the bar rotates and drifts).
    Loss: `constraint_drift_loss` (time-mean phi^2), scaled by 1e12 so it is of order one.
    Tuned: "plant.alpha", "plant.beta" (log parametrisation, adam(0.1)).

    Returns:
        `TuningProblem`.
    """
    from ._ctc import LagrangeCTC
    from . import models

    ex = models.get("crane")
    plant = Plant(ex.model)
    ctrl = LagrangeCTC(ex.model, ex.servo)
    ts = jnp.arange(0.0, t_final + 0.5 * dt, dt)
    train = _crane_tasks_with_velocity(ex, n_train, seed, speed)
    val = _crane_tasks_with_velocity(ex, n_val, seed + 1000, speed)
    return TuningProblem(
        plant=plant, controller=ctrl, train_tasks=train, val_tasks=val, ts=ts,
        params_to_tune=("plant.alpha", "plant.beta"), loss=weighted((1e12, constraint_drift_loss)),
        optimizer=optax.adam(0.1), steps=30,
        description="crane, LagrangeCTC, dt = 20 ms, 1 RK4 step: plant Baumgarte alpha, beta vs constraint drift",
    )


def _push(magnitude: float, t_on: float, n: int, idx: Sequence[int]):
    idx = tuple(int(i) for i in idx)

    def disturbance(t):
        on = jax.nn.sigmoid((t - t_on) / 0.02)  # smooth step, so the loss is smooth in the gains
        f = jnp.zeros((n,), jnp.float64)
        for i in idx:
            f = f.at[i].set(magnitude * on)
        return f

    return disturbance


def servo_problem(
    model: str = "crane",
    controller: str = "lagrange",
    *,
    n_train: int = 6,
    n_val: int = 6,
    t_final: float = 1.5,
    dt: float = 0.01,
    substeps: int = 1,
    seed: int = 0,
    param_spread: float = 0.2,
    push: float = 5.0,
    disturbance_std: float = 0.5,
    rate_weight: float = 3e-9,
    target_radius: float = 0.05,
) -> TuningProblem:
    """Servo-gain tuning under plant parameter mismatch and a disturbance (tuning problem 2).

    Train and validation tasks: `TaskSet.sample(example, n, seed)` (reference targets in a ball
    of radius `target_radius`; plant masses and inertias each times an independent factor uniform
    in [1 - param_spread, 1 + param_spread], see `TaskSet.sample`); validation tasks from a
    different seed.  The controller keeps the nominal model (the mismatch).  Disturbance:
    a smooth step of `push` N in +x on every free point's x coordinate at t = 0.3 s plus a random
    held generalised force of standard deviation `disturbance_std` (per task key).
    Loss: 1e4 * (`tracking_loss` + rate_weight * `input_rate_loss`).

    Arguments:
        model: a `jaxctc.models` name; controller: "lagrange" (tunes K_alpha, K_beta) or
            "discretization" (tunes K_P, K_D).
    Returns:
        `TuningProblem`.
    """
    from . import models
    from ._ctc import DiscretizationCTC, LagrangeCTC
    from ._tasks import TaskSet

    ex = models.get(model)
    plant = Plant(ex.model)
    if controller == "lagrange":
        ctrl = LagrangeCTC(ex.model, ex.servo)
        names = ("controller.k_alpha", "controller.k_beta")
    elif controller == "discretization":
        ctrl = DiscretizationCTC(ex.model, ex.servo, dt=dt)
        names = ("controller.kp", "controller.kd")
    else:
        raise ValueError(f"servo_problem: controller must be 'lagrange' or 'discretization', got {controller!r}")
    train = TaskSet.sample(ex, n_train, seed, target_radius=target_radius, param_spread=param_spread)
    val = TaskSet.sample(ex, n_val, seed + 1000, target_radius=target_radius, param_spread=param_spread)
    n = ex.q0.shape[0]
    ts = jnp.arange(0.0, t_final + 0.5 * dt, dt)
    loss = weighted((1e4, tracking_loss), (1e4 * rate_weight, input_rate_loss))
    return TuningProblem(
        plant=plant, controller=ctrl, train_tasks=train, val_tasks=val, ts=ts, params_to_tune=names, loss=loss,
        substeps=substeps, disturbance=_push(push, 0.3, n, range(0, n, 2)), disturbance_std=disturbance_std,
        optimizer=optax.adam(0.1), steps=30,
        description=f"{model}, {controller}: servo gains under +-{param_spread:.0%} mass mismatch and a push",
    )


def crane_servo_problem(**options) -> TuningProblem:
    """Tuning problem 2: crane `LagrangeCTC` K_alpha, K_beta (`servo_problem("crane", "lagrange")`)."""
    return servo_problem("crane", "lagrange", **options)


# ------------------------------------------------------------------------------------------------
# Command line


TUNE_HELP = "gradient tuning of CTC servo gains or plant Baumgarte gains with optax (jaxctc.tune)"


def add_tune_parser(subparsers):
    """Register ``jaxctc tune`` on an argparse subparsers object; returns the parser."""
    p = subparsers.add_parser("tune", help=TUNE_HELP, description=TUNE_HELP)
    tune_arguments(p)
    p.set_defaults(func=tune_main)
    return p


def tune_arguments(p) -> None:
    """Add the arguments of ``jaxctc tune`` to an argparse parser (the `jaxctc.cli` table entry)."""
    p.add_argument("--model", default="crane", help="example model name (jaxctc.models.available())")
    p.add_argument("--controller", default="lagrange", choices=("lagrange", "discretization", "baumgarte"),
                   help="'lagrange' (K_alpha, K_beta), 'discretization' (K_P, K_D), or 'baumgarte' "
                        "(plant alpha, beta; crane only, tuning problem 1)")
    p.add_argument("--tasks", type=int, default=6, help="number of train tasks (same number held out)")
    p.add_argument("--steps", type=int, default=30, help="optimiser steps")
    p.add_argument("--lr", type=float, default=0.1, help="adam learning rate (on log gains)")
    p.add_argument("--t-final", type=float, default=1.5, help="rollout horizon in seconds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint", action="store_true", help="jax.checkpoint the rollout scan body")
    p.add_argument("--out", required=True, help="output directory")


def tune_main(args) -> int:
    """Run ``jaxctc tune``: writes gains.json, history.json, history.csv and loss.png to args.out."""
    if args.tasks < 1 or args.steps < 0:
        raise ValueError(f"--tasks must be >= 1 and --steps >= 0, got {args.tasks} and {args.steps}")
    if args.controller == "baumgarte":
        if args.model != "crane":
            raise ValueError("--controller baumgarte is defined for --model crane only")
        prob = baumgarte_problem(n_train=args.tasks, n_val=args.tasks, t_final=args.t_final, seed=args.seed)
    else:
        prob = servo_problem(args.model, args.controller, n_train=args.tasks, n_val=args.tasks,
                             t_final=args.t_final, seed=args.seed)
    res = prob.run(steps=args.steps, optimizer=optax.adam(args.lr), checkpoint=bool(args.checkpoint),
                   val_every=max(1, args.steps // 10))
    os.makedirs(args.out, exist_ok=True)
    summary = dict(model=args.model, controller=args.controller, problem=prob.description,
                   params_to_tune=list(prob.params_to_tune), loss=repr(prob.loss), **res.to_dict())
    with open(os.path.join(args.out, "gains.json"), "w") as f:
        json.dump(dict(gains=summary["gains"], initial_gains=summary["initial_gains"]), f, indent=2)
    with open(os.path.join(args.out, "history.json"), "w") as f:
        json.dump(summary, f, indent=2)
    with open(os.path.join(args.out, "history.csv"), "w") as f:
        f.write("step,train_loss,masked\n")
        for k, (v, m) in enumerate(zip(res.loss_history, res.masked)):
            f.write(f"{k},{v:.12e},{m}\n")
    _plot(res, os.path.join(args.out, "loss.png"), prob.description)
    print(f"jaxctc tune: {prob.description}")
    for k, v in res.gains.items():
        print(f"  {k}: {np.asarray(res.initial_gains[k]).tolist()} -> {np.asarray(v).tolist()}")
    print(f"  train loss {res.loss_history[0] if res.loss_history.size else res.final_loss:.4g} -> {res.final_loss:.4g}"
          + (f", validation {res.val_initial:.4g} -> {res.val_final:.4g} (x{res.val_factor:.2f})"
             if res.val_history.size else "")
          + f", masked tasks (max per step) {int(res.masked.max()) if res.masked.size else 0}, {res.wall_time:.1f} s")
    print(f"  wrote {args.out}/gains.json, history.json, history.csv, loss.png")
    return 0


def _plot(res: TuneResult, path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    if res.loss_history.size:
        ax.semilogy(np.arange(res.loss_history.size), res.loss_history, label="train")
    if res.val_history.size:
        ax.semilogy(res.val_steps, res.val_history, "o-", label="validation")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(title, fontsize=8)
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
