"""Planar natural-coordinate model builder: points, bars, cables, thrusters, torques -> `Model`.

Natural (fully Cartesian) coordinates describe every rigid body by the global positions of some
of its points, so q collects the (x, z) coordinates of the free points (z up, gravity along -z)
and the rigid-body conditions become quadratic constraints.  The result is the DAE (3.1)-(3.2),

    M q'' + C(q, q') + phi_q^T lam = H(q) u,      phi(q) = 0,

with a CONSTANT mass matrix M (the reason natural coordinates suit computed torque control).

Bar mass block.  A rigid bar with end points r1, r2, length L, centre of mass r_c = (1-c) r1 + c r2
(c = fraction from r1), mass m and inertia J about its centre of mass has, on its constraint
|r2 - r1| = L, angular velocity w with w^2 = |r2' - r1'|^2 / L^2, hence kinetic energy

    T = 1/2 m |(1-c) r1' + c r2'|^2 + 1/2 J |r2' - r1'|^2 / L^2 = 1/2 [r1'; r2']^T (B (x) I2) [r1'; r2']

    B = m [[(1-c)^2, c(1-c)], [c(1-c), c^2]] + (J / L^2) [[1, -1], [-1, 1]],

which is exactly the bar's block of M (rows/columns of fixed end points are dropped).  The bar adds
the constraint |r2 - r1|^2 - L^2 = 0.

Everything else is derived by autodiff from position-level functions:
- C = dV/dq + dR/dq' with V the potential (gravity m g z, springs 1/2 k (l - l0)^2) and R the
  Rayleigh function of the dampers 1/2 c l'^2; gravity thus enters C with the sign of (3.1)
  (for a point mass C_z = +m g, i.e. "-M g").
- a cable's input column is -dl/dq (l = cable length): a positive input is a tension pulling its
  two points together, and (H u) . q' = -u l'  (the power of the tension);
- a thruster's / point force's column is J_p^T d, J_p = dr_p/dq the Jacobian of the point of
  application, d the unit direction (global or bar-fixed);
- a torque's column is d(theta_body)/dq - d(theta_reaction)/dq with theta = atan2 of a bar's
  direction (virtual work tau (d theta_body - d theta_reaction)).

Every number (masses, lengths, inertias, gravity, spring constants, fixed positions, directions)
lives in `model.params`, a flat dict of named float arrays, so it can be vmapped and
differentiated.  Parameter keys: ``"g"``; ``"m_<point>"`` (point mass); ``"m_<bar>"``,
``"L_<bar>"``, ``"com_<bar>"`` (centre-of-mass fraction), ``"J_<bar>"``; ``"r_<fixed point>"``;
``"d_<thruster>"``, ``"s_<thruster>"`` (application fraction along its bar); ``"k_<spring>"``,
``"l0_<spring>"``; ``"c_<damper>"`` (damper coefficient); ``"L_<distance>"``; ``"axis_<slider>"``,
``"origin_<slider>"``.  ``Mechanism.drawing()`` returns the records of a built mechanism (`Drawing`)
for plots.
"""

from __future__ import annotations

from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .._bounds import InputBounds
from .._model import Model, mass_matrix
from ._functions import (
    BarSpec,
    CableSpec,
    DamperSpec,
    DistanceSpec,
    Drawing,
    ForceSpec,
    PointSpec,
    SliderSpec,
    SpringSpec,
    TorqueSpec,
    bar_mass_block,
    find,
    functions,
    point_position,
)

__all__ = ["Mechanism", "Drawing", "bar_mass_block", "PointSpec", "BarSpec", "CableSpec", "ForceSpec",
           "TorqueSpec", "SliderSpec", "DistanceSpec", "SpringSpec", "DamperSpec"]

Array = jax.Array


def _float():
    return jnp.result_type(float)


