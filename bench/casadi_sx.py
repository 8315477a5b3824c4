"""CasADi SX functions (C, H, phi, sigma with the target as a parameter) of the W2 models, from
the same parameter values as the jaxctc models."""

from __future__ import annotations

import casadi as ca
import numpy as np

from .casadi_impl import _norm, _smooth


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
