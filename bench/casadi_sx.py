"""CasADi SX functions (C, H, phi, sigma with the target as a parameter) of the W2 models, from
the same parameter values as the jaxctc models, and the CasADi counterpart of jaxctc's direct
discretization on them (`be_rollout`: W2 and W4)."""

from __future__ import annotations

import casadi as ca
import numpy as np

# private, kept: the least-squares static guess for (lam, u) that starts jaxctc's own Newton
# march, so that CasADi's rootfinder starts from the same point (no public name computes it)
from jaxctc._method.discretization import static_inputs

from ._report import best_of
from .casadi_impl import _norm, _smooth
from .workloads import DT


def model_sx(exm, servo):
    p = {k: np.asarray(v, float) for k, v in exm.model.params.items()}
    r = {k: np.asarray(v, float) for k, v in servo.params.items()}
    g = float(p["g"])
    if exm.name == "crane":
        n, m, l = 6, 1, 4
        q = ca.SX.sym("q", n)
        c, mp, m2 = float(p["com_payload"]), float(p["m_payload"]), float(p["m_P2"])
        r1 = ca.DM(p["r_P1"])
        r2, r3, r4 = q[0:2], q[2:4], q[4:6]
        V = m2 * g * q[1] + mp * g * ((1 - c) * q[3] + c * q[5])
        cols = [-ca.gradient(_norm(r2 - r1), q), -ca.gradient(_norm(r3 - r2), q), -ca.gradient(_norm(r4 - r2), q)]
        d = p["d_FT"] / np.linalg.norm(p["d_FT"])
        e1 = (r4 - r3) / _norm(r4 - r3)
        direction = d[0] * e1 + d[1] * ca.vertcat(-e1[1], e1[0])
        s = float(p["s_FT"])
        cols.append(ca.mtimes(ca.jacobian((1 - s) * r3 + s * r4, q).T, direction))
        H = ca.horzcat(*cols)
        phi = ca.sumsqr(r4 - r3) - float(p["L_payload"]) ** 2
        t, tg = ca.SX.sym("t"), ca.SX.sym("tg", 4)
        ref = r["start"] + (tg - r["start"]) * _smooth(t / float(r["T"]))
        zc = 0.5 * (q[3] + q[5])
        sig = ca.vertcat(0.5 * (q[2] + q[4]) - ref[0], zc - ref[1], q[1] - zc - ref[2],
                         q[3] - q[5] - float(r["L34"]) * ca.sin(ref[3]))
    elif exm.name == "cartpole":
        n, m, l = 4, 2, 1
        q = ca.SX.sym("q", n)
        mb = float(p["m_pendulum"])
        cb = float(p["com_pendulum"])
        V = float(p["m_cart"]) * g * q[1] + float(p["m_tip"]) * g * q[3] + mb * g * ((1 - cb) * q[1] + cb * q[3])
        d = p["d_F"] / np.linalg.norm(p["d_F"])
        H = ca.vertcat(d[0], d[1], 0.0, 0.0)
        ax = p["axis_rail"] / np.linalg.norm(p["axis_rail"])
        nrm = np.array([-ax[1], ax[0]])
        phi = ca.vertcat(ca.dot(ca.DM(nrm), q[0:2] - ca.DM(p["origin_rail"])),
                         ca.sumsqr(q[2:4] - q[0:2]) - float(p["L_pendulum"]) ** 2)
        t, tg = ca.SX.sym("t"), ca.SX.sym("tg", 1)
        ref = r["start"] + (tg - r["start"]) * _smooth(t / float(r["T"]))
        sig = q[2] - ref[0]
    elif exm.name == "trolley_crane":
        n, m, l = 4, 1, 2
        q = ca.SX.sym("q", n)
        V = float(p["m_trolley"]) * g * q[1] + float(p["m_load"]) * g * q[3]
        d = p["d_F"] / np.linalg.norm(p["d_F"])
        H = ca.horzcat(ca.vertcat(d[0], d[1], 0.0, 0.0), -ca.gradient(_norm(q[2:4] - q[0:2]), q))
        ax = p["axis_rail"] / np.linalg.norm(p["axis_rail"])
        nrm = np.array([-ax[1], ax[0]])
        phi = ca.dot(ca.DM(nrm), q[0:2] - ca.DM(p["origin_rail"]))
        t, tg = ca.SX.sym("t"), ca.SX.sym("tg", 2)
        ref = r["start"] + (tg - r["start"]) * _smooth(t / float(r["T"]))
        sig = q[2:4] - ref
    else:
        raise ValueError(exm.name)
    fns = dict(
        C=ca.Function("C", [q], [ca.gradient(V, q)]),
        H=ca.Function("H", [q], [H]),
        phi=ca.Function("phi", [q], [phi]),
        A=ca.Function("A", [q], [ca.jacobian(phi, q)]),
        sigma=ca.Function("sigma", [q, t, tg], [sig]),
    )
    return n, m, l, fns


