"""Gradient tuning of stabilisation and servo gains with optax (docs/theory.md, section 5).

`closed_loop` is one `lax.scan`, so a loss of its `Trajectory` differentiates with `jax.grad` back
to the gains: the plant's Baumgarte gains alpha, beta (3.27), the servo gains K_alpha, K_beta of
`LagrangeCTC` (3.31), or the PD gains K_P, K_D of `DiscretizationCTC` (docs/theory.md, section
4B).  `tune` runs `optax` on the batch-mean loss over a `jaxctc.TaskSet` (`jax.vmap` of
`closed_loop` over tasks) and returns a `TuneResult`.  Losses: `losses`; shipped tuning
problems: `jaxctc.models.baumgarte_problem`, `servo_problem`, `crane_servo_problem`; command
line: ``jaxctc tune``; loss curves: `jaxctc.plot.plot_tuning`.

How the gradient is computed
----------------------------
- Newton solves (`DiscretizationCTC`, one per sample) are differentiated implicitly: `newton`
  wraps its iterations in `jax.lax.custom_root` (reverse mode through `lax.while_loop` is not
  defined, so a working gradient is the proof that the loop is never unrolled).
- Mode (`gradient=`): "reverse" is `jax.value_and_grad` per task; "forward" is `jax.jacfwd`, one
  JVP per scalar of theta, batched with `jax.vmap` so the primal rollout is computed once and no
  residuals are stored (memory of the order of the forward pass).  "auto" (default) takes forward
  mode for p <= FORWARD_MAX_PARAMS scalar parameters without ``remat``, reverse mode
  otherwise; ``LoopOptions(remat=True)`` wraps the scan body of `closed_loop` in `jax.checkpoint` (the
  backward pass stores only the carry per step: memory bounded for any number of parameters and
  independent of RK4 stages, Newton iterations and Jacobians; bench/tune_memory.py).  Measured
  time and memory of the three: bench/RESULTS.md, W3.  All give the same gradient to round-off.
- Positivity: the optimiser works on unconstrained theta, g = g0 exp(theta) ("log") or
  g = g0 softplus(theta + c) / softplus(c) with c = log(e - 1) ("softplus"), theta0 = 0,
  elementwise for scalar and vector gains (one step is a *relative* change of every gain).  An
  (l, l) initial value (e.g. K_alpha = 20 I) is tuned as K = L L^T + eps I, L lower triangular
  with positive diagonal (same map, relative to the Cholesky factor of K0) and free off-diagonal.
- Masking: a task whose rollout status is not all SUCCESS, or whose loss or gradient is not
  finite, gets loss 0 and gradient 0 through `jnp.where` (a select: a NaN never reaches the
  update) before the batch reduction, once before and once after differentiation (the "double
  where").  The mean is over the unmasked tasks; `TuneResult.masked` counts the masked ones per
  step; if every task is masked the update is zero.
- Cost: one gradient evaluation per optimiser step; the validation losses and the final train
  loss are forward passes only.

Names of tunable parameters (`params_to_tune`)
----------------------------------------------
"plant.alpha", "plant.beta"          Baumgarte gains of the plant integrator (3.27)-(3.28)
"controller.k_alpha", "controller.k_beta"   servo gains of `LagrangeCTC` (3.31), scalar or (l, l)
"controller.alpha", "controller.beta"       Baumgarte gains of `LagrangeCTC`'s own model (3.27)
"controller.kp", "controller.kd"     PD gains of `DiscretizationCTC`, scalar or (l,)
Any other "plant.<field>" / "controller.<field>" holding a positive array also works
(e.g. "plant.model.params.m_payload"); dotted paths walk dataclass fields and dict keys.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import _config
from .evaluate import configure
from .._numerics.loops import entangle
from .gains import GainMap
from .losses import tracking_loss
from .._options import LoopOptions
from .._simulate import Plant, Trajectory, closed_loop
from .._status import Status
from .. import _checks as checks
from .tasks import TaskSet

__all__ = ["TuneResult", "tune", "tuning_objective", "gradient_mode", "FORWARD_MAX_PARAMS",
           "GainMap"]

Array = jax.Array

#: `gradient="auto"` uses forward mode up to this many scalar parameters (reverse mode costs a few
#: forward passes whatever their number; forward mode about one or two more per parameter).
FORWARD_MAX_PARAMS = 4

#: `tune` warns when the final train loss exceeds the initial one by more than this relative
#: amount (round-off between the compiled gradient step and the forward pass is ~1e-15).
LOSS_RISE_RTOL = 1e-9

# ------------------------------------------------------------------------------------------------
# Tasks, objective and optimisation


def _check_tasks(tasks, argument: str) -> TaskSet:
    if not isinstance(tasks, TaskSet):
        raise TypeError(
            f"tune: '{argument}' must be a jaxctc.TaskSet, got {type(tasks).__name__}; build one with "
            "jaxctc.TaskSet(q0, qd0, servo_params=..., plant_params=..., keys=...) (leading task axis B), "
            "TaskSet.sample or TaskSet.from_example"
        )
    return tasks


def _task_data(tasks, seed: int, argument: str = "tasks"):
    """(q0, qd0, servo_params, plant_params, keys) of a `TaskSet`, leading axis B, float arrays in
    JAX's default float dtype; keys from `seed` when the task set has none."""
    _check_tasks(tasks, argument)
    dtype = jnp.result_type(float)
    q0, qd0 = jnp.asarray(tasks.q0), jnp.asarray(tasks.qd0)
    if dtype == jnp.float64 and jnp.float32 in (q0.dtype, qd0.dtype):
        q0, qd0 = checks.warn_float32((q0, qd0), f"tune: {argument}",
                                      reason="jaxctc computes in float64 (the model's data are float64)")
    q0, qd0 = jnp.asarray(q0, dtype), jnp.asarray(qd0, dtype)
    if qd0.shape != q0.shape:  # (q0 is (B, n): checked by TaskSet)
        raise ValueError(f"tune: task 'q0', 'qd0' must both be (B, n), got {q0.shape} and {qd0.shape}")
    keys = jax.random.split(jax.random.PRNGKey(int(seed)), len(q0)) if tasks.keys is None else tasks.keys
    return q0, qd0, tasks.servo_params, tasks.plant_params, keys


