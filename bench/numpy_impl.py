"""Batched NumPy competitor: the same closed-loop step (LagrangeCTC through the Schur complement of
the constant M, RK4 plant with the Baumgarte-stabilised multipliers), vectorised over the batch
(arrays (B, ...)), hand-derived Jacobians of the closed-form crane expressions, stacked
`np.linalg.solve` for the (B, 4, 4) coupling systems."""

from __future__ import annotations

import numpy as np

from .workloads import ALPHA, BETA, DT, K_ALPHA, K_BETA, smooth


class CraneNumpy:
    def __init__(self, p, r, M):
        self.p, self.r = p, r
        self.Minv = np.linalg.inv(M)
        g = float(p["g"])
        c = float(p["com_payload"])
        mp = float(p["m_payload"])
        self.C = np.array([0.0, float(p["m_P2"]) * g, 0.0, mp * g * (1 - c), 0.0, mp * g * c])
        self.L = float(p["L_payload"])
        self.s = float(p["s_FT"])
        self.r1 = np.asarray(p["r_P1"], float)
        self.L34 = float(r["L34"])
        # sigma (3.16) is linear in q: constant sigma_q
        S = np.zeros((4, 6))
        S[0, 2] = S[0, 4] = 0.5
        S[1, 3] = S[1, 5] = 0.5
        S[2, 1] = 1.0
        S[2, 3] = S[2, 5] = -0.5
        S[3, 3], S[3, 5] = 1.0, -1.0
        self.S = S
        self.MinvC = self.Minv @ self.C
        self.MinvST = self.Minv @ S.T

    # --- model terms -----------------------------------------------------------------------------
    def phi_terms(self, q, qd):
        dx, dz = q[:, 2] - q[:, 4], q[:, 3] - q[:, 5]
        dxd, dzd = qd[:, 2] - qd[:, 4], qd[:, 3] - qd[:, 5]
        B = q.shape[0]
        A = np.zeros((B, 6))
        A[:, 2], A[:, 3], A[:, 4], A[:, 5] = 2 * dx, 2 * dz, -2 * dx, -2 * dz
        val = dx * dx + dz * dz - self.L**2
        vel = 2 * (dx * dxd + dz * dzd)
        gam = 2 * (dxd * dxd + dzd * dzd)
        return A, val, vel, gam

    def H(self, q):
        B = q.shape[0]
        H = np.zeros((B, 6, 4))
        r2, r3, r4 = q[:, 0:2], q[:, 2:4], q[:, 4:6]
        v = r2 - self.r1
        e = v / np.linalg.norm(v, axis=1, keepdims=True)
        H[:, 0:2, 0] = -e
        for col, rb in ((1, r3), (2, r4)):
            v = rb - r2
            e = v / np.linalg.norm(v, axis=1, keepdims=True)
            i = 2 if col == 1 else 4
            H[:, 0:2, col] = e
            H[:, i : i + 2, col] = -e
        v = r4 - r3
        e1 = v / np.linalg.norm(v, axis=1, keepdims=True)
        H[:, 2:4, 3] = (1 - self.s) * e1
        H[:, 4:6, 3] = self.s * e1
        return H

    def reference(self, t):
        st, tg, T = self.r["start"], self.r["target"], float(self.r["T"])
        s, s1, s2 = smooth(t / T)
        d = tg - st
        return st + d * s, d * s1 / T, d * s2 / T**2

    def sigma_terms(self, q, qd, t):
        (xd, zd, hd, ad), (xd1, zd1, hd1, ad1), (xd2, zd2, hd2, ad2) = self.reference(t)
        L = self.L34
        S = self.S
        val = q @ S.T - np.array([xd, zd, hd, L * np.sin(ad)])
        vel = qd @ S.T - np.array([xd1, zd1, hd1, L * np.cos(ad) * ad1])
        gam = -np.array([xd2, zd2, hd2, L * (np.cos(ad) * ad2 - np.sin(ad) * ad1 * ad1)])
        return val, vel, gam

    # --- controller: LagrangeCTC via the Schur complement -----------------------------------------
    def ctc_u(self, q, qd, t):
        A, pv, pvel, pgam = self.phi_terms(q, qd)
        sv, svel, sgam = self.sigma_terms(q, qd, t)
        H = self.H(q)
        b_phi = -pgam - 2 * ALPHA * pvel - BETA**2 * pv
        b_sig = -sgam - K_ALPHA * svel - K_BETA * sv
        MinvAt = A @ self.Minv  # (B, 6) = (M^-1 A^T)^T (M symmetric)
        MinvH = np.einsum("ij,bjk->bik", self.Minv, H)
        r1 = -A @ self.MinvC - b_phi
        r2 = -(self.S @ self.MinvC)[None, :] - b_sig
        P = np.sum(A * MinvAt, axis=1)  # (B,)
        AMH = np.einsum("bj,bjk->bk", A, MinvH)
        Pinv_AMH = AMH / P[:, None]
        Pinv_r1 = r1 / P
        NH = MinvH - MinvAt[:, :, None] * Pinv_AMH[:, None, :]
        G = np.einsum("ij,bjk->bik", self.S, NH)
        rhs = (MinvAt @ self.S.T) * Pinv_r1[:, None] - r2
        return np.linalg.solve(G, rhs[:, :, None])[:, :, 0]

    # --- plant: RK4 on (3.28) through the Schur complement -------------------------------------
    def accel(self, q, qd, u):
        A, pv, pvel, pgam = self.phi_terms(q, qd)
        b = -pgam - 2 * ALPHA * pvel - BETA**2 * pv
        f = np.einsum("bik,bk->bi", self.H(q), u) - self.C
        Minv_f = f @ self.Minv
        MinvAt = A @ self.Minv
        lam = (np.sum(A * Minv_f, axis=1) - b) / np.sum(A * MinvAt, axis=1)
        return Minv_f - MinvAt * lam[:, None]

    def step(self, q, qd, t, dt=DT):
        u = self.ctc_u(q, qd, t)
        k1v = self.accel(q, qd, u)
        k1q = qd
        k2q = qd + 0.5 * dt * k1v
        k2v = self.accel(q + 0.5 * dt * k1q, k2q, u)
        k3q = qd + 0.5 * dt * k2v
        k3v = self.accel(q + 0.5 * dt * k2q, k3q, u)
        k4q = qd + dt * k3v
        k4v = self.accel(q + dt * k3q, k4q, u)
        qn = q + dt / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
        qdn = qd + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        return qn, qdn

    def rollout(self, q0, qd0, N, dt=DT):
        q, qd = np.array(q0), np.array(qd0)
        for k in range(N):
            q, qd = self.step(q, qd, k * dt, dt)
        return q, qd
