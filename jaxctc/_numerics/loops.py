"""Loop carries that enter `lax.scan` / `lax.while_loop` with the structure they end up with.

Under `jax.vmap`, JAX's loop rules find which carries are batched by a fixpoint: they batch the
loop body with the initial values' batching, and again while a carry comes out batched that went
in unbatched (a counter initialised to 0, an accumulator initialised to zeros, a state vmapped
only through the model's parameters).  Under `jax.jvp` / `jax.grad` the same happens with
symbolically-zero tangents.  Each extra pass traces the whole body again (for the closed loop:
the controller step and the plant's vector field), so it costs trace time, not run time.

`entangle(init, *refs)` returns `init` with the same values, bit for bit, but batched and with a
(numerically zero) tangent wherever any leaf of `refs` (the loop's inputs) is batched or has a
tangent, so the loop rules reach their fixpoint in the first pass.  Use it only for carries that
would become batched / tangent-carrying anyway (everything a loop computes from its inputs); an
unbatched integer counter of a loop that never depends on its inputs needs no entangling.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

__all__ = ["entangle"]


def _zero(refs, dtype) -> jax.Array | None:
    """+0.0 (dtype) that depends on every real floating leaf of refs: batched where one is
    batched, with a zero tangent where one has a tangent; None without such leaves.  Two
    operations per leaf (a sum and an add) and four more, outside the loop."""
    s = None
    for x in jax.tree_util.tree_leaves(refs):
        x = jnp.asarray(x)
        if x.size == 0 or not jnp.issubdtype(x.dtype, jnp.floating):
            continue
        x = jnp.sum(x).astype(dtype)
        s = x if s is None else s + x
    if s is None:
        return None
    d = s - jax.lax.stop_gradient(s)  # +0.0 for a finite s (NaN otherwise), tangent ds
    return jnp.zeros((), dtype) * jnp.where(jnp.isfinite(d), d, jnp.zeros((), dtype))  # +0.0, tangent 0 * ds


def entangle(init: Any, *refs: Any) -> Any:
    """`init` (a pytree) with unchanged values whose floating leaves are batched and carry a zero
    tangent, and whose other leaves are batched, wherever a leaf of `refs` is (see the module
    docstring).  A floating leaf x becomes x - (+0.0): the same bits, signed zeros and NaNs
    included; another leaf x becomes where(b, x, x) with b a batched False."""
    dtype = jnp.result_type(float)
    z = _zero(refs, dtype)
    if z is None:
        return init
    b = jnp.isnan(z)  # False, batched like z

    def one(x):
        x = jnp.asarray(x)
        if jnp.issubdtype(x.dtype, jnp.floating):
            return x - z.astype(x.dtype)
        return jnp.where(b, x, x)

    return jax.tree_util.tree_map(one, init)