def tuning_objective(
    plant: Plant,
    controller: Any,
    tasks: TaskSet,
    ts: Array,
    *,
    params_to_tune: Sequence[str],
    loss: Callable[[Trajectory], Array] = tracking_loss,
    substeps: int = 1,
    options: LoopOptions | None = None,
    seed: int = 0,
    parametrization: str = "log",
    gradient: str = "auto",
):
    """The masked batch-mean loss of `tune` and its gradient, as pure functions of theta.

    Arguments: as `tune` (`tasks`: the train `TaskSet`).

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
    _config.require_x64("tuning_objective")
    plant = Plant.of(plant, "tune")
    opts = LoopOptions.of(options, "tune").only(
        ("disturbance", "disturbance_std", "noise_std", "divergence", "delay", "unroll", "remat"), "tune")
    checks.controller_gains(controller, f"tune: {type(controller).__name__}")
    checks.controller_gains(plant, "tune: plant")
    gmap = GainMap.create(plant, controller, params_to_tune, parametrization)
    theta0 = gmap.init()
    mode = gradient_mode(gradient, theta0, opts.remat)
    data = _task_data(tasks, seed)
    dtype = jnp.result_type(float)
    ts = jnp.asarray(ts, dtype)
    substeps = checks.positive_int(substeps, "substeps", "tune")

    def task_loss(theta, q0_i, qd0_i, sp_i, pp_i, key_i):
        pl, ct = gmap.apply(theta, *configure(plant, controller, sp_i, pp_i))
        # the start differentiated (a zero tangent) like the gains: the closed loop's state has a
        # tangent from the first step, so jvp / linearize trace its step once (`_loops`)
        q0_i, qd0_i = entangle((q0_i, qd0_i), theta)
        roll = closed_loop(pl, ct, q0_i, qd0_i, ts, substeps=substeps, options=opts, key=key_i,
                           throw=False)  # failed tasks are masked, not raised
        value = jnp.asarray(loss(roll), dtype)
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

    def masked_mean(vals, ok):
        vals = jnp.where(ok, vals, 0.0)
        count = jnp.maximum(jnp.sum(ok), 1).astype(dtype)
        return jnp.sum(vals) / count, count, vals

    def value_and_grad(theta, data):
        B = data[0].shape[0]
        vg = jax.vmap(task_value_and_grad, in_axes=(None, 0, 0, 0, 0, 0))
        (vals, ok), grads = vg(theta, *data)
        finite_g = jnp.all(jnp.stack([jnp.all(jnp.isfinite(g.reshape(B, -1)), axis=1)
                                      for g in jax.tree_util.tree_leaves(grads)]), axis=0)
        ok = ok & finite_g
        # second where (after differentiation, before reduction): a select, so NaN cannot leak
        mean, count, vals = masked_mean(vals, ok)
        grads = jax.tree_util.tree_map(lambda g: jnp.where(ok.reshape((B,) + (1,) * (g.ndim - 1)), g, 0.0), grads)
        grad = jax.tree_util.tree_map(lambda g: jnp.sum(g, axis=0) / count, grads)
        return mean, grad, vals, ok

    def batch_loss(theta, data):
        vals, ok = jax.vmap(task_loss, in_axes=(None, 0, 0, 0, 0, 0))(theta, *data)
        mean, _, vals = masked_mean(vals, ok)
        return mean, vals, ok

    return gmap, theta0, value_and_grad, batch_loss, data


def _check_starts(plant, data, t0) -> None:
    """ValueError before any rollout when no train task has a usable start: every one is
    inconsistent with phi = 0, phi' = 0 (beyond the consistency tolerance, 1e-6) or not finite."""
    q0, qd0, _, pp, _ = data

    def one(q, qd, pp_i):
        model = plant.model if pp_i is None else plant.model.replace(params=pp_i)
        return checks.consistency_status(model, q, qd, t0)

    bad = np.flatnonzero(np.asarray(jax.vmap(one)(q0, qd0, pp)) != Status.SUCCESS)
    if bad.size == len(q0):
        raise ValueError(
            f"tune: every one of the {len(q0)} train tasks is masked before the first step: every start is "
            f"inconsistent with phi = 0, phi' = 0 (max abs > {checks.CONSISTENCY_TOL:g}) or not finite; project "
            "the starts with jaxctc.consistent_initial_conditions")


