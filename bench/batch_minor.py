"""Experiment (issue 19, item 2): the W1 rollout with every batched value laid out batch-minor.

Under `jax.vmap` each value of the closed-loop step is an array (B, k, ...) with the batch as its
leading (major) axis, so an entry x[:, i, j] of a small matrix is a strided vector.  The
hypothesis measured here: with the batch as the *last* axis, every scalar of the unrolled small
solves is a contiguous (B,) vector and XLA's CPU loops vectorise over it.

`vmap_minor(f)` is a batching interpreter written for the measurement.  It traces f for one
batch member and evaluates its jaxpr with each batched value carried as (..., B):
- elementwise primitives broadcast unbatched operands; slices, squeezes, reshapes, transposes,
  broadcasts, reductions, concatenation / stacking / splitting, pads and dynamic slices with
  unbatched indices keep the batch axis last;
- `dot_general` becomes a broadcast product and a sum over the contracted axes (the operands are
  tiny matrices);
- `scan` and `while` loops are evaluated with their bodies interpreted the same way (a while
  loop whose predicate is batched runs while any member's holds and keeps finished members'
  values); `jit` calls are inlined; `custom_jvp` / `custom_vjp` calls are evaluated as their
  primal (the interpreter is for forward evaluation only);
- any other primitive with a batched operand goes through JAX's own batching rule, the batch
  axis moved last on both sides (`jax.vmap(..., in_axes=-1, out_axes=-1)`).

`python -m bench.batch_minor [--smoke]` times W1's rollout (`bench.run.jax_w1`'s function:
crane, `LagrangeCTC`, `save="final"`) under `jax.vmap` and under `vmap_minor` for several batch
sizes in one process (alternating calls), checks that both give the same final states (relative
1e-12) and statuses, and times a micro-benchmark: twenty unrolled 6 x 6 products with a constant
matrix written both ways.  The outcome is in bench/NOTES.md (round 14).
"""

from __future__ import annotations

import sys
import time

if __name__ == "__main__":  # `python -m bench.batch_minor`: the XLA CPU settings of `python -m bench`
    from ._flags import set_xla_flags

    set_xla_flags()

import numpy as np

import jax
import jax.extend.core as jcore
import jax.numpy as jnp
from jax import lax

_ELEMENTWISE = frozenset("""
    abs acos acosh add add_any and asin asinh atan atan2 atanh cbrt ceil clamp conj convert_element_type
    copy copy_p cos cosh digamma div eq erf erf_inv erfc exp exp2 expm1 floor ge gt imag integer_pow
    is_finite le lgamma log log1p logistic lt max min mul ne neg nextafter not or population_count pow
    real reduce_precision rem round rsqrt select_n shift_left shift_right_arithmetic shift_right_logical
    sign sin sinh sqrt square stop_gradient sub tan tanh xor""".split())
_KEEP_AXES = frozenset(("squeeze", "reduce_sum", "reduce_max", "reduce_min", "reduce_and", "reduce_or",
                        "reduce_prod", "concatenate", "stack", "split"))


def _full(x, shape, B):
    """An unbatched value (of rank 0 or len(shape)) broadcast to shape + (B,)."""
    x = jnp.asarray(x)
    return lax.broadcast_in_dim(x, tuple(shape) + (B,), tuple(range(x.ndim)))


def _lifted(vals, flags, avals, B):
    return [v if f else _full(v, a.shape, B) for v, f, a in zip(vals, flags, avals)]


def _batched_outputs(jaxpr, in_flags) -> list:
    """Which of the jaxpr's outputs depend on a batched input (a data-flow pass, nothing traced)."""
    env = dict(zip(jaxpr.invars, in_flags))

    def read(v):
        return False if isinstance(v, jcore.Literal) else env.get(v, False)

    for e in jaxpr.eqns:
        ins = [read(v) for v in e.invars]
        outs = _loop_flags(e, ins) if e.primitive.name in ("scan", "while") else [any(ins)] * len(e.outvars)
        env.update(zip(e.outvars, outs))
    return [read(v) for v in jaxpr.outvars]


def _loop_flags(e, ins) -> list:
    """The batched carries of a loop: the fixpoint over its body (a carry that leaves the body
    batched is batched on entry too); a while loop with a batched predicate batches them all."""
    p = e.params
    if e.primitive.name == "scan":
        nc, nk = p["num_consts"], p["num_carry"]
        consts, carry, xs = ins[:nc], ins[nc:nc + nk], ins[nc + nk:]
        while True:
            out = _batched_outputs(p["jaxpr"].jaxpr, consts + carry + xs)
            new = [a or b for a, b in zip(carry, out[:nk])]
            if new == carry:
                return carry + out[nk:]
            carry = new
    cn, bn = p["cond_nconsts"], p["body_nconsts"]
    cc, bc, carry = ins[:cn], ins[cn:cn + bn], ins[cn + bn:]
    while True:
        new = [a or b for a, b in zip(carry, _batched_outputs(p["body_jaxpr"].jaxpr, bc + carry))]
        if _batched_outputs(p["cond_jaxpr"].jaxpr, cc + new)[0]:
            new = [True] * len(new)
        if new == carry:
            return carry
        carry = new


