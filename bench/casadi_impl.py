"""CasADi competitor: the crane and LagrangeCTC written with SX from the same parameter values
(Jacobians, phi', gamma by CasADi AD), the same Schur-complement solve and RK4 step; one
closed-loop step generated as C code, compiled with gcc -O3 -march=native, loaded with
casadi.external, `mapaccum` over time and `map(B, "thread", n_cores)` over the batch."""

from __future__ import annotations

import hashlib
import os
import subprocess
import time

import casadi as ca
import numpy as np

from .workloads import ALPHA, BETA, DT, K_ALPHA, K_BETA

BUILD = os.path.join(os.path.dirname(__file__), "_build")


def _norm(v):
    return ca.sqrt(ca.dot(v, v))


def _smooth(x):
    x = ca.fmin(ca.fmax(x, 0.0), 1.0)
    return x**5 * (126.0 + x * (-420.0 + x * (540.0 + x * (-315.0 + 70.0 * x))))


class CraneCasadi:
    def __init__(self, p, r, M):
        self.p, self.r = p, r
        self.Minv = ca.DM(np.linalg.inv(M))
        self.M = ca.DM(M)
        q = ca.SX.sym("q", 6)
        t = ca.SX.sym("t")
        g, c, mp, m2 = float(p["g"]), float(p["com_payload"]), float(p["m_payload"]), float(p["m_P2"])
        L, s = float(p["L_payload"]), float(p["s_FT"])
        r1 = ca.DM(np.asarray(p["r_P1"], float))
        r2, r3, r4 = q[0:2], q[2:4], q[4:6]
        V = m2 * g * q[1] + mp * g * ((1 - c) * q[3] + c * q[5])
        self.C_fn = ca.Function("C", [q], [ca.gradient(V, q)])
        cols = [-ca.gradient(_norm(r2 - r1), q), -ca.gradient(_norm(r3 - r2), q), -ca.gradient(_norm(r4 - r2), q)]
        d = np.asarray(p["d_FT"], float)
        d = d / np.linalg.norm(d)
        e1 = (r4 - r3) / _norm(r4 - r3)
        direction = d[0] * e1 + d[1] * ca.vertcat(-e1[1], e1[0])
        rp = (1 - s) * r3 + s * r4
        cols.append(ca.mtimes(ca.jacobian(rp, q).T, direction))
        self.H_fn = ca.Function("H", [q], [ca.horzcat(*cols)])
        phi = ca.sumsqr(r4 - r3) - L**2
        st, tg, T, L34 = (np.asarray(r[k], float) for k in ("start", "target", "T", "L34"))
        ref = st + (tg - st) * _smooth(t / float(T))
        zc = 0.5 * (q[3] + q[5])
        sigma = ca.vertcat(0.5 * (q[2] + q[4]) - ref[0], zc - ref[1], q[1] - zc - ref[2], q[3] - q[5] - float(L34) * ca.sin(ref[3]))
        self.phi_fn = ca.Function("phi", [q, t], [phi])
        self.sigma_fn = ca.Function("sigma", [q, t], [sigma])

    @staticmethod
    def levels(fn, q, qd, t):
        """value, jac, g' and gamma by CasADi AD (jacobian, jtimes), as in jaxctc.kinematics."""
        qs, ts_ = ca.SX.sym("q", 6), ca.SX.sym("t")
        qds = ca.SX.sym("qd", 6)
        g = fn(qs, ts_)
        x = ca.vertcat(qs, ts_)
        dx = ca.vertcat(qds, 1)
        vel = ca.jtimes(g, x, dx)
        gam = ca.jtimes(vel, x, dx)
        F = ca.Function("lv", [qs, qds, ts_], [g, ca.jacobian(g, qs), vel, gam])
        return F(q, qd, t)

    def ctc_u(self, q, qd, t):
        pv, A, pvel, pgam = self.levels(self.phi_fn, q, qd, t)
        sv, S, svel, sgam = self.levels(self.sigma_fn, q, qd, t)
        H, C, Minv = self.H_fn(q), self.C_fn(q), self.Minv
        b_phi = -pgam - 2 * ALPHA * pvel - BETA**2 * pv
        b_sig = -sgam - K_ALPHA * svel - K_BETA * sv
        MinvAt, MinvH, MinvC = ca.mtimes(Minv, A.T), ca.mtimes(Minv, H), ca.mtimes(Minv, C)
        r1 = -ca.mtimes(A, MinvC) - b_phi
        r2 = -ca.mtimes(S, MinvC) - b_sig
        P = ca.mtimes(A, MinvAt)  # 1 x 1
        Pinv_AMH = ca.mtimes(A, MinvH) / P
        Pinv_r1 = r1 / P
        NH = MinvH - ca.mtimes(MinvAt, Pinv_AMH)
        G = ca.mtimes(S, NH)
        return ca.solve(G, ca.mtimes(S, MinvAt) * Pinv_r1 - r2)

    def accel(self, q, qd, t, u):
        pv, A, pvel, pgam = self.levels(self.phi_fn, q, qd, t)
        b = -pgam - 2 * ALPHA * pvel - BETA**2 * pv
        f = ca.mtimes(self.H_fn(q), u) - self.C_fn(q)
        Minv_f = ca.mtimes(self.Minv, f)
        MinvAt = ca.mtimes(self.Minv, A.T)
        lam = (ca.mtimes(A, Minv_f) - b) / ca.mtimes(A, MinvAt)
        return Minv_f - MinvAt * lam

    def step_function(self, dt=DT):
        x = ca.SX.sym("x", 12)
        t = ca.SX.sym("t")
        q, qd = x[:6], x[6:]
        u = self.ctc_u(q, qd, t)
        k1v = self.accel(q, qd, t, u)
        k1q = qd
        k2q = qd + 0.5 * dt * k1v
        k2v = self.accel(q + 0.5 * dt * k1q, k2q, t + 0.5 * dt, u)
        k3q = qd + 0.5 * dt * k2v
        k3v = self.accel(q + 0.5 * dt * k2q, k3q, t + 0.5 * dt, u)
        k4q = qd + dt * k3v
        k4v = self.accel(q + dt * k3q, k4q, t + dt, u)
        qn = q + dt / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
        qdn = qd + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        return ca.Function("crane_step", [x, t], [ca.vertcat(qn, qdn)])