def be_rollout(exm, servo, targets, Nd, n_cores, reps, h=DT):
    """The same backward-Euler residual as jaxctc's (`jaxctc.Discretization(scheme="be")`) in
    CasADi SX, solved by CasADi's rootfinder('newton'), mapaccum over Nd steps of h, map over the
    batch of targets (B, l) (threads): (best wall time of `reps` calls, final q (B, n))."""
    n, m, l, fns = model_sx(exm, servo)
    nz = n + m + l
    z = ca.SX.sym("z", nz)
    qk, vk = ca.SX.sym("q", n), ca.SX.sym("v", n)
    t1 = ca.SX.sym("t1")
    tg = ca.SX.sym("tg", servo.params["target"].shape[0])
    v1, lam, u = z[:n], z[n:n + m], z[n + m:]
    q1 = qk + h * v1
    Mx = ca.DM(np.asarray(exm.model.M(exm.q0)))
    A = fns["A"](q1)
    dyn = ca.mtimes(Mx, v1 - vk) + h * (fns["C"](q1) + ca.mtimes(A.T, lam) - ca.mtimes(fns["H"](q1), u))
    F = ca.vertcat(dyn, fns["phi"](q1), fns["sigma"](q1, t1, tg))
    par = ca.vertcat(qk, vk, t1, tg)
    G = ca.Function("G", [z, par], [F])
    rf = ca.rootfinder("rf", "newton", G, {"abstol": 1e-13, "max_iter": 20, "error_on_fail": False})
    # one step: carry x = (q, v, z) -> next carry
    x = ca.MX.sym("x", 2 * n + nz)
    tt = ca.MX.sym("tt")
    tgm = ca.MX.sym("tg", tg.shape[0])
    zn = rf(x[2 * n:], ca.vertcat(x[:n], x[n:2 * n], tt, tgm))
    qn = x[:n] + h * zn[:n]
    stepf = ca.Function("be_step", [x, tt, tgm], [ca.vertcat(qn, zn[:n], zn)])
    acc = stepf.mapaccum("acc", Nd)
    x0 = ca.MX.sym("x0", 2 * n + nz)
    tsm = ca.MX.sym("ts", 1, Nd)
    tgs = ca.MX.sym("tgs", tg.shape[0])
    X = acc(x0, tsm, ca.repmat(tgs, 1, Nd))
    roll = ca.Function("roll", [x0, tsm, tgs], [X[:n, Nd - 1]])
    B = targets.shape[0]
    rollB = roll.map(B, "thread", n_cores)
    # every member starts at the model's start, with (lam, u) from the static guess (it does not
    # depend on the target)
    lam0, u0 = static_inputs(exm.model, exm.q0, exm.qd0, 0.0)
    start = np.concatenate([np.asarray(exm.q0), np.asarray(exm.qd0), np.asarray(exm.qd0), np.asarray(lam0), np.asarray(u0)])
    X0 = np.tile(start[:, None], (1, B))
    ts = (np.arange(1, Nd + 1) * h)[None, :]
    t, out = best_of(lambda: np.asarray(rollB(X0, ts, targets.T)), reps)
    return t, out.T
