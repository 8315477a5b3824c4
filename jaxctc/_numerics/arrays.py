"""The derivative array's unknowns and residual (docs/theory.md, section 4D), shared by the
derivative-array methods and `task_structure`.

The array of order r at time t has the unknowns z = (q^(0..r), lam^(0..r-2), u^(0..r-2)) and
the equations sigma^(j) = 0, phi^(j) = 0 (j = 0..r) and (3.1) differentiated 0..r-2 times.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from .. import _config
from .taylor import (
    _dyn_series,
    _phi_series,
    _sigma_series,
    _state_series,
    _static_guess,
    taylor_shift,
)
from .gauss_newton import _after

__all__ = ["_Layout", "_array_residual", "_cold_guess"]


class _Layout(NamedTuple):
    """Sizes and the flat layout of the unknowns: Q = q^(0..r) (or q^(2..r) when `fixed`, the
    controller's array with the measured (q, q')), Lam = lam^(0..r-2), U = u^(0..r-2)."""

    n: int
    m: int
    l: int
    r: int
    fixed: bool = False

    @property
    def nq(self):
        return self.r - 1 if self.fixed else self.r + 1

    def split(self, z):
        n, m, l, c = self.n, self.m, self.l, self.r - 1
        a, b = self.nq * n, self.nq * n + c * m
        return z[:a].reshape(self.nq, n), z[a:b].reshape(c, m), z[b:].reshape(c, l)

    def join(self, Q, Lam, U):
        return jnp.concatenate([jnp.ravel(Q), jnp.ravel(Lam), jnp.ravel(U)])

    def shift(self, z, h):
        return self.join(*(taylor_shift(x, h) for x in self.split(z)))

    @property
    def u_cols(self):
        s = self.nq * self.n + (self.r - 1) * self.m
        return (s, s + self.l)

    @property
    def state_cols(self):  # columns of (q, q') among the unknowns (none for the controller)
        return None if self.fixed else (0, 2 * self.n)


def _array_residual(lay: _Layout, mode: str):
    """z -> [sigma^(0..r); phi^(0..r); g^(0..r-2)] of the inverse-dynamics array; args = (model,
    servo, t)."""

    def F(z, args):
        model, servo, t = args
        Q, Lam, U = lay.split(z)
        parts = [_sigma_series(servo, Q, t, lay.r, mode).ravel()]
        if lay.m:
            parts.append(_phi_series(model, Q, t, lay.r, mode).ravel())
        parts.append(_dyn_series(model, Q, Lam, U, t, lay.r - 2, mode).ravel())
        return jnp.concatenate(parts)

    return F


@_config.jit(static_argnames=("lay", "mode"))
def _cold_guess(model, q, qd, t, lay: _Layout, mode):
    """Guess for the array at (q, qd, t): the motion under the static inputs held constant."""
    lam0, u0 = _static_guess(model, q, qd, t)
    U = [u0] + [jnp.zeros_like(u0)] * (lay.r - 2)
    Q, Lam = _state_series(model, _after(q, u0), qd, t, U, lay.r - 2, mode)  # its LU after the guess's SVD
    Qs = jnp.stack(Q[2:] if lay.fixed else Q)
    return lay.join(Qs, jnp.stack(Lam).reshape(lay.r - 1, lay.m), jnp.stack(U))
