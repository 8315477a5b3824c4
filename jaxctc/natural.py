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
``"L_<bar>"``, ``"c_<bar>"``, ``"J_<bar>"``; ``"r_<fixed point>"``; ``"d_<thruster>"``,
``"s_<thruster>"`` (application fraction along its bar); ``"k_<spring>"``, ``"l0_<spring>"``;
``"c_<damper>"``; ``"L_<distance>"``; ``"axis_<slider>"``, ``"origin_<slider>"``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._model import Model

__all__ = [
    "Mechanism",
    "Drawing",
    "PointSpec",
    "BarSpec",
    "CableSpec",
    "ForceSpec",
    "TorqueSpec",
    "SliderSpec",
    "DistanceSpec",
    "SpringSpec",
    "DamperSpec",
    "bar_mass_block",
]

Array = jax.Array


def _float():
    return jnp.result_type(float)


def _scalar(value, what: str) -> Array:
    try:
        x = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{what} must be a real number, got {value!r}") from e
    if x.shape != () or not np.isfinite(x):
        raise ValueError(f"{what} must be a finite real number, got {value!r}")
    return jnp.asarray(x, dtype=_float())


def _vec2(value, what: str) -> Array:
    try:
        x = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{what} must be a 2-vector (x, z), got {value!r}") from e
    if x.shape != (2,) or not np.all(np.isfinite(x)):
        raise ValueError(f"{what} must be a finite 2-vector (x, z), got {value!r}")
    return jnp.asarray(x, dtype=_float())


def bar_mass_block(m, L, c, J) -> Array:
    """The 2 x 2 bar matrix B with T = 1/2 [r1'; r2']^T (B (x) I2) [r1'; r2'] (module docstring).

    Arguments:
        m: bar mass; L: length; c: centre-of-mass fraction from r1; J: inertia about the centre of mass.
    Returns:
        (2, 2) array B = m [[(1-c)^2, c(1-c)], [c(1-c), c^2]] + J / L^2 [[1, -1], [-1, 1]].
    """
    a, b = 1.0 - c, c
    k = J / L**2
    return jnp.stack(
        [jnp.stack([m * a * a + k, m * a * b - k]), jnp.stack([m * a * b - k, m * b * b + k])]
    )


# --- geometry records (what a plotting module needs) ------------------------------------------


@dataclasses.dataclass(frozen=True)
class PointSpec:
    """A point: `index` is the index of its x coordinate in q (z is index + 1), None if fixed."""

    name: str
    index: Optional[int]

    @property
    def fixed(self) -> bool:
        return self.index is None


@dataclasses.dataclass(frozen=True)
class BarSpec:
    """A rigid bar p1-p2 with mass (params m_, L_, c_, J_<name>); one constraint."""

    name: str
    p1: str
    p2: str


@dataclasses.dataclass(frozen=True)
class CableSpec:
    """A cable p1-p2 whose tension is input number `input_index` (positive = pulling together)."""

    name: str
    p1: str
    p2: str
    input_index: int


@dataclasses.dataclass(frozen=True)
class ForceSpec:
    """A force input (thruster) of unit direction params d_<name>.

    Applied at `point`, or (when `bar` is set) at r1 + s (r2 - r1) of that bar, s = params s_<name>.
    frame "global": d is a global direction; "bar": d = (along, normal) in the bar frame
    (e1 = (r2 - r1)/|r2 - r1|, e2 = e1 turned by +90 degrees).
    """

    name: str
    point: Optional[str]
    bar: Optional[str]
    frame: str
    input_index: int


@dataclasses.dataclass(frozen=True)
class TorqueSpec:
    """A torque input acting on `bar` and reacting on `reaction` (a bar, or None: the ground)."""

    name: str
    bar: str
    reaction: Optional[str]
    input_index: int


@dataclasses.dataclass(frozen=True)
class SliderSpec:
    """Constraint keeping `point` on the line origin + s axis (params axis_, origin_<name>)."""

    name: str
    point: str


@dataclasses.dataclass(frozen=True)
class DistanceSpec:
    """Massless rigid link: |r2 - r1|^2 - L^2 = 0 (param L_<name>)."""

    name: str
    p1: str
    p2: str


@dataclasses.dataclass(frozen=True)
class SpringSpec:
    """Linear spring p1-p2: potential 1/2 k (l - l0)^2 (params k_, l0_<name>)."""

    name: str
    p1: str
    p2: str


