"""The model layer: `Model` (eqs. (3.1)-(3.2)) and `ServoConstraint` (eqs. (3.3), (3.8), (3.9)).

Both are frozen dataclasses registered as pytrees: user callables are static (part of the tree
structure, so jit caches on them), arrays and `params` are leaves, so a batch over `params` is a
plain `jax.vmap` and gradients with respect to `params` flow through every solver.
"""

from __future__ import annotations

import dataclasses
import weakref
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import _config
from ._names import MODEL_KINDS, _Names, check_labels, fitting, labels, mapping  # noqa: F401 (_Names: re-exported)
from ._callables import MODEL_SIGNATURES, callable_error, callable_signature, describe, describe_servo, \
    servo_signature_hint

__all__ = ["Model", "ServoConstraint", "Dims"]

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class Dims:
    """Sizes of a model and its task: n coordinates, m geometric constraints, l inputs."""

    n: int
    m: int
    l: int

    @property
    def dof(self) -> int:
        """Degrees of freedom n - m."""
        return self.n - self.m

    @property
    def underactuated(self) -> bool:
        """True when there are fewer inputs than degrees of freedom (l < n - m)."""
        return self.l < self.n - self.m


def _is_array_like(x) -> bool:
    return isinstance(x, (jax.Array, np.ndarray, list, tuple, float, int)) or hasattr(x, "__jax_array__")


def _shape_of(fn: Callable, *args, name: str | None = None) -> tuple[int, ...]:
    return _output_shape(jax.eval_shape(fn, *args), name)


