"""`DerivativeArray`: the inverse-dynamics method object of the derivative arrays
(docs/theory.md, section 4D), for `inverse_dynamics`."""

from __future__ import annotations

import dataclasses
from typing import ClassVar, Optional

import jax

from . import _checks as checks
from ._derivative_array import derivative_array_inverse_dynamics
from ._inverse import InverseDynamicsMethod
from ._simulate import Trajectory
from ._taylor import MODES, _concrete

__all__ = ["DerivativeArray"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DerivativeArray(InverseDynamicsMethod):
    """Inverse dynamics from the derivative array, solved pointwise (docs/theory.md, section 4D).

    At each time the servo-constraints sigma^(0..r), the geometric constraints phi^(0..r) and the
    dynamics (3.1) differentiated 0..r-2 times, all exact by Taylor-mode autodiff, are solved by
    minimum-norm Gauss-Newton for the derivatives of q (to order r), lam and u (to order r-2):
    no numerical differentiation of the task, so the input error does not grow as h shrinks.
    Free directions of (q, q') (the internal dynamics) are integrated by RK4 on the projected
    vector field.

    Arguments:
        order: the array order r; None (default) finds it with `task_structure` at the start
            (needs concrete arguments: under `jax.jit` pass `order` and `integrate`).
        integrate: integrate the internal dynamics (None: when the internal dimension is > 0).
        tol: tolerance on the scaled residual; max_iter: Gauss-Newton iterations per solve.
        mode: Taylor mode, "jet" (`jax.experimental.jet`) or "jvp" (nested JVPs, for models
            using a primitive jet lacks).

    The stats hold per step "iterations", "residual", "cond" (equilibrated condition number),
    "undetermined" (how much of u^(0) lies in the null space; SINGULAR when it does) and
    "free_state", plus "order" (`task_structure` gives the internal dimension).
    """

    name: ClassVar[str] = "derivative_array"
    float64_required: ClassVar[bool] = True

    order: Optional[int] = dataclasses.field(default=None, metadata=dict(static=True))
    integrate: Optional[bool] = dataclasses.field(default=None, metadata=dict(static=True))
    tol: float = dataclasses.field(default=1e-10, metadata=dict(static=True))
    max_iter: int = dataclasses.field(default=8, metadata=dict(static=True))
    mode: str = dataclasses.field(default="jet", metadata=dict(static=True))

    def check(self, model, servo, ts, q0, qd0, dims) -> None:
        if self.mode not in MODES:
            raise ValueError(f"DerivativeArray: 'mode' must be one of {MODES}, got {self.mode!r}")
        checks.positive_int(self.max_iter, "max_iter", "DerivativeArray")
        checks.positive_tol(self.tol, "tol", "DerivativeArray")
        if self.order is not None and int(self.order) < 2:
            raise ValueError(f"DerivativeArray: 'order' must be >= 2 (inputs act at acceleration level), got {self.order}")

    def prepare(self, model, servo, ts, q0, qd0) -> "DerivativeArray":
        """The method with `order` and `integrate` from `task_structure` at the (concrete)
        start, found here once instead of inside the compiled solve; unchanged when both are
        given or the arguments are traced (then `solve` asks for them)."""
        if (self.order is not None and self.integrate is not None) or not _concrete(q0, qd0, ts, model, servo):
            return self
        from ._structure import task_structure

        st = task_structure(model, servo, q0, qd0, ts[0], mode=self.mode)
        return dataclasses.replace(self, order=st.order if self.order is None else self.order,
                                   integrate=st.internal_dimension > 0 if self.integrate is None else self.integrate)

    def solve(self, model, servo, ts, q0, qd0):
        q, qd, u, lam, status, stats = derivative_array_inverse_dynamics(
            model, servo, ts, q0, qd0, order=self.order, integrate=self.integrate, tol=self.tol,
            max_iter=self.max_iter, mode=self.mode,
        )
        arrays = {k: v for k, v in stats.items() if hasattr(v, "shape")}
        scalars = {k: v for k, v in stats.items() if not hasattr(v, "shape") and v is not None}
        return Trajectory(ts, q, qd, u, lam, status), {**arrays, **scalars}