@dataclasses.dataclass(frozen=True)
class DamperSpec:
    """Linear damper p1-p2: Rayleigh function 1/2 c l'^2 (param c_<name>)."""

    name: str
    p1: str
    p2: str


@dataclasses.dataclass(frozen=True)
class Drawing:
    """Geometry description of a built mechanism, for plotting.

    Fields: tuples of the records above, plus `point_masses` (names of points carrying a point
    mass), `coordinates` (the names of q), `inputs` (names of u, in order) and `constraints`
    (names of phi, in order).  `positions(q, params)` gives every point's (x, z).
    """

    points: tuple[PointSpec, ...]
    bars: tuple[BarSpec, ...]
    cables: tuple[CableSpec, ...]
    forces: tuple[ForceSpec, ...]
    torques: tuple[TorqueSpec, ...]
    sliders: tuple[SliderSpec, ...]
    distances: tuple[DistanceSpec, ...]
    springs: tuple[SpringSpec, ...]
    dampers: tuple[DamperSpec, ...]
    point_masses: tuple[str, ...]
    coordinates: tuple[str, ...]
    inputs: tuple[str, ...] = ()
    constraints: tuple[str, ...] = ()

    def _point(self, name: str) -> PointSpec:
        for p in self.points:
            if p.name == name:
                return p
        raise ValueError(f"Drawing: unknown point {name!r}; known points: {[p.name for p in self.points]}")

    def position(self, name: str, q: Array, params) -> Array:
        """(x, z) of point `name` at configuration q."""
        return _position(self._point(name), q, params)

    def positions(self, q: Array, params) -> dict[str, Array]:
        """{point name: (x, z)} at configuration q (works on batched q via vmap)."""
        return {p.name: _position(p, q, params) for p in self.points}

    def force_geometry(self, name: str, q: Array, params) -> tuple[Array, Array]:
        """(point of application, global unit direction) of force/thruster `name` at q."""
        bars = {b.name: b for b in self.bars}
        for f in self.forces:
            if f.name == name:
                return _force_point_dir(f, bars, lambda nm: self.position(nm, q, params), params)
        raise ValueError(f"Drawing: unknown force {name!r}; known forces: {[f.name for f in self.forces]}")


def _position(p: PointSpec, q: Array, params) -> Array:
    if p.index is None:
        return jnp.asarray(params[f"r_{p.name}"])
    return q[..., p.index : p.index + 2]


def _perp(v: Array) -> Array:
    """v turned by +90 degrees in the (x, z) plane."""
    return jnp.stack([-v[..., 1], v[..., 0]], axis=-1)


def _norm(v: Array) -> Array:
    return jnp.sqrt(jnp.sum(v * v, axis=-1))


def _force_point_dir(f: ForceSpec, bars, pos: Callable[[str], Array], params) -> tuple[Array, Array]:
    """(point of application, global unit direction) of force f; pos(name) -> (x, z)."""
    d = jnp.asarray(params[f"d_{f.name}"])
    d = d / _norm(d)
    if f.bar is None:
        return pos(f.point), d
    b = bars[f.bar]
    r1 = pos(b.p1)
    r2 = pos(b.p2)
    s = params[f"s_{f.name}"]
    rp = (1.0 - s) * r1 + s * r2
    if f.frame == "global":
        return rp, d
    e1 = (r2 - r1) / _norm(r2 - r1)
    return rp, d[0] * e1 + d[1] * _perp(e1)