def _output_shape(out, name: str | None = None, where: str | None = None) -> tuple[int, ...]:
    """The shape of an `eval_shape` result; TypeError "<where>: '<name>' must return ..." unless
    it is a floating-point array."""
    pre = f"{where}: " if where else ""
    if not hasattr(out, "shape"):
        raise TypeError(f"{pre}'{name}' must return an array, got {type(out).__name__}")
    if name is not None and not jnp.issubdtype(out.dtype, jnp.floating):
        raise TypeError(
            f"{pre}'{name}' must return a floating-point array, got dtype {out.dtype} (shape {out.shape}); "
            f"write float literals (1.0, not 1) or cast with .astype(float)"
        )
    return tuple(out.shape)


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True, eq=False)
class Model:
    """A multibody system in descriptor coordinates q (n of them), eqs. (3.1)-(3.2):

        M(q) q'' + C(q, q', t) + phi_q(q, t)^T lam = H(q) u,      phi(q, t) = 0.

    Arguments:
        mass: (n, n) array, or callable ``mass(q, params) -> (n, n)``; symmetric positive definite.
        forces: callable ``forces(q, qd, t, params) -> (n,)``: the C of (3.1) (Coriolis, springs,
            dampers, and gravity with a minus sign: C = -M g for a point mass in a field g).
        inputs: (n, l) array, or callable ``inputs(q, params) -> (n, l)``: the input matrix H.
        constraints: callable ``constraints(q, t, params) -> (m,)``, or None (m = 0).
        params: any pytree, passed as the last argument of every callable.
        constant_mass: declare that a callable `mass` does not depend on q (natural coordinates);
            solvers then evaluate and factor it once per step instead of per stage.
        names: optional metadata for plots and messages: {"q": n names, "u": l, "phi": m}, e.g.
            ``{"q": ("x_cart", "theta"), "u": ("F",)}`` (other keys, e.g. "cables", kept as given).
        units: optional units of the same kinds, e.g. ``{"q": ("m", "rad"), "u": ("N",)}`` (SI, ""
            if dimensionless): plots read "x_cart [m]" (velocities "/s" appended).  Both static
            (pytree structure, not leaves); lengths checked against n, l, m by `dims`.
        input_bounds: optional `jaxctc.InputBounds` of the inputs (the `natural.Mechanism` builder
            bounds its cables below by 0); a pytree leaf (differentiable); used by a method with
            ``bounds="model"``.
    """

    mass: Any
    forces: Callable
    inputs: Any
    constraints: Optional[Callable] = None
    params: Any = None
    constant_mass: bool = False
    names: Any = None
    units: Any = None
    input_bounds: Any = None

    def __post_init__(self):
        if not callable(self.forces):
            raise TypeError(
                f"Model: argument 'forces' must be a callable forces(q, qd, t, params) -> (n,), "
                f"got {type(self.forces).__name__}"
            )
        if self.constraints is not None and not callable(self.constraints):
            raise TypeError(
                "Model: argument 'constraints' must be a callable constraints(q, t, params) -> (m,) "
                f"or None, got {type(self.constraints).__name__}"
            )
        for name, form, nargs in MODEL_SIGNATURES:
            fn = getattr(self, name)
            if callable(fn):
                callable_signature(fn, name, form, nargs, "Model")
        for name in ("mass", "inputs"):
            value = getattr(self, name)
            if callable(value):
                continue
            # leaves may be tracers / object() placeholders during pytree transforms
            if not hasattr(value, "shape") and _is_array_like(value):
                object.__setattr__(self, name, jnp.asarray(value))
                value = getattr(self, name)
            shape = getattr(value, "shape", None)
            if shape is None:
                continue
            if name == "mass" and (len(shape) != 2 or shape[0] != shape[1]):
                raise ValueError(f"Model: argument 'mass' must be an (n, n) array, got shape {shape}")
            if name == "inputs" and len(shape) != 2:
                raise ValueError(f"Model: argument 'inputs' must be an (n, l) array, got shape {shape}")
            if name == "mass" and not isinstance(value, jax.core.Tracer):
                _check_spd(np.asarray(value), "Model: argument 'mass'")
        if (
            hasattr(self.mass, "shape")
            and hasattr(self.inputs, "shape")
            and len(self.mass.shape) == 2
            and len(self.inputs.shape) == 2
            and self.inputs.shape[0] != self.mass.shape[0]
        ):
            raise ValueError(
                f"Model: argument 'inputs' must have n = {self.mass.shape[0]} rows (the size of "
                f"'mass'), got shape {self.inputs.shape}"
            )
        if not callable(self.mass) and not self.constant_mass:
            object.__setattr__(self, "constant_mass", True)
        if self.input_bounds is not None and type(self.input_bounds).__name__ != "InputBounds":  # no import cycle
            raise TypeError(f"Model: argument 'input_bounds' must be a jaxctc.InputBounds or None, got {self.input_bounds!r}")
        object.__setattr__(self, "names", mapping(self.names, "Model", "names"))
        object.__setattr__(self, "units", mapping(self.units, "Model", "units", tuple(MODEL_KINDS)))

    # --- pytree -------------------------------------------------------------------------------
    def tree_flatten(self):
        mass_leaf = None if callable(self.mass) else self.mass
        inputs_leaf = None if callable(self.inputs) else self.inputs
        aux = (
            self.mass if callable(self.mass) else None,
            self.forces,
            self.inputs if callable(self.inputs) else None,
            self.constraints,
            self.constant_mass,
            self.names,
            self.units,
        )
        return (mass_leaf, inputs_leaf, self.params, self.input_bounds), aux

    @classmethod
    def tree_unflatten(cls, aux, children):
        mass_fn, forces, inputs_fn, constraints, constant_mass, names, units = aux
        mass_leaf, inputs_leaf, params, input_bounds = children
        obj = object.__new__(cls)
        for k, v in dict(
            mass=mass_fn if mass_fn is not None else mass_leaf, forces=forces,
            inputs=inputs_fn if inputs_fn is not None else inputs_leaf, constraints=constraints, params=params,
            constant_mass=constant_mass, names=names, units=units, input_bounds=input_bounds,
        ).items():
            object.__setattr__(obj, k, v)
        return obj

    # --- evaluation (the terms of (3.1)-(3.2)) --------------------------------------------------
    def M(self, q: Array) -> Array:
        """Mass matrix M(q), (n, n)."""
        return self.mass(q, self.params) if callable(self.mass) else jnp.asarray(self.mass)

    def C(self, q: Array, qd: Array, t) -> Array:
        """Force vector C(q, q', t) of (3.1), (n,)."""
        return self.forces(q, qd, t, self.params)

    def H(self, q: Array) -> Array:
        """Input matrix H(q), (n, l)."""
        return self.inputs(q, self.params) if callable(self.inputs) else jnp.asarray(self.inputs)

    def phi(self, q: Array, t) -> Array:
        """Geometric constraints phi(q, t), (m,) (3.2); empty when the model has none."""
        if self.constraints is None:
            return jnp.zeros((0,), dtype=q.dtype)
        return self.constraints(q, t, self.params)

    def replace(self, **changes) -> "Model":
        """A copy with some fields replaced (e.g. ``model.replace(params=other)``)."""
        return dataclasses.replace(self, **changes)

    def dims(self, q: Array) -> Dims:
        """Sizes (n, m, l) found by shape evaluation at q, after validating every callable.

        Raises ValueError naming the callable and the shapes when an output is malformed.
        The result is kept per model and shape of q (a Model is immutable): a run's eager
        checks do not trace every callable again at each call.
        """
        q = jnp.asarray(q)
        cache = _DIMS.setdefault(self, {})
        key = (q.shape, str(q.dtype))
        if key not in cache:
            cache[key] = validate_model(self, q)
        return cache[key]

    def name_of(self, kind: str, n: int) -> tuple[str, ...]:
        """Names for plotting: kind in {"q", "u", "phi"}; defaults q0, q1, ..."""
        if self.names is not None and kind in self.names.mapping:
            return tuple(self.names.mapping[kind])
        return tuple(f"{kind}{i}" for i in range(n))

    def unit_of(self, kind: str, n: int) -> tuple[str, ...]:
        """Units for plotting: kind in {"q", "u", "phi"}; "" for each of the n entries without one."""
        return fitting(None if self.units is None else self.units.mapping.get(kind), n)


