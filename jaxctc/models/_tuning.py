"""Shipped gain-tuning problems on the example models (`jaxctc.tune`; docs/theory.md, section 5).

1. `baumgarte_problem()`: the plant's Baumgarte alpha, beta at a coarse step (dt = 20 ms, one RK4
   step per sample) for the crane under `LagrangeCTC`: minimise the geometric constraint drift
   phi (3.14) over tasks with perturbed initial velocities.  This replaces the text's rules of
   thumb for "the optimal selection of these scalar parameters" by a gradient.
2. `crane_servo_problem()`: servo gains K_alpha, K_beta of the crane `LagrangeCTC` under plant
   parameter mismatch (masses and inertia +-20 %, `TaskSet.sample`), a constant horizontal push
   on the payload plus a random held disturbance: minimise tracking error plus a small input-rate
   penalty over a train task set; validation on a held-out task set (different seed).
   `servo_problem(model, controller)` is the same setup for any example model and for
   `DiscretizationCTC` (K_P, K_D).

Each returns a `TuningProblem`; ``problem.run(steps=...)`` calls `jaxctc.tune`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._method.discretization_ctc import DiscretizationCTC
from .._method.multipliers import LagrangeCTC
from .._options import LoopOptions
from .._batch.losses import constraint_drift_loss, input_rate_loss, tracking_loss, weighted
from .._simulate import Plant, consistent_initial_conditions
from .._batch.tasks import TaskSet
from .._batch.tune import TuneResult, tune
from ._base import Example
from ._registry import get

__all__ = ["TuningProblem", "baumgarte_problem", "servo_problem", "crane_servo_problem"]

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class TuningProblem:
    """A ready-to-run tuning setup: ``problem.run(steps=...)`` is `tune` with these arguments.

    Fields: plant, controller, train_tasks, val_tasks (`jaxctc.TaskSet`s), ts, params_to_tune,
    loss, substeps, disturbance, disturbance_std, optimizer, steps, description.
    """

    plant: Plant
    controller: Any
    train_tasks: TaskSet
    val_tasks: Optional[TaskSet]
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
                    options=LoopOptions(disturbance=self.disturbance, disturbance_std=self.disturbance_std),
                    optimizer=self.optimizer, steps=self.steps, val_tasks=self.val_tasks)

    def run(self, **overrides) -> TuneResult:
        """`tune` on this problem; keyword overrides replace any of `kwargs()`."""
        kw = {**self.kwargs(), **overrides}
        return tune(self.plant, self.controller, self.train_tasks, self.ts, **kw)


def _crane_tasks_with_velocity(example, n: int, seed: int, speed: float) -> TaskSet:
    """n copies of the crane's default task whose payload starts with a random rigid velocity
    (translation + rotation of the bar, projected onto phi' = 0 and sigma' consistent)."""
    rng = np.random.default_rng(seed)
    q0 = np.asarray(example.q0)
    qs, qds = [], []
    for _ in range(n):
        v = speed * rng.standard_normal(q0.shape[0])
        ps = consistent_initial_conditions(example.model, jnp.asarray(q0), jnp.asarray(v))
        qs.append(np.asarray(ps.q)), qds.append(np.asarray(ps.qd))
    meta = (("model", example.name), ("seed", int(seed)), ("sampler", "random initial velocity"),
            ("speed", float(speed)))
    return TaskSet(jnp.asarray(np.stack(qs)), jnp.asarray(np.stack(qds)), meta=meta)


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
        `TuningProblem` (train and validation tasks: `jaxctc.TaskSet`s of initial states).
    """
    ex = get("crane")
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
    idx = np.asarray(tuple(int(i) for i in idx), np.int32)

    def disturbance(t):
        on = jax.nn.sigmoid((t - t_on) / 0.02)  # smooth step, so the loss is smooth in the gains
        return jnp.zeros((n,), on.dtype).at[idx].set(magnitude * on)

    return disturbance


def servo_problem(
    model: "str | Example" = "crane",
    controller: type = LagrangeCTC,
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
        model: a `jaxctc.models` name, or an `Example` (a model of yours, whose default task is a
            rest-to-rest reference `TaskSet.sample` can perturb); controller: the controller class, `jaxctc.LagrangeCTC`
            (tunes K_alpha, K_beta) or `jaxctc.DiscretizationCTC` (tunes K_P, K_D).
    Returns:
        `TuningProblem`.
    """
    if isinstance(model, Example):
        ex, model = model, model.name
    elif isinstance(model, str):
        ex = get(model)
    else:
        raise TypeError(f"servo_problem: argument 'model' must be a jaxctc.models name or a jaxctc.models.Example, "
                        f"got {type(model).__name__}")
    plant = Plant(ex.model)
    if controller is LagrangeCTC:
        ctrl = LagrangeCTC(ex.model, ex.servo)
        names = ("controller.k_alpha", "controller.k_beta")
    elif controller is DiscretizationCTC:
        ctrl = DiscretizationCTC(ex.model, ex.servo, dt=dt)
        names = ("controller.kp", "controller.kd")
    else:
        got = f"the string {controller!r}" if isinstance(controller, str) else repr(controller)
        raise TypeError(f"servo_problem: argument 'controller' must be the class jaxctc.LagrangeCTC or "
                        f"jaxctc.DiscretizationCTC, got {got}")
    train = TaskSet.sample(ex, n_train, seed, target_radius=target_radius, param_spread=param_spread)
    val = TaskSet.sample(ex, n_val, seed + 1000, target_radius=target_radius, param_spread=param_spread)
    n = ex.q0.shape[0]
    ts = jnp.arange(0.0, t_final + 0.5 * dt, dt)
    loss = weighted((1e4, tracking_loss), (1e4 * rate_weight, input_rate_loss))
    return TuningProblem(
        plant=plant, controller=ctrl, train_tasks=train, val_tasks=val, ts=ts, params_to_tune=names, loss=loss,
        substeps=substeps, disturbance=_push(push, 0.3, n, range(0, n, 2)), disturbance_std=disturbance_std,
        optimizer=optax.adam(0.1), steps=30,
        description=f"{model}, {controller.__name__}: servo gains under +-{param_spread:.0%} mass mismatch and a push",
    )


def crane_servo_problem(**options) -> TuningProblem:
    """Tuning problem 2: crane `LagrangeCTC` K_alpha, K_beta (`servo_problem("crane", LagrangeCTC)`)."""
    return servo_problem("crane", LagrangeCTC, **options)
