"""Task sets: batches of closed-loop tasks with a leading task axis (docs/theory.md, section 5).

A `TaskSet` holds, per task, everything that distinguishes one closed-loop run of
`jaxctc.closed_loop` from another, as arrays with a leading batch axis of length B:

- the initial plant state (q0, qd0), consistent with the plant's constraints phi = 0, phi' = 0
  (3.2), (3.25) and on the task's reference at t = 0 (sigma = 0, sigma' = 0 (3.3));
- the servo params (the `ServoConstraint.params` pytree of the controller's task, e.g. the
  rest-to-rest reference {"start", "target", "T"} of the example models);
- the plant params (the plant `Model.params` pytree, e.g. masses scaled for a mismatch study);
- optional disturbance / measurement-noise keys (uint32 `jax.random` keys, (B, 2)).

`jaxctc.evaluate` vmaps `closed_loop` over this axis.  A TaskSet is a frozen dataclass
registered as a pytree (arrays dynamic, `meta` static), so it passes through jit and vmap.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .. import _config
from .._model import Model, ServoConstraint
from .._simulate import consistent_initial_conditions

__all__ = ["TaskSet", "MASS_KEYS"]

Array = jax.Array

#: Prefixes of the `jaxctc.natural.Mechanism` parameters that `TaskSet.sample` spreads by default:
#: masses (m_<name>) and rotary inertias (J_<name>).  Geometry stays nominal, so the plant and the
#: controller share their constraints and only the dynamics differ.
MASS_KEYS = ("m_", "J_")


def _leading(tree) -> Optional[int]:
    leaves = jax.tree_util.tree_leaves(tree)
    return None if not leaves else int(jnp.shape(leaves[0])[0])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TaskSet:
    """A batch of B closed-loop tasks (leading axis of every array leaf = task index).

    Fields:
        q0, qd0: (B, n) initial plant states.
        servo_params: pytree with leaves (B, ...): `ServoConstraint.params` of the controller's
            task for each task, or None (every task uses the controller's own servo params).
        plant_params: pytree with leaves (B, ...): the plant `Model.params` per task, or None
            (every task uses the plant's own params).
        keys: (B, 2) uint32 `jax.random` keys for the random disturbance / measurement noise of
            `closed_loop`, or None.
        meta: static, JSON-able description (a tuple of (name, value) pairs: model, seed, ...).

    `len(tasks)` is B; `tasks[i]` (an int: a batch of one task), `tasks[a:b]`, `tasks[[i, j]]`
    and `tasks[mask]` return sub-batches (TaskSets always keep their batch axis);
    `tasks.task(i)` gives one task's unbatched fields.
    """

    q0: Array
    qd0: Array
    servo_params: Any = None
    plant_params: Any = None
    keys: Optional[Array] = None
    meta: tuple = dataclasses.field(default=(), metadata=dict(static=True))

    def __post_init__(self):
        q0 = self.q0
        if isinstance(q0, (jax.Array, np.ndarray)) and not isinstance(q0, jax.core.Tracer):
            if q0.ndim != 2:
                raise ValueError(f"TaskSet: 'q0' must be (B, n) (a batch of initial states), got shape {q0.shape}")
            B = q0.shape[0]
            for name in ("qd0", "servo_params", "plant_params", "keys"):
                value = getattr(self, name)
                for leaf in jax.tree_util.tree_leaves(value):
                    if not hasattr(leaf, "shape") or isinstance(leaf, jax.core.Tracer):
                        continue
                    if leaf.ndim == 0 or leaf.shape[0] != B:
                        raise ValueError(
                            f"TaskSet: every leaf of '{name}' needs the leading task axis of length "
                            f"B = {B} (from q0), got a leaf of shape {leaf.shape}"
                        )
            if self.keys is not None and hasattr(self.keys, "shape") and self.keys.shape[1:] != (2,):
                raise ValueError(f"TaskSet: 'keys' must be (B, 2) uint32 jax.random keys, got shape {self.keys.shape}")

    # --- batch access -----------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(jnp.shape(self.q0)[0])

    def _map(self, fn) -> "TaskSet":
        data = {f: jax.tree_util.tree_map(fn, getattr(self, f)) for f in ("q0", "qd0", "servo_params", "plant_params", "keys")}
        return TaskSet(**data, meta=self.meta)

    def __getitem__(self, index) -> "TaskSet":
        if isinstance(index, (int, np.integer)):
            i = int(index)
            if not -len(self) <= i < len(self):
                raise IndexError(f"TaskSet: task index {i} out of range for {len(self)} tasks")
            index = slice(i % len(self), i % len(self) + 1)
        elif not isinstance(index, slice):
            index = np.asarray(index)
            if index.dtype != bool and not np.issubdtype(index.dtype, np.integer):
                raise TypeError(f"TaskSet: index with an int, a slice, integer indices or a bool mask, got {index.dtype}")
        return self._map(lambda x: x[index])

    def task(self, i: int) -> dict:
        """The unbatched data of task i: {"q0", "qd0", "servo_params", "plant_params", "key"}."""
        one = self[i]
        pick = lambda tree: jax.tree_util.tree_map(lambda x: x[0], tree)  # noqa: E731
        return dict(q0=one.q0[0], qd0=one.qd0[0], servo_params=pick(one.servo_params),
                    plant_params=pick(one.plant_params), key=None if one.keys is None else one.keys[0])

    def replace(self, **changes) -> "TaskSet":
        """A copy with some fields replaced."""
        return dataclasses.replace(self, **changes)

    def to_numpy(self) -> "TaskSet":
        """The same tasks with every leaf as a host numpy array."""
        return self._map(np.asarray)

    @staticmethod
    def concatenate(sets: Sequence["TaskSet"]) -> "TaskSet":
        """Join task sets along the task axis (same structure; `meta` of the first)."""
        if not sets:
            raise ValueError("TaskSet.concatenate: need at least one TaskSet")
        first = sets[0]
        data = {}
        for f in ("q0", "qd0", "servo_params", "plant_params", "keys"):
            data[f] = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, axis=0), *[getattr(s, f) for s in sets])
        return TaskSet(**data, meta=first.meta)

    @property
    def info(self) -> dict:
        """`meta` as a dict."""
        return dict(self.meta)

    # --- constructors -----------------------------------------------------------------------------
    @classmethod
    def from_example(cls, example, n: int = 1, *, servo: ServoConstraint | None = None, seed: int | None = None) -> "TaskSet":
        """n copies of an example's default task and initial state (nominal plant params)."""
        n = _check_count(n, "TaskSet.from_example")
        servo = example.servo if servo is None else servo
        tile = lambda x: jnp.broadcast_to(jnp.asarray(x), (n,) + jnp.shape(x))  # noqa: E731
        keys = None if seed is None else jax.random.split(jax.random.PRNGKey(seed), n)
        return cls(tile(example.q0), tile(example.qd0), jax.tree_util.tree_map(tile, servo.params),
                   jax.tree_util.tree_map(tile, example.model.params), keys,
                   meta=(("model", example.name), ("seed", seed), ("sampler", "from_example")))

    @classmethod
    def sample(
        cls,
        example,
        n: int,
        seed: int = 0,
        *,
        servo: ServoConstraint | None = None,
        target_radius: float = 0.1,
        start_radius: float = 0.0,
        duration_spread: float = 0.0,
        param_spread: float = 0.1,
        param_keys: Sequence[str] | None = None,
        disturbance_keys: bool = True,
        max_tries: int = 8,
        tol: float = 1e-10,
    ) -> "TaskSet":
        """Sample n random tasks around an example's default task (`jaxctc.models.get(name)`).

        The task is a rest-to-rest reference (servo params {"start", "target", "T", ...} of the
        example models, `jaxctc.models.rest_to_rest`: C^4, so every sampled reference is smooth):

        - target: the default target plus a point uniform in the ball of radius `target_radius`
          (in the reference's own units, e.g. metres and radians for the crane's
          (x_C, z_C, h_cc, alpha));
        - start: the default start plus a point uniform in the ball of radius `start_radius`
          (default 0: every task starts from the example's initial configuration);
        - duration T: the default times a factor uniform in [1 - duration_spread, 1 + duration_spread];
        - plant params: each entry of the keys in `param_keys` (default: masses and inertias,
          names starting with `MASS_KEYS`) times an independent factor uniform in
          [1 - param_spread, 1 + param_spread] (so |mismatch| is param_spread / 2 on average);
        - keys: independent `jax.random` keys for disturbances and noise (if `disturbance_keys`).

        Reachability: a task is kept only if a configuration with phi = 0 and sigma = 0 exists
        at t = 0 and at t = T (Newton projection of the example's q0 onto [phi; sigma] = 0, by
        `consistent_initial_conditions`); unreachable samples are redrawn (up to `max_tries`
        rounds).  The initial state is that projection at t = 0 (nearest configuration to the
        example's q0 on the reference, with velocities projected onto phi' = 0, sigma' = 0), so
        the servo error starts at zero to round-off.

        Arguments:
            example: a `jaxctc.models.Example`.
            n: number of tasks.
            seed: integer seed (the same seed gives the same task set).
            servo: the task form to sample (default `example.servo`); its params must be a dict
                with "start", "target" and "T".

        Returns:
            `TaskSet` with meta recording the model name, seed and sampling options.
        """
        n = _check_count(n, "TaskSet.sample")
        for name, v in (("target_radius", target_radius), ("start_radius", start_radius),
                        ("duration_spread", duration_spread), ("param_spread", param_spread)):
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"TaskSet.sample: '{name}' must be a finite number >= 0, got {v}")
        if duration_spread >= 1 or param_spread >= 1:
            raise ValueError("TaskSet.sample: 'duration_spread' and 'param_spread' must be < 1 (factors stay positive)")
        servo = example.servo if servo is None else servo
        ref = servo.params
        if not isinstance(ref, Mapping) or not {"start", "target", "T"} <= set(ref):
            raise ValueError(
                "TaskSet.sample: the task's servo params must be a dict with 'start', 'target' and 'T' "
                f"(a rest-to-rest reference), got {type(ref).__name__}"
                + (f" with keys {sorted(ref)}" if isinstance(ref, Mapping) else "")
            )
        model: Model = example.model
        params = model.params
        if param_keys is None:
            param_keys = [k for k in params if k.startswith(MASS_KEYS)] if isinstance(params, Mapping) else []
        else:
            missing = [k for k in param_keys if not isinstance(params, Mapping) or k not in params]
            if missing:
                raise ValueError(f"TaskSet.sample: the model has no params {missing}; it has {sorted(params)}")
        spreads = np.asarray([target_radius, start_radius, duration_spread, param_spread], jnp.result_type(float))
        key = jax.random.PRNGKey(int(seed))  # here, not in the program: any Python int seed, as before
        kept, total, keys = [], 0, None
        for attempt in range(max_tries):
            count = max(n - total, 1) if attempt == 0 else 2 * max(n - total, 1)
            sp, pp, q, qd, ok, round_keys = jax.device_get(_sample_round(
                model, servo, example.q0, example.qd0, key, attempt, spreads, tol, count=count, n=n,
                param_keys=tuple(param_keys), disturbance_keys=disturbance_keys))
            keys = round_keys if attempt == 0 else keys
            idx = np.flatnonzero(ok)[: n - total]
            if idx.size:
                kept.append(jax.tree_util.tree_map(lambda x: x[idx], (q, qd, sp, pp)))
                total += idx.size
            if total >= n:
                break
        if total < n:
            raise ValueError(
                f"TaskSet.sample: only {total} of {n} sampled tasks of {example.name!r} were reachable after "
                f"{max_tries} rounds; reduce target_radius ({target_radius}) or start_radius ({start_radius})"
            )
        q, qd, sp, pp = jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.concatenate(xs, axis=0)), *kept)
        keys = None if keys is None else jnp.asarray(keys)
        meta = (
            ("model", example.name), ("seed", int(seed)), ("sampler", "sample"),
            ("target_radius", float(target_radius)), ("start_radius", float(start_radius)),
            ("duration_spread", float(duration_spread)), ("param_spread", float(param_spread)),
            ("param_keys", tuple(param_keys)),
        )
        return cls(q, qd, sp, pp, keys, meta=meta)