def _check_spd(M: np.ndarray, what: str) -> None:
    """Raise ValueError unless M (concrete) is symmetric positive definite."""
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{what} has non-finite entries")
    asym = float(np.max(np.abs(M - M.T))) if M.size else 0.0
    scale = float(np.max(np.abs(M))) if M.size else 1.0
    if asym > 1e-12 * max(scale, 1e-300):
        i, j = np.unravel_index(np.argmax(np.abs(M - M.T)), M.shape)
        raise ValueError(
            f"{what} must be symmetric; M[{i}, {j}] = {M[i, j]:.6g} but M[{j}, {i}] = {M[j, i]:.6g}"
        )
    w = np.linalg.eigvalsh(0.5 * (M + M.T))
    if not w[0] > 0:
        singular = abs(w[0]) <= M.shape[0] * np.finfo(np.float64).eps * max(abs(w[-1]), 1e-300)
        raise ValueError(
            f"{what} must be positive definite; its smallest eigenvalue is {w[0]:.3e} "
            + ("(largest {:.3e}): it is singular (a coordinate without mass, or a configuration where the "
               "mass matrix degenerates)".format(w[-1]) if singular else
               "(largest {:.3e}): it is indefinite (a negative mass or inertia, or a configuration where the "
               "mass matrix degenerates)".format(w[-1]))
        )


#: `Model.dims` results per model (weakly: a model's entry goes with it) and shape of q
_DIMS: "weakref.WeakKeyDictionary[Model, dict]" = weakref.WeakKeyDictionary()


def mass_shape(model: "Model", q) -> tuple:
    """The shape of model.M(q) by shape evaluation, () where the mass function does not accept q;
    kept with `Model.dims`' results (per model and shape of q), so an eager call's checks do not
    trace the mass function again (20 of an eager closed_loop's 25 ms of checks)."""
    cache = _DIMS.setdefault(model, {})
    key = ("mass shape", jnp.shape(q), str(jnp.result_type(q)))
    if key not in cache:
        try:
            cache[key] = tuple(jax.eval_shape(model.M, q).shape)
        except Exception:  # the callable does not accept this q at all
            cache[key] = ()
    return cache[key]


