"""Stability of the sampled closed loop by autodiff: the multipliers of the linearised one-sample
map and charts of its spectral radius over a grid of gains or sample times (docs/theory.md,
section 8).

One sample of the closed loop maps the state at t0 to the state at t0 + dt: the controller reads
(q, q') and returns u (`Controller.step`), u is held (zero-order hold) while the plant integrates
`substeps` RK4 steps of its stabilised form (3.28) (`_stepping.rk4`, the integrator of
`time_loop`).  With a computational delay of one sample the input applied over the sample is the
one computed at the previous sample, so the held input is part of the state:
x = (q, q', u_held, controller state).  The Jacobian of this map at an equilibrium comes from
`jax.jacfwd`; it is restricted to the tangent space of the plant's constraint manifold
{phi = 0, phi' = 0} (an orthonormal basis from the SVD of the Jacobian of (phi, phi')), so the
Baumgarte directions of the plant, which are not motions of the mechanism, do not enter; its
eigenvalues are the multipliers, and the loop is (locally) stable when all lie inside the unit
circle.  `stability_chart` maps this over a 2-D grid with `jax.lax.map` (vmapped batches inside
one compiled program).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Union

import jax
import jax.numpy as jnp
import numpy as np

from . import _config, _checks as checks
from ._controller import Controller
from ._options import LoopOptions
from ._simulate import Plant, plant_field
from ._stepping import rk4

__all__ = ["SampledStability", "sampled_stability", "StabilityChart", "stability_chart"]

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class SampledStability:
    """Result of `sampled_stability` (numpy values).

    Fields:
        multipliers: complex eigenvalues of the one-sample map restricted to the constraint
            manifold (2 (n - m) of the mechanism, + l of the held input with delay=1, + the
            controller state's), sorted by decreasing magnitude.
        spectral_radius: max |multiplier|.
        stable: spectral_radius < 1 (locally asymptotically stable sampled loop).
        dt, delay, substeps: the sample time and options used.
    """

    multipliers: np.ndarray
    spectral_radius: float
    stable: bool
    dt: float
    delay: int
    substeps: int

    def __str__(self):
        return (f"SampledStability(dt={self.dt:g} s, delay={self.delay}): spectral radius "
                f"{self.spectral_radius:.6g} ({'stable' if self.stable else 'UNSTABLE'}), "
                f"{self.multipliers.size} multipliers")


def _tangent_basis(model, q0, qd0, t0):
    """Orthonormal basis (2n, 2(n-m)) of the tangent space of {phi = 0, phi' = 0} at (q0, qd0)."""
    n = q0.shape[0]

    def g(x):
        phi = lambda q_: model.phi(q_, t0)  # noqa: E731
        return jnp.concatenate([phi(x[:n]), jax.jvp(phi, (x[:n],), (x[n:],))[1]])

    G = jax.jacfwd(g)(jnp.concatenate([q0, qd0])).reshape(-1, 2 * n)
    if G.shape[0] == 0:
        return jnp.eye(2 * n, dtype=q0.dtype)
    Vt = jnp.linalg.svd(G, full_matrices=True)[2]
    return Vt[G.shape[0]:].T


def _reduced_map(plant: Plant, controller: Controller, q0, qd0, t0, dt, delay: int, substeps: int):
    """The restricted Jacobian of the one-sample map (see the module docstring); traceable."""
    model = plant.model
    n = q0.shape[0]
    accel = plant_field(model, q0, plant.alpha, plant.beta, plant.method)
    c0 = controller.init(q0, qd0, t0)
    out0 = controller.step(c0, q0, qd0, t0, dt)  # the equilibrium's input and controller state
    leaves, tdef = jax.tree_util.tree_flatten(out0.state)
    live = [i for i, x in enumerate(leaves) if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
    shapes = [jnp.shape(leaves[i]) for i in live]
    sizes = [int(np.prod(s)) for s in shapes]
    l = out0.u.shape[0]
    h = dt / substeps

    def pack(q, qd, u_held, cstate):
        ls = jax.tree_util.tree_leaves(cstate)
        parts = [q, qd] + ([u_held] if delay else []) + [jnp.ravel(ls[i]).astype(q.dtype) for i in live]
        return jnp.concatenate(parts)

    def one_sample(x):
        q, qd = x[:n], x[n:2 * n]
        off = 2 * n
        u_held = x[off:off + l] if delay else None
        off += l if delay else 0
        ls = list(leaves)
        for i, s, k in zip(live, shapes, sizes):
            ls[i] = x[off:off + k].reshape(s).astype(jnp.result_type(leaves[i]))
            off += k
        out = controller.step(jax.tree_util.tree_unflatten(tdef, ls), q, qd, t0, dt)
        u = u_held if delay else out.u

        def field(q_, qd_, t_):
            return accel(q_, qd_, t_, u)

        for j in range(substeps):  # the sample's integration as in `time_loop`
            q, qd, _ = rk4(field, q, qd, t0 + j * h, h)
        return pack(q, qd, out.u, out.state)

    x0 = pack(q0, qd0, out0.u, out0.state)
    J = jax.jacfwd(one_sample)(x0)
    T = _tangent_basis(model, q0, qd0, t0)
    k = J.shape[0] - 2 * n
    W = jnp.block([[T, jnp.zeros((2 * n, k), T.dtype)], [jnp.zeros((k, T.shape[1]), T.dtype), jnp.eye(k, dtype=T.dtype)]])
    return W.T @ J @ W


@_config.jit(static_argnames=("delay", "substeps"))
def _multipliers(plant, controller, q0, qd0, t0, dt, delay, substeps):
    return jnp.linalg.eigvals(_reduced_map(plant, controller, q0, qd0, t0, dt, delay, substeps))


def _inputs(plant, q0, qd0, t0, dt, where):
    plant = Plant.of(plant, where)
    q0, qd0 = checks.state(plant.model, q0, qd0, where)
    t0 = jnp.asarray(t0, q0.dtype)
    checks.consistent(plant.model, q0, qd0, t0, where)
    return plant, q0, qd0, t0


def _positive(x, name, where):
    if checks.is_concrete(x) and not (np.ndim(x) == 0 and float(x) > 0):
        raise ValueError(f"{where}: argument '{name}' must be a positive scalar (seconds), got {x!r}")


def sampled_stability(
    plant: Union[Plant, Any],
    controller: Controller,
    q0: Array,
    qd0: Array,
    t0,
    dt,
    *,
    substeps: int = 1,
    options: LoopOptions | None = None,
) -> SampledStability:
    """Multipliers of the sampled closed loop linearised at the equilibrium (q0, qd0)
    (docs/theory.md, section 8).

    The one-sample map (controller at t0, zero-order hold, `substeps` RK4 steps of the plant to
    t0 + dt; with delay=1 the held input from the previous sample) is differentiated by
    `jax.jacfwd` at (q0, qd0, u_eq, controller state after one step there), restricted to the
    tangent space of the plant's {phi = 0, phi' = 0}, and its eigenvalues are returned.  The
    state should be an equilibrium of the closed loop (e.g. at rest on a task held constant);
    elsewhere the multipliers are those of the linearisation of one sample there.

    Arguments:
        plant: a `Plant` or a `Model`; controller: any `jaxctc.Controller`.
        q0, qd0: (n,) state, consistent with the plant's constraints; t0: time of the sample.
        dt: sample time (s); substeps: plant RK4 steps per sample.
        options: the `LoopOptions` of the loop; only ``delay`` (0 or 1 samples of computational
            delay) is used here, the other fields must keep their defaults.

    Returns:
        `SampledStability` (multipliers, spectral_radius, stable).
    """
    where = "sampled_stability"
    plant, q0, qd0, t0 = _inputs(plant, q0, qd0, t0, dt, where)
    if not isinstance(controller, Controller):
        raise TypeError(f"{where}: argument 'controller' must be a jaxctc.Controller, got {type(controller).__name__}")
    _positive(dt, "dt", where)
    delay = LoopOptions.of(options, where).only(("delay",), where).delay
    substeps = checks.positive_int(substeps, "substeps", where)
    ev = np.asarray(_multipliers(plant, controller, q0, qd0, t0, jnp.asarray(dt, q0.dtype), delay, substeps))
    ev = ev[np.argsort(-np.abs(ev), kind="stable")]
    rho = float(np.max(np.abs(ev))) if ev.size else 0.0
    return SampledStability(ev, rho, bool(rho < 1.0), float(dt), delay, substeps)


@dataclasses.dataclass(frozen=True)
class StabilityChart:
    """Result of `stability_chart` (numpy values).

    Fields:
        names: the two grid names (first: rows of `spectral_radius`, second: columns).
        axes: the two 1-D grids.
        spectral_radius: (len(axes[0]), len(axes[1])) spectral radius of the one-sample map.
        dt: the sample time (None when "dt" is a grid name); delay, substeps: options.
    """

    names: tuple
    axes: tuple
    spectral_radius: np.ndarray
    dt: Any
    delay: int
    substeps: int

    @property
    def stable(self) -> np.ndarray:
        """Boolean grid: spectral radius < 1."""
        return self.spectral_radius < 1.0

    def save(self, path) -> None:
        """Write the chart as a .npz (names, both axes, spectral_radius, stable, dt, delay)."""
        np.savez(path, names=np.asarray(self.names), **{f"axis_{k}": a for k, a in zip(self.names, self.axes)},
                 axis0=self.axes[0], axis1=self.axes[1], spectral_radius=self.spectral_radius,
                 stable=self.stable, dt=np.nan if self.dt is None else self.dt, delay=self.delay)


@_config.jit(static_argnames=("make_controller", "names", "delay", "substeps", "batch_size"))
def _chart(plant, q0, qd0, t0, dt, a, b, make_controller, names, delay, substeps, batch_size):
    def radius(ab):
        params = dict(zip(names, ab))
        dt_ = params.pop("dt", dt)
        ev = jnp.linalg.eigvals(_reduced_map(plant, make_controller(**params), q0, qd0, t0, dt_, delay, substeps))
        return jnp.max(jnp.abs(ev))

    A, B = jnp.meshgrid(a, b, indexing="ij")
    r = jax.lax.map(radius, (A.ravel(), B.ravel()), batch_size=batch_size)
    return r.reshape(A.shape)


def stability_chart(
    plant: Union[Plant, Any],
    make_controller: Callable[..., Controller],
    q0: Array,
    qd0: Array,
    t0,
    dt,
    grid: dict,
    *,
    substeps: int = 1,
    options: LoopOptions | None = None,
    batch_size: int = 1024,
) -> StabilityChart:
    """Spectral radius of the sampled closed loop (`sampled_stability`) on a 2-D grid, in one
    compiled call (docs/theory.md, section 8).

    Arguments:
        plant, q0, qd0, t0, substeps: as in `sampled_stability`.
        make_controller: ``make_controller(**params) -> Controller`` with params the grid names
            other than "dt" (e.g. ``lambda k_alpha, k_beta: LagrangeCTC(model, servo, k_alpha,
            k_beta)``); it is called under jit with traced scalars.  A module-level function (or
            one kept in a variable) reuses the compiled chart between calls.
        dt: sample time (s); ignored (may be None) when "dt" is one of the grid names.
        grid: a dict of exactly two names -> 1-D arrays (gain names of make_controller, or "dt").
        options: as in `sampled_stability` (only ``delay`` is used).
        batch_size: grid points per vmapped batch (`jax.lax.map`): bounds memory.

    Returns:
        `StabilityChart` (spectral_radius of shape (len(grid[name0]), len(grid[name1]))).
    """
    where = "stability_chart"
    if not isinstance(grid, dict) or len(grid) != 2 or not all(isinstance(k, str) for k in grid):
        got = list(grid) if isinstance(grid, dict) else type(grid).__name__
        raise ValueError(f"{where}: argument 'grid' must be a dict of two names -> 1-D arrays, got {got}")
    if not callable(make_controller):
        raise TypeError(f"{where}: argument 'make_controller' must be a callable make_controller(**params) -> Controller")
    names = tuple(grid)
    axes = []
    for k in names:
        a = np.asarray(grid[k], dtype=np.float64)
        if a.ndim != 1 or a.size == 0 or not np.all(np.isfinite(a)):
            raise ValueError(f"{where}: grid[{k!r}] must be a non-empty finite 1-D array, got shape {a.shape}")
        if k == "dt" and np.any(a <= 0):
            raise ValueError(f"{where}: grid['dt'] must be positive, got min {a.min():g}")
        axes.append(a)
    if "dt" not in names:
        _positive(dt, "dt", where)
    plant, q0, qd0, t0 = _inputs(plant, q0, qd0, t0, dt, where)
    delay = LoopOptions.of(options, where).only(("delay",), where).delay
    substeps = checks.positive_int(substeps, "substeps", where)
    batch_size = checks.positive_int(batch_size, "batch_size", where)
    dt_arr = jnp.asarray(1.0 if dt is None else dt, q0.dtype)
    r = _chart(plant, q0, qd0, t0, dt_arr, jnp.asarray(axes[0]), jnp.asarray(axes[1]),
               make_controller, names, delay, substeps, batch_size)
    return StabilityChart(names, tuple(axes), np.asarray(r), None if "dt" in names else float(dt), delay, substeps)