# --- the builder ------------------------------------------------------------------------------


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
        if name not in self._points:
            raise ValueError(
                f"Mechanism.{where}: unknown point {name!r}; known points: {list(self._points)}"
            )
        return self._points[name]

    def _bar(self, name, where: str) -> BarSpec:
        for b in self._bars:
            if b.name == name:
                return b
        raise ValueError(f"Mechanism.{where}: unknown bar {name!r}; known bars: {[b.name for b in self._bars]}")

    def _two_points(self, p1, p2, where: str) -> tuple[PointSpec, PointSpec]:
        a, b = self._pt(p1, where), self._pt(p2, where)
        if p1 == p2:
            raise ValueError(f"Mechanism.{where}: both ends are the same point {p1!r}")
        return a, b

    @property
    def n(self) -> int:
        """Number of coordinates declared so far."""
        return self._n

    @property
    def params(self) -> dict[str, Array]:
        """A copy of the parameter dict (the default `model.params`)."""
        return dict(self._params)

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
        return lambda q, params: _position(spec, q, params)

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
            com: centre-of-mass fraction c from p1 along the bar (r_c = (1-c) r1 + c r2).
            inertia: J about the centre of mass; default m L^2 / 12 (uniform slender bar).
            name: default "<p1>_<p2>".
        Returns:
            the bar name.
        """
        name = f"{p1}_{p2}" if name is None else name
        a, b = self._two_points(p1, p2, "bar")
        if a.fixed and b.fixed:
            raise ValueError(f"Mechanism.bar: bar {name!r} has both ends fixed ({p1!r}, {p2!r}); it cannot move")
        L = _scalar(length, f"Mechanism.bar: length of bar {name!r}")
        if not L > 0:
            raise ValueError(f"Mechanism.bar: bar {name!r} must have positive length, got length {length}")
        m = _scalar(mass, f"Mechanism.bar: mass of bar {name!r}")
        if m < 0:
            raise ValueError(f"Mechanism.bar: mass of bar {name!r} must be >= 0, got {mass}")
        c = _scalar(com, f"Mechanism.bar: com of bar {name!r}")
        J = m * L**2 / 12.0 if inertia is None else _scalar(inertia, f"Mechanism.bar: inertia of bar {name!r}")
        if J < 0:
            raise ValueError(f"Mechanism.bar: inertia of bar {name!r} must be >= 0, got {inertia}")
        self._claim(name, "bar")
        self._params.update({f"m_{name}": m, f"L_{name}": L, f"c_{name}": c, f"J_{name}": jnp.asarray(J, _float())})
        self._bars.append(BarSpec(name, p1, p2))
        self._constraints.append(("bar", name))
        return name

    def distance(self, p1: str, p2: str, length: float, name: Optional[str] = None) -> str:
        """A massless rigid link: constraint |r2 - r1|^2 - L^2 = 0 (params["L_<name>"])."""
        name = f"{p1}_{p2}" if name is None else name
        a, b = self._two_points(p1, p2, "distance")
        if a.fixed and b.fixed:
            raise ValueError(f"Mechanism.distance: {name!r} has both ends fixed ({p1!r}, {p2!r})")
        L = _scalar(length, f"Mechanism.distance: length of {name!r}")
        if not L > 0:
            raise ValueError(f"Mechanism.distance: {name!r} must have positive length, got length {length}")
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
        ax = _vec2(axis, f"Mechanism.slider: axis of {name!r}")
        if not float(_norm(ax)) > 0:
            raise ValueError(f"Mechanism.slider: axis of {name!r} must be non-zero, got {axis}")
        self._claim(name, "slider")
        self._params[f"axis_{name}"] = ax
        self._params[f"origin_{name}"] = _vec2(origin, f"Mechanism.slider: origin of {name!r}")
        self._sliders.append(SliderSpec(name, point))
        self._constraints.append(("slider", name))
        return name

    def cable(self, p1: str, p2: str, name: Optional[str] = None) -> str:
        """A cable (winch) between p1 and p2: an input whose value is the tension (positive pulls
        the points together).  Input column: -d l / d q, l = |r2 - r1| (by autodiff)."""
        name = f"T_{p1}_{p2}" if name is None else name
        self._two_points(p1, p2, "cable")
        self._claim(name, "cable")
        self._cables.append(CableSpec(name, p1, p2, len(self._inputs)))
        self._inputs.append(("cable", name))
        return name

    def thruster(
        self,
        target: str,
        direction: Sequence[float] = (1.0, 0.0),
        *,
        frame: str = "global",
        at: Optional[float] = None,
        name: Optional[str] = None,
    ) -> str:
        """A force input of magnitude u along a unit direction (a ducted fan, a motor force).

        Arguments:
            target: a point name, or a bar name (force applied on the bar).
            direction: (2,) direction, normalised; global, or (along, normal) in the bar frame.
            frame: "global" or "bar" (bar-fixed direction; needs a bar target).
            at: for a bar target, the fraction from p1 of the point of application (default: the
                bar's centre of mass fraction).
            name: input name (default "F_<target>").
        Column: J_p^T d, J_p = d r_p / d q (autodiff), r_p the point of application.
        """
        name = f"F_{target}" if name is None else name
        if frame not in ("global", "bar"):
            raise ValueError(f"Mechanism.thruster: frame of {name!r} must be 'global' or 'bar', got {frame!r}")
        d = _vec2(direction, f"Mechanism.thruster: direction of {name!r}")
        if not float(_norm(d)) > 0:
            raise ValueError(f"Mechanism.thruster: direction of {name!r} must be non-zero, got {direction}")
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
            s = self._params[f"c_{target}"] if at is None else _scalar(at, f"Mechanism.thruster: 'at' of {name!r}")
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
        return name

    def force(self, point: str, direction: Sequence[float] = (1.0, 0.0), name: Optional[str] = None) -> str:
        """A force input at a point along a fixed global direction (`thruster` with frame="global")."""
        self._pt(point, "force")
        return self.thruster(point, direction, frame="global", name=name)

    def torque(self, bar: str, reaction: Optional[str] = None, name: Optional[str] = None) -> str:
        """A torque input (a motor) acting on `bar` and reacting on bar `reaction` (None: ground).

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

    def build(self, params: Optional[dict] = None) -> Model:
        """The `jaxctc.Model` (3.1)-(3.2): constant mass matrix (callable of params, declared
        constant_mass=True), forces C by autodiff of the potential and Rayleigh function, input
        matrix H, constraints phi, params and names {"q", "u", "phi"}.

        Arguments:
            params: optional replacement values for some parameters (keys as in `self.params`).
        Raises:
            ValueError when there are no free points, a parameter key is unknown, or a free point
            carries no mass (singular M).
        """
        if self._n == 0:
            raise ValueError("Mechanism.build: the mechanism has no free points (no coordinates)")
        p = dict(self._params)
        for k, v in (params or {}).items():
            if k not in p:
                raise ValueError(f"Mechanism.build: unknown parameter {k!r}; known: {sorted(p)}")
            p[k] = jnp.asarray(v, _float())
        d = self.drawing()
        fns = _functions(d, self._n)
        model = Model(
            mass=fns["mass"],
            forces=fns["forces"],
            inputs=fns["inputs"],
            constraints=fns["constraints"] if self._constraints else None,
            params=p,
            constant_mass=True,
            names={"q": self.coordinate_names, "u": self.input_names, "phi": self.constraint_names},
        )
        M = np.asarray(model.M(jnp.zeros(self._n, _float())))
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


def _functions(d: Drawing, n: int) -> dict[str, Callable]:
    """Pure functions of (q, params) for M, C, H, phi from an immutable Drawing."""
    points = {p.name: p for p in d.points}
    bars = {b.name: b for b in d.bars}
    free = sorted((p for p in d.points if p.index is not None), key=lambda p: p.index)
    assert [p.index for p in free] == list(range(0, n, 2)), "free points own consecutive coordinate pairs"

    def table(q, params) -> dict:
        """All point positions at q: the free points by one split of q into (x, z) pairs, whose
        transpose (reverse mode) is one concatenate instead of a scatter per point."""
        out = {p.name: jnp.asarray(params[f"r_{p.name}"], q.dtype) for p in d.points if p.index is None}
        out.update(zip((p.name for p in free), jnp.split(q, len(free))))
        return out

    def length(p1, p2, P):
        return _norm(P[p2] - P[p1])

    def mass(q, params):
        dt = q.dtype
        M = jnp.zeros((n, n), dt)
        I2 = jnp.eye(2, dtype=dt)
        for name in d.point_masses:
            i = points[name].index
            M = M.at[i : i + 2, i : i + 2].add(params[f"m_{name}"] * I2)
        for b in d.bars:
            B = bar_mass_block(params[f"m_{b.name}"], params[f"L_{b.name}"], params[f"c_{b.name}"], params[f"J_{b.name}"])
            idx = (points[b.p1].index, points[b.p2].index)
            for a in range(2):
                for c in range(2):
                    if idx[a] is not None and idx[c] is not None:
                        i, j = idx[a], idx[c]
                        M = M.at[i : i + 2, j : j + 2].add(B[a, c] * I2)
        return M

    def potential(q, params):
        g = params["g"]
        P = table(q, params)
        V = jnp.zeros((), q.dtype)
        for name in d.point_masses:
            V = V + params[f"m_{name}"] * g * P[name][1]
        for b in d.bars:
            c = params[f"c_{b.name}"]
            zc = (1.0 - c) * P[b.p1][1] + c * P[b.p2][1]
            V = V + params[f"m_{b.name}"] * g * zc
        for s in d.springs:
            e = length(s.p1, s.p2, P) - params[f"l0_{s.name}"]
            V = V + 0.5 * params[f"k_{s.name}"] * e * e
        return V

    def rayleigh(q, qd, params):
        R = jnp.zeros((), q.dtype)
        for dm in d.dampers:
            ld = jax.jvp(lambda qq: length(dm.p1, dm.p2, table(qq, params)), (q,), (qd,))[1]
            R = R + 0.5 * params[f"c_{dm.name}"] * ld * ld
        return R

    def forces(q, qd, t, params):
        C = jax.grad(potential)(q, params)
        if d.dampers:
            C = C + jax.grad(rayleigh, argnums=1)(q, qd, params)
        return C

    def point_gradient(fn, names, P, dtype):
        """d fn / d q for a scalar fn(r_1, ..., r_k) of the positions of the named points: autodiff
        in the 2k point coordinates only, placed into the n-vector entry by entry (fixed points
        contribute nothing).  Same values as jax.grad over all of q; the column is a stack of
        scalars instead of a scatter, so products with it fuse across a batch (DESIGN 6)."""
        grads = jax.grad(fn, argnums=tuple(range(len(names))))(*(P[nm] for nm in names))
        entries = [jnp.zeros((), dtype)] * n
        for nm, g in zip(names, grads):
            i = points[nm].index
            if i is not None:
                entries[i], entries[i + 1] = entries[i] + g[0], entries[i + 1] + g[1]
        return jnp.stack(entries)

    def bar_angle(r1, r2):
        v = r2 - r1
        return jnp.arctan2(v[1], v[0])

    def column(kind_spec, P, params, dtype):
        if isinstance(kind_spec, CableSpec):  # tension pulls the ends together: -d length / d q
            return -point_gradient(lambda r1, r2: _norm(r2 - r1), (kind_spec.p1, kind_spec.p2), P, dtype)
        if isinstance(kind_spec, ForceSpec):  # J^T d by virtual work, d held fixed
            direction = _force_point_dir(kind_spec, bars, P.__getitem__, params)[1]  # constant inside the grad
            if kind_spec.bar is None:
                return point_gradient(lambda r: jnp.dot(r, direction), (kind_spec.point,), P, dtype)
            b, sp = bars[kind_spec.bar], params[f"s_{kind_spec.name}"]
            return point_gradient(lambda r1, r2: jnp.dot((1.0 - sp) * r1 + sp * r2, direction), (b.p1, b.p2), P, dtype)
        # torque: d theta_bar / d q - d theta_reaction / d q
        b = bars[kind_spec.bar]
        col = point_gradient(bar_angle, (b.p1, b.p2), P, dtype)
        if kind_spec.reaction is not None:
            r = bars[kind_spec.reaction]
            col = col - point_gradient(bar_angle, (r.p1, r.p2), P, dtype)
        return col

    inputs_in_order = sorted(
        list(d.cables) + list(d.forces) + list(d.torques), key=lambda s: s.input_index
    )

    def inputs(q, params):
        if not inputs_in_order:
            return jnp.zeros((n, 0), q.dtype)
        P = table(q, params)
        return jnp.stack([column(s, P, params, q.dtype) for s in inputs_in_order], axis=1)

    by_name = {}
    for b in d.bars:
        by_name[b.name] = ("bar", b)
    for x in d.distances:
        by_name[x.name] = ("distance", x)
    for s in d.sliders:
        by_name[s.name] = ("slider", s)
    order = [by_name[c] for c in d.constraints]  # declaration order

    def constraints(q, t, params):
        P = table(q, params)
        out = []
        for kind, spec in order:
            if kind in ("bar", "distance"):
                v = P[spec.p2] - P[spec.p1]
                out.append(jnp.sum(v * v) - params[f"L_{spec.name}"] ** 2)
            else:
                ax = params[f"axis_{spec.name}"]
                nrm = _perp(ax / _norm(ax))
                out.append(jnp.dot(nrm, P[spec.point] - params[f"origin_{spec.name}"]))
        return jnp.stack(out)

    return dict(mass=mass, forces=forces, inputs=inputs, constraints=constraints)