@_config.jit
def mass_matrix(model: "Model", q: Array) -> Array:
    """model.M(q) as one compiled program, cached with the model's callables (a concrete check
    of M at a start then costs one program, not one per operation of the mass function)."""
    return model.M(q)


def validate_model(model: Model, q: Array) -> Dims:
    """Check every callable of `model` at q by shape evaluation (no compilation) and return Dims."""
    q = jnp.asarray(q)
    if q.ndim != 1:
        raise ValueError(f"q must be a vector (n,), got shape {q.shape}")
    n = q.shape[0]
    t = jnp.zeros((), q.dtype)
    p = model.params

    def call(name, form, fn, *args):
        try:
            out = jax.eval_shape(fn, *args)
        except Exception as e:  # anything the user's function raises, JAX's tracer errors included
            raise callable_error(e, "Model", f"the model's '{name}' function {describe(getattr(model, name))}",
                                 f"{form} with q of shape {q.shape}") from e
        return _output_shape(out, name, "Model")

    ms = call("mass", "mass(q, params)", lambda q: model.M(q), q) if callable(model.mass) else tuple(model.mass.shape)
    if ms != (n, n):
        raise ValueError(f"Model: 'mass' must be ({n}, {n}) for q of length {n}, got shape {ms}")
    cs = call("forces", "forces(q, qd, t, params)", lambda q, qd, t: model.C(q, qd, t), q, q, t)
    if cs != (n,):
        raise ValueError(f"Model: 'forces' must return shape ({n},), got {cs}")
    hs = (call("inputs", "inputs(q, params)", lambda q: model.H(q), q) if callable(model.inputs)
          else tuple(model.inputs.shape))
    if len(hs) != 2 or hs[0] != n:
        raise ValueError(f"Model: 'inputs' must be ({n}, l) (n rows = length of q), got shape {hs}")
    m = 0
    if model.constraints is not None:
        ps = call("constraints", "constraints(q, t, params)", lambda q, t: model.phi(q, t), q, t)
        if len(ps) != 1:
            raise ValueError(f"Model: 'constraints' must return a vector (m,), got shape {ps}")
        m = ps[0]
    del p
    for arg, meta in (("names", model.names), ("units", model.units)):  # lengths n, l, m (MODEL_KINDS)
        for kind, (count, what) in dict(q=(n, "n, one per coordinate"), u=(hs[1], "l, one per input"),
                                        phi=(m, "m, one per constraint")).items():
            check_labels(None if meta is None else meta.mapping.get(kind), count, "Model", f"{arg}[{kind!r}]", what)
    return Dims(n=n, m=m, l=hs[1])


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True, eq=False)
class ServoConstraint:
    """The task as servo-constraints sigma(q, t) = 0 (3.3), one per input.

    Arguments:
        fn: callable ``fn(q, t, params) -> (l,)``.
        params: any pytree, passed as the last argument of `fn` (reference parameters).

        names, units: optional names and units of the l rows, e.g. ("x_tip", "z_tip") and ("m",
            "m"), for plots and tables (default sigma1, ...); static (pytree structure, never
            leaves), lengths checked against l where l is known (`validate_servo`).

    Use the constructors `ServoConstraint.output` (3.8) and `ServoConstraint.coordinates`
    (3.9)-(3.12) for the special forms; `kind` records which form was used, and `Sc` holds the
    selector matrix of the coordinate form (None otherwise).
    """

    fn: Callable
    params: Any = None
    kind: str = "general"
    Sc: Any = None
    names: Optional[tuple] = None
    units: Optional[tuple] = None

    def __post_init__(self):
        if not callable(self.fn):
            raise TypeError(
                f"ServoConstraint: argument 'fn' must be a callable fn(q, t, params) -> (l,), "
                f"got {type(self.fn).__name__}"
            )
        if not isinstance(self.fn, (_OutputFn, _CoordinateFn)):
            callable_signature(self.fn, "fn", "fn(q, t, params) -> (l,)", 3, "ServoConstraint", servo_signature_hint)
        object.__setattr__(self, "names", labels(self.names, "ServoConstraint", "names"))
        object.__setattr__(self, "units", labels(self.units, "ServoConstraint", "units"))
        if self.names is not None and self.units is not None:
            check_labels(self.units, len(self.names), "ServoConstraint", "units",
                         f"one per entry of 'names' {self.names!r}")

    def tree_flatten(self):
        return (self.params, self.Sc), (self.fn, self.kind, self.names, self.units)

    @classmethod
    def tree_unflatten(cls, aux, children):
        obj = object.__new__(cls)
        fn, kind, names, units = aux
        params, Sc = children
        for k, v in dict(fn=fn, params=params, kind=kind, Sc=Sc, names=names, units=units).items():
            object.__setattr__(obj, k, v)
        return obj

    def name_of(self, l: int) -> tuple[str, ...]:
        """The names of the l rows (default sigma1, ..., sigma_l)."""
        return fitting(self.names, l, "sigma", 1)

    def unit_of(self, l: int) -> tuple[str, ...]:
        """The units of the l rows ("" where none are given)."""
        return fitting(self.units, l)

    def __call__(self, q: Array, t) -> Array:
        """sigma(q, t), (l,)."""
        if isinstance(self.fn, _CoordinateFn):
            return self.Sc.T @ q - self.fn.qc_ref(t, self.params)
        return self.fn(q, t, self.params)

    def replace(self, **changes) -> "ServoConstraint":
        return dataclasses.replace(self, **changes)

    @classmethod
    def output(cls, h: Callable, p: Callable, params=None, *, names=None, units=None) -> "ServoConstraint":
        """Output form sigma(q, t) = h(q, params) - p(t, params), eq. (3.8).

        Arguments:
            h: callable ``h(q, params) -> (l,)``, the system outputs.
            p: callable ``p(t, params) -> (l,)``, their desired values.
            names, units: optional names and units of the l outputs (see the class).
        """
        if not callable(h) or not callable(p):
            raise TypeError("ServoConstraint.output: arguments 'h' and 'p' must both be callables")
        callable_signature(h, "h", "h(q, params) -> (l,)", 2, "ServoConstraint.output")
        callable_signature(p, "p", "p(t, params) -> (l,)", 2, "ServoConstraint.output")
        return cls(_OutputFn(h, p), params, kind="output", names=names, units=units)

    @classmethod
    def coordinates(cls, Sc, qc_ref: Callable, params=None, *, names=None, units=None) -> "ServoConstraint":
        """Coordinate form sigma(q, t) = Sc^T q - qc_ref(t, params), eqs. (3.9)-(3.12).

        Arguments:
            Sc: (n, l) selector matrix: q_c = Sc^T q (3.10).
            qc_ref: callable ``qc_ref(t, params) -> (l,)``, the desired controlled coordinates.
            names, units: optional names and units of the l controlled coordinates (see the class).
        """
        Sc = jnp.asarray(Sc)
        if Sc.ndim != 2:
            raise ValueError(f"ServoConstraint.coordinates: 'Sc' must be an (n, l) matrix, got shape {Sc.shape}")
        if not callable(qc_ref):
            raise TypeError("ServoConstraint.coordinates: argument 'qc_ref' must be a callable qc_ref(t, params)")
        callable_signature(qc_ref, "qc_ref", "qc_ref(t, params) -> (l,)", 2, "ServoConstraint.coordinates")
        return cls(_CoordinateFn(qc_ref), params, kind="coordinates", Sc=Sc, names=names, units=units)