def eval_minor(jaxpr, consts, args, flags, B):
    """Evaluate `jaxpr`; batched values (flags True) carry the batch as their last axis.
    Returns (outputs, their flags)."""
    env = {}

    def read(v):
        return (v.val, False) if isinstance(v, jcore.Literal) else env[v]

    env.update((v, (c, False)) for v, c in zip(jaxpr.constvars, consts))
    env.update((v, (a, f)) for v, a, f in zip(jaxpr.invars, args, flags))
    for e in jaxpr.eqns:
        vals, fl = zip(*[read(v) for v in e.invars]) if e.invars else ((), ())
        if any(fl):
            outs, ofl = _rule(e, list(vals), list(fl), B)
        else:
            with e.ctx.manager:
                out = e.primitive.bind(*vals, **e.primitive.get_bind_params(e.params))
            outs = out if e.primitive.multiple_results else [out]
            ofl = [False] * len(outs)
        for v, o, f in zip(e.outvars, outs, ofl):
            if not isinstance(v, jcore.DropVar):
                env[v] = (o, f)
    res = [read(v) for v in jaxpr.outvars]
    return [x for x, _ in res], [f for _, f in res]


def _rule(e, vals, fl, B):
    """One equation with at least one batched operand: (outputs, flags)."""
    name, p = e.primitive.name, e.params
    avals = [v.aval for v in e.invars]
    if name in _ELEMENTWISE:
        shape = e.outvars[0].aval.shape
        xs = []
        for x, f, a in zip(vals, fl, avals):
            if f and a.ndim != len(shape):  # a batched scalar against array operands
                x = lax.broadcast_in_dim(x, shape + (B,), (len(shape),))
            elif not f:  # (lax broadcasts size-1 axes of operands of equal rank itself)
                x = _full(x, a.shape if a.ndim == len(shape) else shape, B)
            xs.append(x)
        return [e.primitive.bind(*xs, **p)], [True]
    if name in _KEEP_AXES:  # axis parameters unchanged: the batch axis is after them all
        out = e.primitive.bind(*_lifted(vals, fl, avals, B), **p)
        outs = list(out) if e.primitive.multiple_results else [out]
        return outs, [True] * len(outs)
    if name == "slice":
        st = p["strides"]
        return [lax.slice(vals[0], tuple(p["start_indices"]) + (0,), tuple(p["limit_indices"]) + (B,),
                          None if st is None else tuple(st) + (1,))], [True]
    if name == "broadcast_in_dim":
        shape = tuple(p["shape"])
        return [lax.broadcast_in_dim(vals[0], shape + (B,), tuple(p["broadcast_dimensions"]) + (len(shape),))], [True]
    if name == "reshape" and p.get("dimensions") is None:
        return [lax.reshape(vals[0], tuple(p["new_sizes"]) + (B,))], [True]
    if name == "transpose":
        perm = tuple(p["permutation"])
        return [lax.transpose(vals[0], perm + (len(perm),))], [True]
    if name == "pad" and not fl[1]:
        return [lax.pad(vals[0], vals[1], tuple(p["padding_config"]) + ((0, 0, 0),))], [True]
    if name == "dynamic_slice" and not any(fl[1:]):
        return [lax.dynamic_slice(vals[0], list(vals[1:]) + [0], tuple(p["slice_sizes"]) + (B,))], [True]
    if name == "dynamic_update_slice" and not any(fl[2:]):
        a, u = _lifted(vals[:2], fl[:2], avals[:2], B)
        return [lax.dynamic_update_slice(a, u, list(vals[2:]) + [0])], [True]
    if name == "dot_general":
        return [_dot(vals, fl, avals, p, B)], [True]
    if name == "optimization_barrier":
        return list(e.primitive.bind(*vals, **p)), fl
    if name in ("jit", "custom_jvp_call", "custom_vjp_call"):
        cj = p["jaxpr"] if name == "jit" else p["call_jaxpr"]
        return eval_minor(cj.jaxpr, cj.consts, vals, fl, B)
    if name == "scan":
        return _scan(e, vals, fl, B)
    if name == "while":
        return _while(e, vals, fl, B)
    params = e.primitive.get_bind_params(p)  # anything else: JAX's rule, batch axis last
    out = jax.vmap(lambda *xs: e.primitive.bind(*xs, **params), in_axes=[-1 if f else None for f in fl],
                   out_axes=-1, axis_size=B)(*vals)
    outs = list(out) if e.primitive.multiple_results else [out]
    return outs, [True] * len(outs)