def compile_external(fn: ca.Function, name: str, flags=("-O3", "-march=native")):
    """Generate C for `fn`, compile it into a shared object (cached by source hash), load it."""
    os.makedirs(BUILD, exist_ok=True)
    t0 = time.perf_counter()
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    cg.add(fn)
    src = os.path.join(BUILD, f"{name}.c")
    cwd = os.getcwd()
    os.chdir(BUILD)
    try:
        cg.generate()
    finally:
        os.chdir(cwd)
    t_gen = time.perf_counter() - t0
    code = open(src, "rb").read()
    key = hashlib.sha1(code + " ".join(flags).encode()).hexdigest()[:12]
    so = os.path.join(BUILD, f"{name}_{key}.so")
    t1 = time.perf_counter()
    cached = os.path.exists(so)
    if not cached:
        subprocess.run(["gcc", *flags, "-shared", "-fPIC", src, "-o", so, "-lm"], check=True)
    t_cc = time.perf_counter() - t1
    return ca.external(fn.name(), so), dict(codegen_s=t_gen, gcc_s=t_cc, gcc_cached=cached, so=so)


def rollout_function(step_ext: ca.Function, N: int, B: int, n_threads: int):
    """x0 (12, B), ts (1, N) -> final states (12, B): mapaccum over time, map over the batch."""
    acc = step_ext.mapaccum("acc", N)
    x0 = ca.MX.sym("x0", 12)
    ts = ca.MX.sym("ts", 1, N)
    X = acc(x0, ts)
    return batched(ca.Function("roll", [x0, ts], [X[:, N - 1]]), B, n_threads)


def rollout_fold(step: ca.Function, N: int):
    """The strongest CasADi formulation of W1 (the reference column): the whole N-step rollout
    as one generated C function, ``step.fold(N)`` (x0 (12,), ts (1, N)) -> x_N, so the time loop
    runs inside the compiled C and only the final state leaves it; compiled like the step (gcc
    -O3 -march=native).  Returns (external, build info); `batched` maps it over the batch."""
    return compile_external(step.fold(N), f"crane_fold{N}")


def batched(fn: ca.Function, B: int, n_threads: int) -> ca.Function:
    """`fn` mapped over B columns on n_threads threads (CasADi's thread map), itself for B = 1."""
    return fn.map(B, "thread", n_threads) if B > 1 else fn