class _OutputFn:
    """sigma = h(q) - p(t): a hashable static callable (jit caches on (h, p))."""

    def __init__(self, h, p):
        self.h, self.p = h, p

    def __call__(self, q, t, params):
        return self.h(q, params) - self.p(t, params)

    def __hash__(self):
        return hash((_OutputFn, self.h, self.p))

    def __eq__(self, other):
        return isinstance(other, _OutputFn) and (self.h, self.p) == (other.h, other.p)


class _CoordinateFn:
    """Marker for sigma = Sc^T q - qc_ref(t); Sc is a pytree leaf of the ServoConstraint."""

    def __init__(self, qc_ref):
        self.qc_ref = qc_ref

    def __call__(self, q, t, params):
        raise TypeError("coordinate-form servo-constraints are evaluated as ServoConstraint(q, t)")

    def __hash__(self):
        return hash((_CoordinateFn, self.qc_ref))

    def __eq__(self, other):
        return isinstance(other, _CoordinateFn) and self.qc_ref == other.qc_ref


def validate_servo(servo: ServoConstraint, q: Array, dims: Dims, where: str = "ServoConstraint") -> None:
    """Check that sigma(q, t) is a floating-point vector of shape (l,), one entry per input (l =
    number of inputs), by shape evaluation at q; errors start with `where` (the entry point or
    controller), name the servo's function and the expected and actual shapes, and an exception
    raised by the servo's function is re-raised chained (its cause kept as `__cause__`)."""
    if not isinstance(servo, ServoConstraint):
        raise TypeError(f"{where}: argument 'servo' must be a jaxctc.ServoConstraint, got {type(servo).__name__}")
    q = jnp.asarray(q)
    leaves, tree = jax.tree_util.tree_flatten((servo.params, servo.Sc))
    key = (q.shape, str(q.dtype), dims, tree, tuple((jnp.shape(x), str(jnp.result_type(x))) for x in leaves))
    done = _SERVO_OK.setdefault(servo, set())
    if key in done:  # validated before for these shapes (a servo is immutable): no new trace
        return
    t = jnp.zeros((), q.dtype)
    l = dims.l
    what = f"argument 'servo' ({describe_servo(servo)})"
    if servo.Sc is not None and servo.Sc.shape[0] != dims.n:
        raise ValueError(
            f"{where}: {what}: its selector 'Sc' must have n = {dims.n} rows, got shape {servo.Sc.shape}"
        )
    try:
        out = jax.eval_shape(lambda q, t: servo(q, t), q, t)
    except Exception as e:  # anything the user's function raises, JAX's tracer errors included
        form = "fn(q, t, params)" if servo.kind == "general" else f"the {servo.kind} form's functions"
        raise callable_error(e, where, what, f"{form} with q of shape {q.shape}") from e
    s = _output_shape(out, "fn", f"{where}: {what}")
    if len(s) != 1:
        hint = ("; it returns a scalar: index with a slice, q[2:3] rather than q[2], or build the vector "
                "with jnp.stack([...])" if s == () else "")
        raise ValueError(
            f"{where}: {what} must return a vector of shape ({l},) (one servo-constraint per input, l = {l}), "
            f"got shape {s}{hint}"
        )
    if s[0] != l:
        raise ValueError(
            f"{where}: {what} must return a vector of shape ({l},) (one servo-constraint per input), got shape {s}: "
            f"{s[0]} servo-constraints but the model has l = {l} inputs; computed torque control needs exactly "
            f"one servo-constraint per input"
        )
    for arg in ("names", "units"):
        check_labels(getattr(servo, arg), l, where, f"servo.{arg}", f"one per servo-constraint, l = {l}")
    done.add(key)


#: the shapes (of q, the dims, the params and Sc) for which `validate_servo` passed, per servo
#: (weakly: an entry goes with its servo), so that the eager checks of a second run, and of a
#: controller after its entry point, do not trace the servo's function again (1.4 ms on the crane)
_SERVO_OK: "weakref.WeakKeyDictionary[ServoConstraint, set]" = weakref.WeakKeyDictionary()
