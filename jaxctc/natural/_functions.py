"""What a built `jaxctc.natural.Mechanism` is made of: the bar mass block, the immutable geometry
records (`Drawing`) and the pure model functions M, C, H, phi derived from a Drawing.

The equations are in the docstring of `jaxctc.natural`; this module holds no builder state, so
every function here is a pure function of (q, params) (jit, vmap and grad apply).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Iterable, Optional

import jax
import jax.numpy as jnp

__all__ = [
    "bar_mass_block",
    "PointSpec",
    "BarSpec",
    "CableSpec",
    "ForceSpec",
    "TorqueSpec",
    "SliderSpec",
    "DistanceSpec",
    "SpringSpec",
    "DamperSpec",
    "Drawing",
    "find",
    "point_position",
    "norm",
    "functions",
]

Array = jax.Array


def bar_mass_block(m, L, c, J) -> Array:
    """The 2 x 2 bar matrix B with T = 1/2 [r1'; r2']^T (B (x) I2) [r1'; r2'] (`jaxctc.natural`).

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
    """A rigid bar p1-p2 with mass (params m_, L_, com_, J_<name>); one constraint."""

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


def find(records: Iterable, name, what: str, where: str):
    """The record called `name` among `records`; ValueError (prefixed `where`) listing the known ones."""
    records = list(records)
    for r in records:
        if r.name == name:
            return r
    raise ValueError(f"{where}: unknown {what} {name!r}; known {what}s: {[r.name for r in records]}")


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

    def position(self, name: str, q: Array, params) -> Array:
        """(x, z) of point `name` at configuration q."""
        return point_position(find(self.points, name, "point", "Drawing"), q, params)

    def positions(self, q: Array, params) -> dict[str, Array]:
        """{point name: (x, z)} at configuration q (works on batched q via vmap)."""
        return {p.name: point_position(p, q, params) for p in self.points}

    def force_geometry(self, name: str, q: Array, params) -> tuple[Array, Array]:
        """(point of application, global unit direction) of force/thruster `name` at q."""
        f = find(self.forces, name, "force", "Drawing")
        bars = {b.name: b for b in self.bars}
        return _force_point_dir(f, bars, lambda nm: self.position(nm, q, params), params)


# --- geometry ---------------------------------------------------------------------------------


def point_position(p: PointSpec, q: Array, params) -> Array:
    """(x, z) of point p: its two coordinates of q, or params["r_<name>"] for a fixed point."""
    if p.index is None:
        return jnp.asarray(params[f"r_{p.name}"])
    return q[..., p.index : p.index + 2]


def _perp(v: Array) -> Array:
    """v turned by +90 degrees in the (x, z) plane."""
    return jnp.stack([-v[..., 1], v[..., 0]], axis=-1)


def norm(v: Array) -> Array:
    """Euclidean norm over the last axis."""
    return jnp.sqrt(jnp.sum(v * v, axis=-1))


def _force_point_dir(f: ForceSpec, bars, pos: Callable[[str], Array], params) -> tuple[Array, Array]:
    """(point of application, global unit direction) of force f; pos(name) -> (x, z)."""
    d = jnp.asarray(params[f"d_{f.name}"])
    d = d / norm(d)
    if f.bar is None:
        return pos(f.point), d
    b = bars[f.bar]
    r1 = pos(b.p1)
    r2 = pos(b.p2)
    s = params[f"s_{f.name}"]
    rp = (1.0 - s) * r1 + s * r2
    if f.frame == "global":
        return rp, d
    e1 = (r2 - r1) / norm(r2 - r1)
    return rp, d[0] * e1 + d[1] * _perp(e1)


# --- the model functions ----------------------------------------------------------------------


def functions(d: Drawing, n: int) -> dict[str, Callable]:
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
        return norm(P[p2] - P[p1])

    def mass(q, params):
        dt = q.dtype
        M = jnp.zeros((n, n), dt)
        I2 = jnp.eye(2, dtype=dt)
        for name in d.point_masses:
            i = points[name].index
            M = M.at[i : i + 2, i : i + 2].add(params[f"m_{name}"] * I2)
        for b in d.bars:
            B = bar_mass_block(params[f"m_{b.name}"], params[f"L_{b.name}"], params[f"com_{b.name}"], params[f"J_{b.name}"])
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
            c = params[f"com_{b.name}"]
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
        scalars instead of a scatter, so products with it fuse across a batch (docs/theory.md,
        section 6)."""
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
            return -point_gradient(lambda r1, r2: norm(r2 - r1), (kind_spec.p1, kind_spec.p2), P, dtype)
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
                nrm = _perp(ax / norm(ax))
                out.append(jnp.dot(nrm, P[spec.point] - params[f"origin_{spec.name}"]))
        return jnp.stack(out)

    return dict(mass=mass, forces=forces, inputs=inputs, constraints=constraints)
