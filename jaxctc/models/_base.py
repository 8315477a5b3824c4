"""The `Example` container, its constructor `example` and the smooth rest-to-rest reference shared
by the example models."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Optional, Union

import jax
import jax.numpy as jnp

from .._model import Model, ServoConstraint, validate_servo
from ..natural import Mechanism

__all__ = ["Example", "example", "smoothstep9", "rest_to_rest", "CLI_DEFAULT_KEYS", "si_units"]

#: keys of `Example.cli_defaults` (each optional; the command line has a fallback for each)
CLI_DEFAULT_KEYS = ("disturbance", "noise", "horizon", "dt", "gains")

Array = jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class Example:
    """A ready-to-run example: model, default task and consistent initial state (build one with
    `example`, which checks the fields against each other).

    Fields:
        name: registry name.
        model: the `jaxctc.Model` (3.1)-(3.2).
        servo: the default task, a `jaxctc.ServoConstraint` (3.3).
        q0, qd0: (n,) initial state ON the default reference at t = 0: phi = phi' = 0 and
            sigma = sigma' = 0 (to round-off).
        t_final: suggested horizon in seconds (the reference motion ends before it).
        tasks: {name: ServoConstraint}, alternative task forms (the default is one of them).
        mechanism: the `jaxctc.natural.Mechanism` that built the model (for drawings:
            ``mechanism.drawing()``).
        description: one paragraph: what it is, its inputs and task.
        extras: model-specific extras (e.g. selector matrices, closed-form exact inputs).
        structure: {task name: {"relative_degree": (r_1, ..., r_l), "realisation": "orthogonal" |
            "tangential" | "mixed"}}, the `jaxctc.task_structure` of each task at (q0, qd0, 0)
            stored as static metadata (no compilation to read it; tests/test_cli.py checks it
            against `jaxctc.task_structure`).  `jaxctc models` prints it with the controller the
            shared rule (that of `jaxctc.auto_controller`) picks from it; ``jaxctc evaluate --controller auto``
            applies the same rule to `jaxctc.task_structure` at the start (docs/theory.md, section 4).
        cli_defaults: the command line's defaults for this model (`CLI_DEFAULT_KEYS`):
            "disturbance" and "noise" (std, generalised force / measurement), "horizon" and "dt"
            (s; horizon default: t_final) and "gains" ({controller: {gain name: value}}, controller
            "lagrange", "derivative_array" or "discretization"), chosen so that
            ``jaxctc evaluate --model NAME`` with defaults succeeds.  The settling threshold is
            not per model: `jaxctc.DEFAULT_SETTLE_TOL`.
    """

    name: str
    model: Model
    servo: ServoConstraint
    q0: Array
    qd0: Array
    t_final: float
    tasks: Mapping[str, ServoConstraint]
    mechanism: Optional[Mechanism] = None
    description: str = ""
    extras: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    structure: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)
    cli_defaults: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def replace(self, **changes) -> "Example":
        """A copy with some fields replaced."""
        return dataclasses.replace(self, **changes)

    def task_info(self, task: Optional[str] = None) -> Mapping[str, Any]:
        """The stored `structure` entry of task `task` (default: the default task), plus
        "controller": the one ``--controller auto`` picks ("lagrange" for an orthogonal
        realisation, "derivative_array" otherwise) and "why" (one line)."""
        name = self.default_task if task is None else task
        if name not in self.structure:
            raise ValueError(f"Example {self.name!r}: no stored structure for task {name!r}; tasks: {list(self.tasks)}")
        return task_info(self.structure[name])

    @property
    def default_task(self) -> str:
        """Name of the default task (the entry of `tasks` that is `servo`)."""
        for k, v in self.tasks.items():
            if v is self.servo:
                return k
        return "custom"

    @property
    def dims(self):
        """`jaxctc.Dims` (n, m, l) of the model at q0."""
        return self.model.dims(self.q0)


#: realisations a `Example.structure` entry may name (`jaxctc.task_structure`)
REALISATIONS = ("orthogonal", "tangential", "mixed")

#: controllers an `Example.cli_defaults` "gains" entry may name
CLI_CONTROLLERS = ("lagrange", "derivative_array", "discretization")


def example(
    model: Union[Model, Mechanism],
    servo: Union[ServoConstraint, str],
    q0,
    qd0,
    t_final: float,
    *,
    name: Optional[str] = None,
    tasks: Optional[Mapping[str, ServoConstraint]] = None,
    mechanism: Optional[Mechanism] = None,
    description: str = "",
    extras: Optional[Mapping[str, Any]] = None,
    structure: Optional[Mapping[str, Mapping[str, Any]]] = None,
    cli_defaults: Optional[Mapping[str, Any]] = None,
) -> Example:
    """Build and check an `Example`: a model, its default task and a consistent initial state.

    Every shipped model (``jaxctc.models.get(name)``) is made by this function.  To make a model
    of your own usable like them, write a factory with no required arguments that returns
    ``jaxctc.models.example(...)``, e.g. a point mass driven by two forces along a reference:

        import jax.numpy as jnp
        import jaxctc
        from jaxctc.natural import Mechanism

        def sigma(q, t, ref):  # sigma(q, t, params) -> (l,): the point follows the reference
            return q - jaxctc.models.rest_to_rest(t, ref["start"], ref["target"], ref["T"])

        def point_mass():
            mech = Mechanism(name="point_mass")
            mech.point("p")
            mech.point_mass("p", 1.0)
            mech.force("p", (1.0, 0.0), name="Fx")
            mech.force("p", (0.0, 1.0), name="Fz")
            ref = {"start": jnp.array([0.0, 0.0]), "target": jnp.array([0.3, 0.1]), "T": jnp.array(2.0)}
            return jaxctc.models.example(mech, jaxctc.ServoConstraint(sigma, ref), ref["start"], None, 2.5)

    (define the task functions at module level, not inside the factory, so that jit caches
    recognise them).  ``ex = point_mass()`` then serves wherever a shipped Example does:
    ``tasks = jaxctc.TaskSet.sample(ex, B)`` (it needs the default task's params to be a
    rest-to-rest reference, a dict with "start", "target" and "T" as above), then
    ``jaxctc.evaluate(jaxctc.Plant(ex.model), jaxctc.LagrangeCTC(ex.model, ex.servo), tasks, ts)``.
    The command line (``jaxctc evaluate --model NAME``) takes a model's defaults from its
    `cli_defaults` and ``--controller auto``'s choice from its `structure`.  The factory's
    keyword arguments, if any, are the model's options (the overrides of
    ``jaxctc.models.get(name, **overrides)``).

    Arguments:
        model: the `jaxctc.Model`, or the `jaxctc.natural.Mechanism` that describes it (then
            built with ``mechanism.build()`` and stored as `Example.mechanism`).
        servo: the default task: a `jaxctc.ServoConstraint`, or the name of one in `tasks`.
        q0: (n,) initial configuration, on the constraints and the default reference at t = 0
            (phi = 0, sigma = 0); not projected here (`jaxctc.consistent_initial_conditions`
            does that).  Converted to a float array.
        qd0: (n,) initial velocity (phi' = sigma' = 0), or None for a start at rest (zeros).
        t_final: suggested horizon in seconds, finite and > 0.
        name: the registry / display name; default the mechanism's name, else "custom".
        tasks: {name: ServoConstraint}, every task form of the model, the default one among
            them; default {"default": servo}.
        mechanism: the `jaxctc.natural.Mechanism` of `model` (for drawings), when `model` is a
            `Model` built from one.
        description: one paragraph: what it is, its inputs and task.
        extras: model-specific extras (selector matrices, closed-form solutions, ...); default {}.
        structure: {task name: {"relative_degree": (r_1, ..., r_l), "realisation":
            "orthogonal" | "tangential" | "mixed"}}, each task's `jaxctc.task_structure` at
            (q0, qd0, 0), stored so that ``jaxctc models`` and ``--controller auto`` need not
            compute it; default {} (not stored).
        cli_defaults: the command line's defaults for the model, keys among `CLI_DEFAULT_KEYS`
            ("disturbance", "noise", "horizon", "dt", "gains" = {controller: {gain: value}});
            default {} (the command line's fallbacks).
    Returns:
        the `Example` (read-only: use ``ex.replace(...)`` / ``model.replace(params=...)``).
    Raises:
        TypeError / ValueError naming the argument: a model or task of the wrong type, a default
        task not among `tasks`, q0 / qd0 of the wrong shape for the model, a task with other
        than one servo-constraint per input, a bad `t_final`, or `structure` / `cli_defaults`
        entries that do not name its tasks, keys and controllers.
    """
    where = "jaxctc.models.example"
    if isinstance(model, Mechanism):
        if mechanism is not None and mechanism is not model:
            raise ValueError(f"{where}: 'model' is a Mechanism and 'mechanism' another one; give one of them")
        mechanism, model = model, model.build()
    if not isinstance(model, Model):
        raise TypeError(f"{where}: argument 'model' must be a jaxctc.Model or a jaxctc.natural.Mechanism, "
                        f"got {type(model).__name__}")
    if mechanism is not None and not isinstance(mechanism, Mechanism):
        raise TypeError(f"{where}: argument 'mechanism' must be a jaxctc.natural.Mechanism or None, "
                        f"got {type(mechanism).__name__}")
    if name is None:
        name = mechanism.name if mechanism is not None else "custom"
    if not isinstance(name, str) or not name:
        raise TypeError(f"{where}: argument 'name' must be a non-empty string, got {name!r}")
    tasks, servo = _tasks(tasks, servo, where)
    q0, qd0 = _start(model, mechanism, q0, qd0, where)
    dims = model.dims(q0)  # checked by _start; kept with the model (later runs do not trace it again)
    for key, task in tasks.items():
        validate_servo(task, q0, dims, f"{where}: task {key!r} (of 'tasks'/'servo')")
    try:
        t_final = float(t_final)
    except (TypeError, ValueError):
        raise TypeError(f"{where}: argument 't_final' must be a number of seconds, got {t_final!r}") from None
    if not (math.isfinite(t_final) and t_final > 0):
        raise ValueError(f"{where}: argument 't_final' must be finite and > 0, got {t_final}")
    structure = {} if structure is None else structure
    _check_structure(structure, tasks, dims.l, where)
    cli_defaults = {} if cli_defaults is None else cli_defaults
    _check_cli_defaults(cli_defaults, where)
    if not isinstance(description, str):
        raise TypeError(f"{where}: argument 'description' must be a string, got {type(description).__name__}")
    if extras is not None and not isinstance(extras, Mapping):
        raise TypeError(f"{where}: argument 'extras' must be a dict or None, got {type(extras).__name__}")
    return Example(name=name, model=model, servo=servo, q0=q0, qd0=qd0, t_final=t_final, tasks=tasks,
                   mechanism=mechanism, description=description, extras={} if extras is None else extras,
                   structure=structure, cli_defaults=cli_defaults)


def _tasks(tasks, servo, where):
    """(tasks, default servo) of `example`: the default task resolved and checked to be among them."""
    if tasks is None:
        if not isinstance(servo, ServoConstraint):
            raise TypeError(f"{where}: argument 'servo' must be a jaxctc.ServoConstraint (or, with 'tasks', the "
                            f"name of one of them), got {type(servo).__name__}")
        return {"default": servo}, servo
    if not isinstance(tasks, Mapping) or not tasks:
        raise TypeError(f"{where}: argument 'tasks' must be a non-empty dict {{name: ServoConstraint}} or None, "
                        f"got {tasks!r}")
    for key, task in tasks.items():
        if not isinstance(key, str) or not isinstance(task, ServoConstraint):
            raise TypeError(f"{where}: argument 'tasks' must map names (str) to jaxctc.ServoConstraint, got "
                            f"{key!r}: {type(task).__name__}")
    if isinstance(servo, str):
        if servo not in tasks:
            raise ValueError(f"{where}: argument 'servo' names task {servo!r}, which 'tasks' lacks; "
                             f"tasks: {list(tasks)}")
        return tasks, tasks[servo]
    if not isinstance(servo, ServoConstraint):
        raise TypeError(f"{where}: argument 'servo' must be a jaxctc.ServoConstraint or a task name, "
                        f"got {type(servo).__name__}")
    if not any(task is servo for task in tasks.values()):
        raise ValueError(f"{where}: argument 'servo' must be one of 'tasks' (the default task form), or name one "
                         f"of {list(tasks)}")
    return tasks, servo


def _start(model, mechanism, q0, qd0, where):
    """(q0, qd0) of `example` as float arrays of the model's shape (n,)."""
    q0 = jnp.asarray(q0)
    if not jnp.issubdtype(q0.dtype, jnp.inexact):
        q0 = q0.astype(jnp.result_type(float))
    if q0.ndim != 1:
        raise ValueError(f"{where}: argument 'q0' must be a vector (n,), got shape {q0.shape}")
    if mechanism is not None and q0.shape != (mechanism.n,):
        raise ValueError(f"{where}: argument 'q0' must have shape ({mechanism.n},) (the mechanism's coordinates "
                         f"{', '.join(mechanism.coordinate_names)}), got {q0.shape}")
    try:
        model.dims(q0)
    except (TypeError, ValueError, IndexError) as e:
        raise type(e)(f"{where}: argument 'q0' (shape {q0.shape}) does not fit 'model': {e}") from e
    if qd0 is None:
        return q0, jnp.zeros_like(q0)
    qd0 = jnp.asarray(qd0)
    if qd0.shape != q0.shape:
        raise ValueError(f"{where}: argument 'qd0' must have the shape of 'q0' {q0.shape} (or be None: at rest), "
                         f"got {qd0.shape}")
    return q0, qd0.astype(q0.dtype) if qd0.dtype != q0.dtype else qd0


def _check_structure(structure, tasks, l, where):
    """Check `example`'s `structure`: entries name tasks, l relative degrees and a known realisation."""
    if not isinstance(structure, Mapping):
        raise TypeError(f"{where}: argument 'structure' must be a dict {{task: entry}} or None, "
                        f"got {type(structure).__name__}")
    for key, entry in structure.items():
        if key not in tasks:
            raise ValueError(f"{where}: argument 'structure' has task {key!r}, which 'tasks' lacks; "
                             f"tasks: {list(tasks)}")
        if not isinstance(entry, Mapping) or {"relative_degree", "realisation"} - set(entry):
            raise ValueError(f"{where}: structure[{key!r}] must be a dict with 'relative_degree' and 'realisation', "
                             f"got {entry!r}")
        if len(tuple(entry["relative_degree"])) != l:
            raise ValueError(f"{where}: structure[{key!r}]['relative_degree'] must have l = {l} entries (one per "
                             f"input), got {entry['relative_degree']!r}")
        if entry["realisation"] not in REALISATIONS:
            raise ValueError(f"{where}: structure[{key!r}]['realisation'] must be one of {REALISATIONS}, "
                             f"got {entry['realisation']!r}")


def _check_cli_defaults(cli_defaults, where):
    """Check `example`'s `cli_defaults`: keys among `CLI_DEFAULT_KEYS`, gains per known controller."""
    if not isinstance(cli_defaults, Mapping):
        raise TypeError(f"{where}: argument 'cli_defaults' must be a dict or None, got {type(cli_defaults).__name__}")
    bad = [k for k in cli_defaults if k not in CLI_DEFAULT_KEYS]
    if bad:
        raise ValueError(f"{where}: argument 'cli_defaults' has unknown key(s) {bad}; keys: {list(CLI_DEFAULT_KEYS)}")
    gains = cli_defaults.get("gains", {})
    bad = [k for k in gains if k not in CLI_CONTROLLERS] if isinstance(gains, Mapping) else [gains]
    if bad:
        raise ValueError(f"{where}: cli_defaults['gains'] must be {{controller: {{gain: value}}}} with controllers "
                         f"among {list(CLI_CONTROLLERS)}, got {bad}")


def si_units(mechanism: Mechanism, model: Optional[Model] = None) -> Model:
    """The model of a natural-coordinate `mechanism` (default ``mechanism.build()``) with SI units
    (`Model.units`): coordinates (point positions) in m, forces and cable tensions in N, torques
    in N m, bar / distance constraints (|P2 - P1|^2 - L^2) in m^2 and sliders in m."""
    model = mechanism.build() if model is None else model
    inputs = {"cable": "N", "force": "N", "torque": "N m"}
    constraints = {"bar": "m^2", "distance": "m^2", "slider": "m"}
    return model.replace(units={"q": ("m",) * mechanism.n, "u": tuple(inputs.get(k, "") for k, _ in mechanism._inputs),
                                "phi": tuple(constraints.get(k, "") for k, _ in mechanism._constraints)})


def _rest_to_rest_params(start, target, T, **more) -> dict:
    """Servo params {"start", "target", "T", **more} of a `rest_to_rest` reference, as float arrays
    (the form `TaskSet.sample` perturbs)."""
    f = jnp.result_type(float)
    return {"start": jnp.asarray(start, f), "target": jnp.asarray(target, f), "T": jnp.asarray(T, f),
            **{k: jnp.asarray(v, f) for k, v in more.items()}}


def task_info(entry: Mapping[str, Any]) -> dict:
    """A `Example.structure` entry plus "controller", the one ``--controller auto`` picks
    ("lagrange" for an orthogonal realisation, "derivative_array" otherwise), and "why" (one line):
    the shared rule of `jaxctc.auto_controller` on the stored realisation (no compilation)."""
    from .._auto import CLI_NAMES, rule

    info = dict(entry)
    _, controller, info["why"] = rule(info["realisation"], info["relative_degree"])
    info["controller"] = CLI_NAMES[controller]
    return info


def smoothstep9(tau: Array) -> Array:
    """s(tau) = 126 tau^5 - 420 tau^6 + 540 tau^7 - 315 tau^8 + 70 tau^9 on [0, 1], clamped outside.

    s(0) = 0, s(1) = 1 and the derivatives 1..4 vanish at both ends, so a motion built from it is
    C^4 (rest to rest, with zero jerk and snap at the ends): 4 derivatives, as needed by a
    relative-degree-4 (non-collocated crane) output.
    """
    x = jnp.minimum(1.0, jnp.maximum(0.0, tau))  # jnp.clip's arithmetic, without its jitted wrapper
    return x**5 * (126.0 + x * (-420.0 + x * (540.0 + x * (-315.0 + 70.0 * x))))


def rest_to_rest(t, start: Array, target: Array, T) -> Array:
    """Point-to-point reference p(t) = start + (target - start) s(t / T), s = `smoothstep9`.

    Arguments:
        t: time (scalar); the motion starts at t = 0 and ends at t = T, constant outside.
        start, target: (k,) arrays.
        T: duration > 0.
    Returns:
        (k,) array.  Differentiate in t with jax.jvp / jax.jacfwd (C^4 everywhere).
    """
    start = jnp.asarray(start)
    target = jnp.asarray(target)
    return start + (target - start) * smoothstep9(t / T)


def circle_intersection(c1: Array, r1, c2: Array, r2, side: float = 1.0) -> Array:
    """The point p with |p - c1| = r1 and |p - c2| = r2 on the side sign(cross(c2 - c1, p - c1)) = side.

    Used for closed-form inverse kinematics of two-bar chains (initial states).  NaN when the
    circles do not intersect (target out of reach).
    """
    c1 = jnp.asarray(c1)
    c2 = jnp.asarray(c2)
    v = c2 - c1
    dist = jnp.sqrt(jnp.sum(v * v))
    e = v / dist
    a = (r1**2 - r2**2 + dist**2) / (2.0 * dist)
    h = jnp.sqrt(r1**2 - a**2)
    return c1 + a * e + side * h * jnp.stack([-e[1], e[0]])