def _floats(value, what: str, shape: tuple, noun: str) -> np.ndarray:
    """`value` as a finite float array of `shape` (NumPy, jax's float dtype: the builder checks
    and combines parameters without running jax operations, each of which would compile a
    program at first use; `build` hands them to the Model as jax arrays); ValueError "<what>
    must be a [finite] <noun>"."""
    try:
        x = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{what} must be a {noun}, got {value!r}") from e
    if x.shape != shape or not np.all(np.isfinite(x)):
        raise ValueError(f"{what} must be a finite {noun}, got {value!r}")
    return np.asarray(x, dtype=_float())


def _scalar(value, what: str) -> np.ndarray:
    return _floats(value, what, (), "real number")


def _vec2(value, what: str, nonzero: bool = False) -> np.ndarray:
    x = _floats(value, what, (2,), "2-vector (x, z)")
    if nonzero and not np.sqrt(np.sum(x * x)) > 0:
        raise ValueError(f"{what} must be non-zero, got {value}")
    return x


class Mechanism:
    """Builder of a planar multibody model in natural coordinates (module docstring).

    Arguments:
        g: gravitational acceleration (along -z), stored as params["g"].
        name: optional label.

    Build order: declare points (free points get coordinates x_<name>, z_<name> in order of
    declaration), then masses, bars, cables, forces, constraints, springs; `build()` returns the
    `jaxctc.Model`; `drawing()` the geometry for plots.  Every name (points, bars, inputs,
    constraints, springs) lives in one namespace and must be unique.
    """

    def __init__(self, g: float = 9.81, name: str = "mechanism"):
        self.name = name
        self._points: dict[str, PointSpec] = {}
        self._params: dict[str, Array] = {"g": _scalar(g, "Mechanism: gravity 'g'")}
        self._used: dict[str, str] = {}
        self._point_masses: list[str] = []
        self._bars: list[BarSpec] = []
        self._cables: list[CableSpec] = []
        self._forces: list[ForceSpec] = []
        self._torques: list[TorqueSpec] = []
        self._sliders: list[SliderSpec] = []
        self._distances: list[DistanceSpec] = []
        self._springs: list[SpringSpec] = []
        self._dampers: list[DamperSpec] = []
        self._inputs: list[tuple[str, str]] = []  # (kind, name) in input order
        self._limits: list[tuple[float, float]] = []  # (lower, upper) per input, in input order
        self._constraints: list[tuple[str, str]] = []  # (kind, name) in constraint order
        self._n = 0

    # --- bookkeeping -------------------------------------------------------------------------
    def _claim(self, name, kind: str) -> str:
        if not isinstance(name, str) or not name:
            raise ValueError(f"Mechanism.{kind}: name must be a non-empty string, got {name!r}")
        if name in self._used:
            raise ValueError(
                f"Mechanism.{kind}: duplicate name {name!r} (already used by a {self._used[name]}); "
                f"names of points, bars, inputs, constraints and springs must be unique"
            )
        self._used[name] = kind
        return name

    def _pt(self, name, where: str) -> PointSpec:
        return find(self._points.values(), name, "point", f"Mechanism.{where}")

    def _bar(self, name, where: str) -> BarSpec:
        return find(self._bars, name, "bar", f"Mechanism.{where}")

    def _two_points(self, p1, p2, where: str) -> tuple[PointSpec, PointSpec]:
        a, b = self._pt(p1, where), self._pt(p2, where)
        if p1 == p2:
            raise ValueError(f"Mechanism.{where}: both ends are the same point {p1!r}")
        return a, b

    def _link(self, p1, p2, length, name, kind: str) -> tuple[str, Array]:
        """Name and length L > 0 of a bar or distance p1-p2 (not both ends fixed)."""
        name = f"{p1}_{p2}" if name is None else name
        a, b = self._two_points(p1, p2, kind)
        if a.fixed and b.fixed:
            raise ValueError(f"Mechanism.{kind}: {kind} {name!r} has both ends fixed ({p1!r}, {p2!r}); it cannot move")
        L = _scalar(length, f"Mechanism.{kind}: length of {kind} {name!r}")
        if not L > 0:
            raise ValueError(f"Mechanism.{kind}: {kind} {name!r} must have positive length, got length {length}")
        return name, L

    @property
    def n(self) -> int:
        """Number of coordinates declared so far."""
        return self._n

    @property
    def params(self) -> dict[str, Array]:
        """A copy of the parameter dict (the default `model.params`), as jax arrays."""
        return {k: jax.device_put(v) for k, v in self._params.items()}

    @property
    def coordinate_names(self) -> tuple[str, ...]:
        names = []
        for p in self._points.values():
            if p.index is not None:
                names += [f"x_{p.name}", f"z_{p.name}"]
        return tuple(names)

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(n for _, n in self._inputs)

    @property
    def constraint_names(self) -> tuple[str, ...]:
        return tuple(n for _, n in self._constraints)

    def index(self, point: str) -> Optional[int]:
        """Index in q of the x coordinate of `point` (z is index + 1); None for a fixed point."""
        return self._pt(point, "index").index

    def position(self, point: str) -> Callable[[Array, Any], Array]:
        """A function r(q, params) -> (2,) giving the position of `point` (for tasks/outputs)."""
        spec = self._pt(point, "position")
        return lambda q, params: point_position(spec, q, params)

    # --- elements ----------------------------------------------------------------------------
    def point(self, name: str, fixed: Optional[Sequence[float]] = None) -> str:
        """Declare a point.

        Arguments:
            name: unique name; a free point gets coordinates "x_<name>", "z_<name>".
            fixed: None for a free point, or its constant position (x, z) (a fixed point has no
                coordinates; its position is params["r_<name>"]).
        Returns:
            the name.
        """
        self._claim(name, "point")
        if fixed is None:
            self._points[name] = PointSpec(name, self._n)
            self._n += 2
        else:
            self._params[f"r_{name}"] = _vec2(fixed, f"Mechanism.point: fixed position of {name!r}")
            self._points[name] = PointSpec(name, None)
        return name

    def point_mass(self, point: str, mass: float) -> str:
        """Attach a point mass (params["m_<point>"]) to a free point: block m I2 of M."""
        p = self._pt(point, "point_mass")
        if p.fixed:
            raise ValueError(
                f"Mechanism.point_mass: point {point!r} is fixed (it has no coordinates), so it "
                f"cannot carry a mass"
            )
        if point in self._point_masses:
            raise ValueError(f"Mechanism.point_mass: point {point!r} already has a point mass")
        m = _scalar(mass, f"Mechanism.point_mass: mass of {point!r}")
        if m <= 0:
            raise ValueError(f"Mechanism.point_mass: mass of {point!r} must be positive, got {mass}")
        self._params[f"m_{point}"] = m
        self._point_masses.append(point)
        return point

    def bar(
        self,
        p1: str,
        p2: str,
        mass: float,
        length: float,
        com: float = 0.5,
        inertia: Optional[float] = None,
        name: Optional[str] = None,
    ) -> str:
        """A rigid bar between points p1 and p2: its mass block (module docstring) and the
        constraint |r2 - r1|^2 - L^2 = 0 (named like the bar).

        Arguments:
            p1, p2: end points (at most one fixed).
            mass: bar mass (>= 0; 0 gives a massless rigid link).
            length: L > 0.
            com: centre-of-mass fraction c from p1 along the bar (r_c = (1-c) r1 + c r2; params com_<name>).
            inertia: J about the centre of mass; default m L^2 / 12 (uniform slender bar).
            name: default "<p1>_<p2>".
        Returns:
            the bar name.
        """
        name, L = self._link(p1, p2, length, name, "bar")
        m = _scalar(mass, f"Mechanism.bar: mass of bar {name!r}")
        if m < 0:
            raise ValueError(f"Mechanism.bar: mass of bar {name!r} must be >= 0, got {mass}")
        c = _scalar(com, f"Mechanism.bar: com of bar {name!r}")
        J = m * L**2 / 12.0 if inertia is None else _scalar(inertia, f"Mechanism.bar: inertia of bar {name!r}")
        if J < 0:
            raise ValueError(f"Mechanism.bar: inertia of bar {name!r} must be >= 0, got {inertia}")
        self._claim(name, "bar")
        self._params.update({f"m_{name}": m, f"L_{name}": L, f"com_{name}": c, f"J_{name}": np.asarray(J, _float())})
        self._bars.append(BarSpec(name, p1, p2))
        self._constraints.append(("bar", name))
        return name

    def distance(self, p1: str, p2: str, length: float, name: Optional[str] = None) -> str:
        """A massless rigid link: constraint |r2 - r1|^2 - L^2 = 0 (params["L_<name>"])."""
        name, L = self._link(p1, p2, length, name, "distance")
        self._claim(name, "distance")
        self._params[f"L_{name}"] = L
        self._distances.append(DistanceSpec(name, p1, p2))
        self._constraints.append(("distance", name))
        return name

    def slider(
        self, point: str, axis: Sequence[float] = (1.0, 0.0), origin: Sequence[float] = (0.0, 0.0), name: Optional[str] = None
    ) -> str:
        """Keep `point` on the line origin + s axis: constraint e_n . (r - origin) = 0, e_n the unit
        normal of the axis (axis turned by +90 degrees).  Default: the line z = 0."""
        name = f"slider_{point}" if name is None else name
        p = self._pt(point, "slider")
        if p.fixed:
            raise ValueError(f"Mechanism.slider: point {point!r} is fixed; a slider needs a free point")
        ax = _vec2(axis, f"Mechanism.slider: axis of {name!r}", nonzero=True)
        self._claim(name, "slider")
        self._params[f"axis_{name}"] = ax
        self._params[f"origin_{name}"] = _vec2(origin, f"Mechanism.slider: origin of {name!r}")
        self._sliders.append(SliderSpec(name, point))
        self._constraints.append(("slider", name))
        return name

    def cable(self, p1: str, p2: str, name: Optional[str] = None) -> str:
        """A cable (winch) between p1 and p2: an input whose value is the tension (positive pulls
        the points together).  Input column: -d l / d q, l = |r2 - r1| (by autodiff).  A cable only
        pulls: the built model's `input_bounds` hold its tension >= 0."""
        name = f"T_{p1}_{p2}" if name is None else name
        self._two_points(p1, p2, "cable")
        self._claim(name, "cable")
        self._cables.append(CableSpec(name, p1, p2, len(self._inputs)))
        self._inputs.append(("cable", name))
        self._limits.append((0.0, np.inf))
        return name

    def _limit(self, lower, upper, name: str, where: str) -> None:
        """Record the (lower, upper) limits of the input just declared (None: unbounded)."""
        lo = -np.inf if lower is None else float(_scalar(lower, f"Mechanism.{where}: 'lower' of {name!r}"))
        up = np.inf if upper is None else float(_scalar(upper, f"Mechanism.{where}: 'upper' of {name!r}"))
        if np.isnan(lo) or np.isnan(up) or lo > up:
            raise ValueError(f"Mechanism.{where}: expected lower <= upper for {name!r}, got lower={lo!r}, upper={up!r}")
        self._limits.append((lo, up))

    def thruster(
        self,
        target: str,
        direction: Sequence[float] = (1.0, 0.0),
        *,
        frame: str = "global",
        at: Optional[float] = None,
        name: Optional[str] = None,
        lower: Optional[float] = None,
        upper: Optional[float] = None,
    ) -> str:
        """A force input of magnitude u along a unit direction (a ducted fan, a motor force).

        Arguments:
            target: a point name, or a bar name (force applied on the bar).
            direction: (2,) direction, normalised; global, or (along, normal) in the bar frame.
            frame: "global" or "bar" (bar-fixed direction; needs a bar target).
            at: for a bar target, the fraction from p1 of the point of application (default: the
                bar's centre of mass fraction).
            name: input name (default "F_<target>").
            lower, upper: optional limits of the input (saturation; the model's `input_bounds`).
        Column: J_p^T d, J_p = d r_p / d q (autodiff), r_p the point of application.
        """
        name = f"F_{target}" if name is None else name
        if frame not in ("global", "bar"):
            raise ValueError(f"Mechanism.thruster: frame of {name!r} must be 'global' or 'bar', got {frame!r}")
        d = _vec2(direction, f"Mechanism.thruster: direction of {name!r}", nonzero=True)
        if target in self._points:
            if frame == "bar":
                raise ValueError(
                    f"Mechanism.thruster: {name!r} has frame='bar' but target {target!r} is a point; "
                    f"give a bar name as target"
                )
            if at is not None:
                raise ValueError(f"Mechanism.thruster: 'at' is only meaningful for a bar target ({name!r})")
            if self._points[target].fixed:
                raise ValueError(f"Mechanism.thruster: point {target!r} of {name!r} is fixed; a force there does no work")
            spec = ForceSpec(name, target, None, frame, len(self._inputs))
        elif any(b.name == target for b in self._bars):
            s = self._params[f"com_{target}"] if at is None else _scalar(at, f"Mechanism.thruster: 'at' of {name!r}")
            spec = ForceSpec(name, None, target, frame, len(self._inputs))
            self._params[f"s_{name}"] = s
        else:
            raise ValueError(
                f"Mechanism.thruster: unknown point or bar {target!r}; known points: "
                f"{list(self._points)}, bars: {[b.name for b in self._bars]}"
            )
        self._claim(name, "thruster")
        self._params[f"d_{name}"] = d
        self._forces.append(spec)
        self._inputs.append(("force", name))
        self._limit(lower, upper, name, "thruster")
        return name

    def force(self, point: str, direction: Sequence[float] = (1.0, 0.0), name: Optional[str] = None,
              lower: Optional[float] = None, upper: Optional[float] = None) -> str:
        """A force input at a point along a fixed global direction (`thruster` with frame="global")."""
        self._pt(point, "force")
        return self.thruster(point, direction, frame="global", name=name, lower=lower, upper=upper)

    def torque(self, bar: str, reaction: Optional[str] = None, name: Optional[str] = None,
               lower: Optional[float] = None, upper: Optional[float] = None) -> str:
        """A torque input (a motor) acting on `bar` and reacting on bar `reaction` (None: ground);
        optional `lower` / `upper` limits (saturation; the model's `input_bounds`).

        Column: d theta_bar / d q - d theta_reaction / d q with theta = atan2(z2 - z1, x2 - x1),
        the generalised force of the couple by virtual work (autodiff).  Positive = counter-
        clockwise in the (x, z) plane (from +x towards +z) on `bar`.
        """
        name = f"tau_{bar}" if name is None else name
        self._bar(bar, "torque")
        if reaction is not None:
            self._bar(reaction, "torque")
            if reaction == bar:
                raise ValueError(f"Mechanism.torque: {name!r} acts and reacts on the same bar {bar!r}")
        self._claim(name, "torque")
        self._torques.append(TorqueSpec(name, bar, reaction, len(self._inputs)))
        self._inputs.append(("torque", name))
        self._limit(lower, upper, name, "torque")
        return name

    def spring(self, p1: str, p2: str, k: float, rest_length: float = 0.0, name: Optional[str] = None) -> str:
        """Linear spring: potential 1/2 k (l - l0)^2 enters C as dV/dq (params k_, l0_<name>)."""
        name = f"spring_{p1}_{p2}" if name is None else name
        self._two_points(p1, p2, "spring")
        kk = _scalar(k, f"Mechanism.spring: stiffness of {name!r}")
        l0 = _scalar(rest_length, f"Mechanism.spring: rest length of {name!r}")
        if kk < 0 or l0 < 0:
            raise ValueError(f"Mechanism.spring: {name!r} needs k >= 0 and rest_length >= 0, got {k}, {rest_length}")
        self._claim(name, "spring")
        self._params[f"k_{name}"] = kk
        self._params[f"l0_{name}"] = l0
        self._springs.append(SpringSpec(name, p1, p2))
        return name

    def damper(self, p1: str, p2: str, c: float, name: Optional[str] = None) -> str:
        """Linear damper along p1-p2: C gets dR/dq' = c l' dl/dq (R = 1/2 c l'^2; param c_<name>)."""
        name = f"damper_{p1}_{p2}" if name is None else name
        self._two_points(p1, p2, "damper")
        cc = _scalar(c, f"Mechanism.damper: coefficient of {name!r}")
        if cc < 0:
            raise ValueError(f"Mechanism.damper: coefficient of {name!r} must be >= 0, got {c}")
        self._claim(name, "damper")
        self._params[f"c_{name}"] = cc
        self._dampers.append(DamperSpec(name, p1, p2))
        return name

    # --- output --------------------------------------------------------------------------------
    def drawing(self) -> Drawing:
        """The geometry description (points, bars, cables, forces, ... with coordinate indices)."""
        return Drawing(
            points=tuple(self._points.values()),
            bars=tuple(self._bars),
            cables=tuple(self._cables),
            forces=tuple(self._forces),
            torques=tuple(self._torques),
            sliders=tuple(self._sliders),
            distances=tuple(self._distances),
            springs=tuple(self._springs),
            dampers=tuple(self._dampers),
            point_masses=tuple(self._point_masses),
            coordinates=self.coordinate_names,
            inputs=self.input_names,
            constraints=self.constraint_names,
        )

    def input_bounds(self) -> Optional[InputBounds]:
        """The `InputBounds` of the inputs (cables >= 0, thruster / torque limits), or None if none."""
        lo, up = (np.asarray([b[i] for b in self._limits], float).reshape(-1) for i in (0, 1))
        return InputBounds(lo, up) if np.isfinite(lo).any() or np.isfinite(up).any() else None

    def build(self, params: Optional[dict] = None) -> Model:
        """The `jaxctc.Model` (3.1)-(3.2): constant mass matrix (callable of params, declared
        constant_mass=True), forces C by autodiff of the potential and Rayleigh function, input
        matrix H, constraints phi, params, names {"q", "u", "phi"}, `input_bounds` (cables >= 0;
        None when no input is limited; ``model.replace(input_bounds=...)`` overrides).

        Arguments:
            params: optional replacement values for some parameters (keys as in `self.params`).
        Raises:
            ValueError when there are no free points, a parameter key is unknown, or a free point
            carries no mass (singular M).
        """
        if self._n == 0:
            raise ValueError("Mechanism.build: the mechanism has no free points (no coordinates)")
        p = self.params
        for k, v in (params or {}).items():
            if k not in p:
                raise ValueError(f"Mechanism.build: unknown parameter {k!r}; known: {sorted(p)}")
            p[k] = jnp.asarray(v, _float())
        d = self.drawing()
        fns = functions(d, self._n)
        model = Model(
            mass=fns["mass"],
            forces=fns["forces"],
            inputs=fns["inputs"],
            constraints=fns["constraints"] if self._constraints else None,
            params=p,
            constant_mass=True,
            names={"q": self.coordinate_names, "u": self.input_names, "phi": self.constraint_names,
                   "cables": tuple(c.name for c in self._cables)},  # unilateral inputs (tension >= 0)
            input_bounds=self.input_bounds(),
        )
        M = np.asarray(mass_matrix(model, jnp.zeros(self._n, _float())))
        diag = np.diag(M)
        massless = [pt.name for pt in d.points if pt.index is not None and not diag[pt.index] > 0]
        if massless:
            raise ValueError(
                f"Mechanism.build: free point(s) {massless} carry no mass (no point mass, no bar mass "
                f"at that end): the mass matrix would be singular"
            )
        if np.linalg.eigvalsh(M).min() <= 1e-12 * np.abs(diag).max():
            raise ValueError("Mechanism.build: the mass matrix is not positive definite (check bar masses/inertias)")
        return model
