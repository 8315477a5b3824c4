"""Task structure by autodiff: relative degrees, decoupling, derivative-array order and the
internal dimension of a task at one state (docs/theory.md, section 4D (derivative arrays))."""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np

from ._derivative_array import _Layout, _array_residual, _cold_guess
from ._model import Model, ServoConstraint
from ._newton import equilibrate
from ._taylor import (
    DETERMINED_TOL,
    RELATIVE_DEGREE_RTOL,
    _diagnostics,
    _first_appearance,
    _Opts,
    _prepare,
    _sensitivities,
)

__all__ = ["TaskStructure", "task_structure"]


@dataclasses.dataclass(frozen=True)
class TaskStructure:
    """Structure of a task at one state (`task_structure`; docs/theory.md, section 4D).

    Fields:
        relative_degree: first-appearance relative degree per output (`relative_degree`).
        decoupling_rank: rank of the decoupling matrix (rows d sigma_i^(r_i) / du0, scaled).
        regular: decoupling_rank == l: the relative-degree vector is well defined.
        order: the smallest r for which the derivative array determines u^(0) from (q, q') (the
            null-space test of `_diagnostics`); = max r_i when regular.
        internal_dimension: dimension of the free (q, q') directions of the order-`order` array
            (internal / zero dynamics); = 2 (n - m) - sum r_i when regular.
        realisation: "orthogonal" (all r_i = 2 and regular: acceleration-level CTC applies),
            "tangential" (all r_i > 2), else "mixed".
        dims: (n, m, l).
    """

    relative_degree: tuple
    decoupling_rank: int
    regular: bool
    order: int
    internal_dimension: int
    realisation: str
    dims: tuple

    def __str__(self):
        n, m, l = self.dims
        return (
            f"TaskStructure(n={n}, m={m}, l={l}): relative degrees {self.relative_degree} "
            f"({'regular' if self.regular else f'decoupling matrix singular, rank {self.decoupling_rank} of {l}'}), "
            f"{self.realisation} realisation, derivative-array order {self.order}, "
            f"internal dimension {self.internal_dimension}"
        )


@functools.partial(jax.jit, static_argnames=("lay", "mode"))
def _array_diagnostics(model, servo, q, qd, t, lay, mode):
    z = _cold_guess(model, q, qd, t, lay, mode)
    F = _array_residual(lay, mode)
    J = jax.jacfwd(lambda z: F(z, (model, servo, t)))(z)
    r, c = equilibrate(J)
    return _diagnostics(r[:, None] * J * c[None, :], _Opts(0.0, 0, lay.u_cols, lay.state_cols))


def task_structure(model: Model, servo: ServoConstraint, q, qd, t=0.0, *, max_order: int = 8,
                   mode: str = "jet") -> TaskStructure:
    """Relative degrees, decoupling, derivative-array order and internal dimension at a state
    (eager, concrete values; docs/theory.md, section 4D (derivative arrays); (3.1)-(3.3)).

    The relative degrees are the first appearances of `relative_degree`; the decoupling matrix has
    the rows d sigma_i^(r_i) / du0 (each scaled by its path magnitude), its rank decides
    `regular`.  For a MIMO task whose decoupling matrix is singular at the first appearances
    (e.g. the trolley crane with the cable inclined: both outputs see only the tension at order 2)
    the relative-degree vector is not defined; the derivative array does not need it: `order` is
    the smallest r >= max r_i for which the array determines u^(0) given (q, q') (null-space test
    on the equilibrated Jacobian at the motion under the static inputs), and
    `internal_dimension` the number of free (q, q') directions of that array.

    Arguments:
        model, servo: the `Model` (3.1)-(3.2) and the task (3.3).
        q, qd, t: a concrete state.
        max_order: highest derivative examined (relative degree and array order).
        mode: Taylor mode, "jet" or "jvp".

    Returns:
        `TaskStructure`.

    Raises:
        ValueError naming the servo-constraint that no input reaches up to `max_order`, or when
        no array of order <= max_order determines u^(0).
    """
    q, qd, t = _prepare(q, qd, t)
    D, scale = _sensitivities(model, servo, q, qd, t, max_order, None, mode)
    rd = _first_appearance(D, scale)
    if np.any(rd < 0):
        bad = [int(i) for i in np.flatnonzero(rd < 0)]
        raise ValueError(f"task_structure: servo-constraint(s) {bad} see no input up to order {max_order}")
    l = rd.shape[0]
    Dm = np.stack([D[rd[i], i] / scale[rd[i], i] for i in range(l)])
    sv = np.linalg.svd(Dm, compute_uv=False)
    rank = int(np.sum(sv > RELATIVE_DEGREE_RTOL * max(sv[0], 1e-300)))
    dims = model.dims(q)
    for r in range(max(2, int(rd.max())), max_order + 1):
        lay = _Layout(dims.n, dims.m, dims.l, r)
        _, und, internal = _array_diagnostics(model, servo, q, qd, t, lay, mode)
        if float(und) <= DETERMINED_TOL:
            break
    else:
        raise ValueError(f"task_structure: no derivative array of order <= {max_order} determines u^(0) "
                         f"(relative degrees {tuple(int(x) for x in rd)})")
    real = "orthogonal" if (np.all(rd == 2) and rank == l) else ("tangential" if np.all(rd > 2) else "mixed")
    return TaskStructure(tuple(int(x) for x in rd), rank, rank == l, r, int(internal), real, (dims.n, dims.m, dims.l))