def _check_step(k: int, mean: float, n_masked: int, B: int, theta, gmap) -> None:
    """ValueError when step k had every task masked, a non-finite loss, or left non-finite gains."""
    if n_masked >= B:
        raise ValueError(
            f"tune: every one of the {B} train tasks is masked at step {k} (its rollout failed: inconsistent or "
            "non-finite start, a failed solve, divergence, or a non-finite loss or gradient), so there is nothing "
            "to learn from; check the tasks with jaxctc.evaluate (per-task status) and the initial gains")
    if not np.isfinite(mean):
        raise ValueError(f"tune: the batch loss is not finite at step {k} ({mean})")
    bad = [n for n, v in theta.items() if not np.all(np.isfinite(np.asarray(v)))]
    if bad:
        raise ValueError(
            f"tune: the gains {bad} became non-finite in the update of step {k} (theta = "
            f"{ {n: np.asarray(theta[n]).tolist() for n in bad} }); check the optimizer (a NaN or inf learning "
            "rate?)")


def _warn_if_loss_rose(initial: float, final: float, steps: int, masked: tuple, theta0, grad, theta1) -> None:
    """RuntimeWarning when the train loss at the final gains exceeds the one at the initial gains
    (beyond `LOSS_RISE_RTOL`): the optimizer climbed the loss.  The apparent step of the first
    update, s = -<update, gradient> / |gradient| (the update's length along the descent direction,
    in theta; about the learning rate for adam, lr |gradient| for sgd), tells a negative step
    size (s < 0) from a too large one (s > 0)."""
    if not final > initial + LOSS_RISE_RTOL * max(abs(initial), abs(final)):
        return
    g = np.concatenate([np.ravel(np.asarray(x, np.float64)) for x in jax.tree_util.tree_leaves(grad)])
    d = np.concatenate([np.ravel(np.asarray(b, np.float64) - np.asarray(a, np.float64))
                        for a, b in zip(jax.tree_util.tree_leaves(theta0), jax.tree_util.tree_leaves(theta1))])
    gnorm = float(np.linalg.norm(g))
    along = -float(d @ g) / gnorm if gnorm > 0 else float("nan")
    if along < 0:
        why = ("negative: the updates go up the gradient, the step size (learning rate) looks negative (optax "
               "optimizers descend with a positive one)")
    elif along > 0:
        why = "positive, yet the loss rose: the step size (learning rate) looks too large; try a smaller one"
    else:
        why = "undefined (zero gradient at the first step): the step size looks negative or too large"
    note = (f" (the means are over the unmasked tasks: {masked[0]} masked at the start, {masked[1]} at the end)"
            if masked[0] != masked[1] else "")
    warnings.warn(
        f"tune: the train loss rose over the run, from {initial:.6g} at the start (initial gains) to {final:.6g} "
        f"at the end (after {steps} steps, x{final / initial if initial else float('inf'):.3g}){note}; the "
        f"optimizer's apparent step at the first update (-<update, gradient> / |gradient|, in theta) is "
        f"{along:.3g} (|update| {float(np.linalg.norm(d)):.3g}), {why}", RuntimeWarning, stacklevel=3)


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
        compile_time: seconds of the first call of each compiled function: the initial
            validation (forward pass; trace + compile + one run) and the first gradient step
            (trace + compile + one step).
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
        """JSON-able summary: every field but theta, plant, controller (arrays as nested lists)."""
        def plain(v):
            if isinstance(v, dict):
                return {k: np.asarray(x).tolist() for k, x in v.items()}
            return v.tolist() if isinstance(v, np.ndarray) else v

        return {f.name: plain(getattr(self, f.name)) for f in dataclasses.fields(self)
                if f.name not in ("theta", "plant", "controller")}