def _dot(vals, fl, avals, p, B):
    """dot_general as a broadcast product summed over the contracted axes, batch axis last."""
    (lc, rc), (lb, rb) = p["dimension_numbers"]
    (x, y), (xa, ya) = vals, avals
    lf = [d for d in range(xa.ndim) if d not in lc and d not in lb]
    rf = [d for d in range(ya.ndim) if d not in rc and d not in rb]
    nb, nl, nr, nc = len(lb), len(lf), len(rf), len(lc)
    xt = lax.transpose(x, tuple(lb) + tuple(lf) + tuple(lc) + ((xa.ndim,) if fl[0] else ()))
    yt = lax.transpose(y, tuple(rb) + tuple(rf) + tuple(rc) + ((ya.ndim,) if fl[1] else ()))
    shape = xt.shape[:nb + nl] + yt.shape[nb:nb + nr] + xt.shape[nb + nl:nb + nl + nc] + (B,)
    last = (nb + nl + nr + nc,)
    xe = lax.broadcast_in_dim(xt, shape, tuple(range(nb + nl)) + tuple(range(nb + nl + nr, last[0]))
                              + (last if fl[0] else ()))
    ye = lax.broadcast_in_dim(yt, shape, tuple(range(nb)) + tuple(range(nb + nl, last[0])) + (last if fl[1] else ()))
    out = lax.reduce_sum(xe * ye, tuple(range(nb + nl + nr, last[0]))) if nc else xe * ye
    pt = p.get("preferred_element_type")
    return out if pt is None else out.astype(pt)


def _entering(vals, fl, want, avals, B):
    """Loop carries batched where the loop's fixpoint says so."""
    return [_full(v, a.shape, B) if w and not f else v for v, f, w, a in zip(vals, fl, want, avals)]


def _scan(e, vals, fl, B):
    p = e.params
    nc, nk = p["num_consts"], p["num_carry"]
    oflags = _loop_flags(e, fl)
    cflags, body = oflags[:nk], p["jaxpr"]
    consts, cfl, xs, xfl = vals[:nc], fl[:nc], vals[nc + nk:], fl[nc + nk:]
    carry = _entering(vals[nc:nc + nk], fl[nc:nc + nk], cflags, [v.aval for v in e.invars[nc:nc + nk]], B)
    oavals = [v.aval for v in body.jaxpr.outvars]

    def step(c, x):
        outs, of = eval_minor(body.jaxpr, body.consts, consts + list(c) + list(x), cfl + cflags + xfl, B)
        outs = _entering(outs, of, oflags, oavals, B)
        return outs[:nk], outs[nk:]

    c, ys = lax.scan(step, carry, xs, length=p["length"], reverse=p["reverse"], unroll=p["unroll"])
    return list(c) + list(ys), oflags  # batched ys stack as (T, ..., B): the batch stays last


def _while(e, vals, fl, B):
    p = e.params
    cn, bn = p["cond_nconsts"], p["body_nconsts"]
    oflags = _loop_flags(e, fl)
    cc, ccf, bc, bcf = vals[:cn], fl[:cn], vals[cn:cn + bn], fl[cn:cn + bn]
    cavals = [v.aval for v in e.invars[cn + bn:]]
    carry = _entering(vals[cn + bn:], fl[cn + bn:], oflags, cavals, B)
    cj, bj = p["cond_jaxpr"], p["body_jaxpr"]
    per_member = _batched_outputs(cj.jaxpr, ccf + oflags)[0]  # then every carry is batched (_loop_flags)

    def pred(c):
        (o,), _ = eval_minor(cj.jaxpr, cj.consts, cc + list(c), ccf + oflags, B)
        return o

    def cond(c):
        o = pred(c)
        return jnp.any(o) if per_member else o

    def body(c):
        outs, of = eval_minor(bj.jaxpr, bj.consts, bc + list(c), bcf + oflags, B)
        outs = _entering(outs, of, oflags, cavals, B)
        if per_member:  # members whose predicate is False keep their values
            go = pred(c)
            outs = [lax.select(lax.broadcast_in_dim(go, n.shape, (n.ndim - 1,)), n, old) for n, old in zip(outs, c)]
        return outs

    return list(lax.while_loop(cond, body, carry)), oflags


def vmap_minor(f):
    """Like `jax.vmap(f)` (every argument leaf batched along axis 0, outputs batched along axis 0),
    evaluated with the batch as the last axis of every batched value inside."""

    def batched(*args):
        flat, tree = jax.tree_util.tree_flatten(args)
        B = flat[0].shape[0]
        one = [jax.ShapeDtypeStruct(x.shape[1:], x.dtype) for x in flat]
        cj, out_shape = jax.make_jaxpr(lambda *xs: f(*jax.tree_util.tree_unflatten(tree, xs)), return_shape=True)(*one)
        outs, ofl = eval_minor(cj.jaxpr, cj.consts, [jnp.moveaxis(x, 0, -1) for x in flat], [True] * len(flat), B)
        outs = [jnp.moveaxis(o, -1, 0) if b else jnp.broadcast_to(o, (B,) + jnp.shape(o)) for o, b in zip(outs, ofl)]
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(out_shape), outs)

    return batched