@_config.jit(static_argnames=("count", "n", "param_keys", "disturbance_keys"))
def _sample_round(model: Model, servo: ServoConstraint, q0, qd0, key, attempt, spreads, tol, *, count, n,
                  param_keys, disturbance_keys):
    """One round of `TaskSet.sample` as one program: `count` draws (references and plant params),
    each projected onto the reference at t = 0 and t = T (`_on_reference`); and the n
    disturbance keys.  Returns (servo params, plant params, q, qd, reachable, keys or None)."""
    f = jnp.result_type(float)
    target_radius, start_radius, duration_spread, param_spread = spreads
    ref, params = servo.params, model.params
    k_draw, k_dist = jax.random.split(key)
    start0, target0, T0 = (jnp.asarray(ref[name], f) for name in ("start", "target", "T"))

    def ball(k, radius, like):
        d = int(np.prod(like.shape)) if like.ndim else 1
        kd, kr = jax.random.split(k)
        v = jax.random.normal(kd, (count, d), f)
        v = v / jnp.linalg.norm(v, axis=1, keepdims=True)
        r = radius * jax.random.uniform(kr, (count, 1), f) ** (1.0 / d)
        return like[None] + (r * v).reshape((count,) + like.shape)

    tile = lambda v: jnp.broadcast_to(jnp.asarray(v), (count,) + jnp.shape(v))  # noqa: E731
    ks = jax.random.split(jax.random.fold_in(k_draw, attempt), 4 + len(param_keys))
    sp = {name: tile(v) for name, v in ref.items()}
    sp["start"] = ball(ks[0], start_radius, start0)
    sp["target"] = ball(ks[1], target_radius, target0)
    sp["T"] = T0 * jax.random.uniform(ks[2], (count,) + T0.shape, f, 1 - duration_spread, 1 + duration_spread)
    pp = {name: tile(v) for name, v in params.items()} if isinstance(params, Mapping) else \
        jax.tree_util.tree_map(tile, params)
    for j, name in enumerate(param_keys):
        v = jnp.asarray(params[name])
        fac = jax.random.uniform(ks[4 + j], (count,) + v.shape, v.dtype, 1 - param_spread, 1 + param_spread)
        pp[name] = v[None] * fac
    # the projections at t = 0 and at t = T as one batch of 2 count (one Newton loop in the program)
    twice = lambda tree: jax.tree_util.tree_map(lambda x: jnp.concatenate([x, x]), tree)  # noqa: E731
    t = jnp.concatenate([jnp.zeros((count,), f), jnp.asarray(sp["T"], f).reshape(count, -1)[:, 0]])
    q, qd, ok = jax.vmap(lambda pp, sp, t: _on_reference(model, servo, q0, qd0, pp, sp, t, tol))(twice(pp), twice(sp), t)
    q, qd, ok0, okT = q[:count], qd[:count], ok[:count], ok[count:]
    keys = jax.random.split(k_dist, n) if disturbance_keys else None
    return sp, pp, q, qd, ok0 & okT, keys


def _check_count(n, where) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"{where}: the number of tasks must be a positive integer, got {n!r}")
    return int(n)


def _on_reference(model: Model, servo: ServoConstraint, q0, qd0, plant_params, servo_params, t, tol):
    """Project (q0, qd0) onto phi = 0, sigma = 0 (and phi' = 0, sigma' = 0) at time t.

    The augmented constraint [phi(q, t); sigma(q, t)] is handed to
    `consistent_initial_conditions` through a stand-in model (identity mass, no forces): the
    minimum-norm Gauss-Newton projection then lands on the nearest configuration on the
    reference.  Returns (q, qd, ok)."""
    plant = model.replace(params=plant_params)
    task = servo.replace(params=servo_params)
    n = q0.shape[0]

    def aug(q, tt, _p):
        return jnp.concatenate([plant.phi(q, tt), task(q, tt)])

    stand_in = Model(mass=jnp.eye(n, dtype=q0.dtype), forces=lambda q, qd, tt, p: jnp.zeros_like(q),
                     inputs=jnp.zeros((n, 1), q0.dtype), constraints=aug)
    proj = consistent_initial_conditions(stand_in, q0, qd0, t, tol=tol, throw=False)
    return proj.q, proj.qd, proj.status == 0