def tune(
    plant: Plant,
    controller: Any,
    train_tasks: TaskSet,
    ts: Array,
    *,
    params_to_tune: Sequence[str],
    loss: Callable[[Trajectory], Array] = tracking_loss,
    optimizer: optax.GradientTransformation | None = None,
    steps: int = 50,
    val_tasks: TaskSet | None = None,
    val_every: int = 0,
    seed: int = 0,
    substeps: int = 1,
    options: LoopOptions | None = None,
    parametrization: str = "log",
    gradient: str = "auto",
    callback: Callable | None = None,
) -> TuneResult:
    """Tune gains by gradient descent on the batch-mean closed-loop loss (docs/theory.md, section 5).

    Each step runs `closed_loop` for every train task (`jax.vmap`), takes per-task losses and
    their gradients (forward or reverse mode, `gradient_mode`; through the RK4 plant, the
    controller's linear solves and, for `DiscretizationCTC`, its Newton solves by implicit
    differentiation), masks failed tasks, averages and applies one optax update to the
    unconstrained parameters theta.  That is one gradient evaluation per step; the validation
    losses and the final train loss are forward passes (no gradient).

    Arguments:
        plant: the `Plant` (its model's params are replaced per task by the task's plant params).
        controller: `LagrangeCTC`, `DiscretizationCTC` or any `closed_loop` controller dataclass
            (its servo params are replaced per task by the task's servo params).
        train_tasks: a `jaxctc.TaskSet` (q0, qd0 (B, n); optional servo_params, plant_params,
            keys with leading axis B).
        ts: (N,) control sample times.
        params_to_tune: names like "controller.k_beta", "plant.alpha" (see the module docstring);
            the initial values are the plant's / controller's current values (must be positive;
            (l, l) values are tuned as positive definite matrices).
        loss: per-task loss(rollout) -> scalar (`tracking_loss`, `weighted(...)`, ...).
        optimizer: an optax transformation on theta (default ``optax.adam(0.05)``: with the
            default log parametrisation about 5 % relative change per step).
        steps: number of updates.
        val_tasks: optional held-out `TaskSet`, evaluated (forward only) before the first step,
            every `val_every` steps (0: only at the start and the end) and after the last step.
        seed: seed of the per-task disturbance / noise keys when a task set has none (the
            validation set's keys use seed + 1).
        substeps: plant RK4 steps per control interval.
        options: the `LoopOptions` of `closed_loop`, the same for every task (the random
            disturbance and noise use the task's key, fixed over the steps, so the loss is
            smooth; ``remat=True`` bounds gradient memory on long rollouts in reverse mode and,
            with gradient="auto", selects reverse mode; a diverged task is masked like a failed
            one).  ``save`` must be "all".
        parametrization: "log" (default) or "softplus", see the module docstring.
        gradient: "auto" (default), "forward" or "reverse" (module docstring, "Mode").
        callback: optional callback(step, loss, gains, masked) called after every step.

    Returns:
        `TuneResult`.

    Warns:
        RuntimeWarning: when the train loss at the final gains is above the loss at the initial
            gains (beyond round-off, `LOSS_RISE_RTOL`): the message names both losses and the
            optimizer's apparent step at the first update (its length along -gradient: negative
            for a negative learning rate such as ``optax.adam(-0.1)``, positive for one too large).

    Raises:
        ValueError: when every train task is masked at a step (inconsistent or non-finite starts,
            or gains that make every rollout fail: nothing to learn from), or when the loss or
            the gains become non-finite (e.g. a NaN learning rate), naming the step.
    """
    _config.require_x64("tune")
    t_start = time.perf_counter()
    steps = int(steps)
    if steps < 0:
        raise ValueError(f"tune: 'steps' must be >= 0, got {steps}")
    _check_tasks(train_tasks, "train_tasks")
    val_data = None if val_tasks is None else _task_data(_check_tasks(val_tasks, "val_tasks"), seed + 1)
    gmap, theta, value_and_grad, batch_loss, data = tuning_objective(
        plant, controller, train_tasks, ts, params_to_tune=params_to_tune, loss=loss, substeps=substeps,
        options=options, seed=seed, parametrization=parametrization, gradient=gradient)
    _check_starts(Plant.of(plant, "tune"), data, jnp.asarray(ts, jnp.result_type(float))[0])
    opt = optax.adam(0.05) if optimizer is None else optimizer
    with jax.numpy_dtype_promotion("standard"):
        opt_state = opt.init(theta)

    def update(theta, opt_state, data):
        mean, grad, _, ok = value_and_grad(theta, data)
        grad = jax.tree_util.tree_map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grad)
        with jax.numpy_dtype_promotion("standard"):  # optax mixes int step counts and floats
            updates, opt_state = opt.update(grad, opt_state, theta)
            theta = optax.apply_updates(theta, updates)
        return theta, opt_state, mean, jnp.sum(~ok), grad

    def forward_loss(theta, data):
        mean, _, ok = batch_loss(theta, data)
        return mean, jnp.sum(~ok)

    # one compiled forward pass serves the validation set and the final train loss (the same
    # compilation when both task sets have the same shapes)
    step, forward = _config.jit(update), _config.jit(forward_loss)
    val_steps, val_hist, val_masked = [], [], []

    def validate(k, theta):
        if val_data is not None:
            v, nm = forward(theta, val_data)
            val_steps.append(k), val_hist.append(float(v)), val_masked.append(int(nm))

    t0 = time.perf_counter()
    validate(0, theta)  # the first call of the forward pass: trace + compile (+ one run)
    compile_time = time.perf_counter() - t0
    losses, masked = [], []
    first = None  # (theta before, gradient, theta after) of the first update: the optimizer's apparent step
    for k in range(steps):
        t0 = time.perf_counter()
        before = theta
        theta, opt_state, mean, nm, grad = step(theta, opt_state, data)
        if k == 0:
            first = (before, grad, theta)
        _check_step(k, float(mean), int(nm), len(data[0]), theta, gmap)
        losses.append(float(mean)), masked.append(int(nm))
        if k == 0:  # the first gradient step: trace + compile (+ one run)
            compile_time += time.perf_counter() - t0
        if callback is not None:
            callback(k, float(mean), {n: np.asarray(v) for n, v in gmap.value(theta).items()}, int(nm))
        if val_every and (k + 1) % val_every == 0 and k + 1 < steps:
            validate(k + 1, theta)
    if steps > 0:
        validate(steps, theta)
    final, nm = forward(theta, data)  # train loss at the final gains
    final = float(final)
    _check_step(steps, final, int(nm), len(data[0]), theta, gmap)
    if steps > 0:
        _warn_if_loss_rose(losses[0], final, steps, (masked[0], int(nm)), *first)
    gains = {n: np.asarray(v) for n, v in gmap.value(theta).items()}
    init_gains = {n: np.asarray(v) for n, v in gmap.value(gmap.init()).items()}
    pl, ct = gmap.apply(theta, Plant.of(plant, "tune"), controller)
    return TuneResult(
        gains=gains, initial_gains=init_gains, loss_history=np.asarray(losses, np.float64), final_loss=final,
        val_steps=np.asarray(val_steps, np.int64), val_history=np.asarray(val_hist, np.float64),
        masked=np.asarray(masked, np.int64), val_masked=np.asarray(val_masked, np.int64),
        wall_time=time.perf_counter() - t_start, compile_time=compile_time,
        theta={n: np.asarray(v) for n, v in theta.items()}, plant=pl, controller=ct,
    )