# ------------------------------------------------------------------------------------ measurement

def _micro(reps):
    """Twenty unrolled products with a constant 6 x 6 matrix, B = 4096: (batch-minor, batch-major) us."""
    from jaxctc._config import compiler_options

    M = jnp.asarray(np.random.default_rng(0).random((6, 6)))

    def minor(x):  # x (6, B)
        for _ in range(20):
            x = sum(M[:, k:k + 1] * x[k:k + 1, :] for k in range(6)) * 0.3 + x
        return x

    def major(x):  # x (B, 6)
        for _ in range(20):
            x = sum(M[:, k][None, :] * x[:, k:k + 1] for k in range(6)) * 0.3 + x
        return x

    x = jnp.asarray(np.random.default_rng(1).random((6, 4096)))
    out = []
    for fn, arg in ((minor, x), (major, x.T)):
        comp = jax.jit(fn, compiler_options=compiler_options()).lower(arg).compile()
        jax.block_until_ready(comp(arg))
        ts = []
        for _ in range(reps * 50):
            t0 = time.perf_counter()
            jax.block_until_ready(comp(arg))
            ts.append(time.perf_counter() - t0)
        out.append(min(ts) * 1e6)
    return out


def run(smoke: bool, reps: int, failures: list) -> dict:
    from .common import DT, batch_states, crane
    import jaxctc

    ex = crane()
    N = 20 if smoke else 200
    ctl, plant = jaxctc.LagrangeCTC(ex.model, ex.servo), jaxctc.Plant(ex.model)
    ts = jnp.asarray(np.arange(N + 1) * DT)

    def roll(q0, qd0):  # bench.run.jax_w1's rollout
        r = jaxctc.closed_loop(plant, ctl, q0, qd0, ts, unroll=2, throw=False, save="final")
        return r.q[-1], r.qd[-1], r.status[0]

    res = dict(steps=N, batches={})
    for B in (4,) if smoke else (64, 256, 1024, 4096):
        q0, qd0 = (jnp.asarray(a) for a in batch_states(ex, B))
        comps = {k: jax.jit(v(roll)).lower(q0, qd0).compile() for k, v in (("vmap", jax.vmap), ("minor", vmap_minor))}
        outs = {k: jax.block_until_ready(c(q0, qd0)) for k, c in comps.items()}
        best = dict.fromkeys(comps, float("inf"))
        for _ in range(2 * reps):  # alternating calls: the host's speed drifts
            for k, c in comps.items():
                t0 = time.perf_counter()
                jax.block_until_ready(c(q0, qd0))
                best[k] = min(best[k], time.perf_counter() - t0)
        (qa, qda, sa), (qb, qdb, sb) = outs["vmap"], outs["minor"]
        d = max(float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(a))) for a, b in ((qa, qb), (qda, qdb)))
        if not (d <= 1e-12 and bool(jnp.all(sa == sb))):
            failures.append(f"batch-minor B={B}: final states differ by {d:.2e} or the statuses differ")
        res["batches"][B] = dict(vmap=B * N / best["vmap"], minor=B * N / best["minor"], rel_diff=d)
        print(f"B={B}: jax.vmap {res['batches'][B]['vmap']:.3g}, batch-minor {res['batches'][B]['minor']:.3g} "
              f"trajectory-steps/s (rel. diff {d:.1e})", flush=True)
    res["micro_us"] = dict(zip(("minor", "major"), _micro(1 if smoke else reps)))
    return res


def markdown(r: dict) -> list:
    L = ["", f"## Batch-minor experiment (W1 rollout, {r['steps']} steps, one process, best of alternating calls)", "",
         "| B | jax.vmap steps/s | batch-minor steps/s | minor / vmap | final states rel. diff |", "|---|---|---|---|---|"]
    for B, v in r["batches"].items():
        L.append(f"| {B} | {v['vmap']:.3g} | {v['minor']:.3g} | {v['minor'] / v['vmap']:.2f} | {v['rel_diff']:.1e} |")
    m = r["micro_us"]
    L += ["", f"Micro-benchmark (20 unrolled 6 x 6 products, B = 4096): batch-minor {m['minor']:.0f} us, "
          f"batch-major {m['major']:.0f} us.", ""]
    return L


def main(argv=None) -> int:
    from .common import standalone

    return standalone("batch_minor", run, markdown, argv)


if __name__ == "__main__":
    sys.exit(main())
