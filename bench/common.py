"""The crane workload shared by the three implementations: parameters, batch of initial states,
and the closed-form reference (smoothstep9) with its time derivatives."""

from __future__ import annotations

import numpy as np

import jaxctc
import jaxctc.models
from jaxctc._simulate import DEFAULT_ALPHA, DEFAULT_BETA

DT = 1e-3
K_ALPHA, K_BETA = 20.0, 100.0  # LagrangeCTC defaults
ALPHA, BETA = DEFAULT_ALPHA, DEFAULT_BETA


def crane():
    return jaxctc.models.get("crane")


def crane_numbers(ex):
    """Plain floats/arrays of the crane's parameters (the same values for all three)."""
    p = {k: np.asarray(v, dtype=np.float64) for k, v in ex.model.params.items()}
    r = {k: np.asarray(v, dtype=np.float64) for k, v in ex.servo.params.items()}
    M = np.asarray(ex.model.M(ex.q0), dtype=np.float64)
    return p, r, M


def batch_states(ex, B):
    """B consistent initial states: the connector P2 displaced sideways by up to +-8 mm (phi only
    involves the payload bar, so every state stays consistent); at rest."""
    q0 = np.tile(np.asarray(ex.q0, np.float64), (B, 1))
    q0[:, 0] += 1e-3 * ((np.arange(B) % 17) - 8.0)
    return q0, np.zeros_like(q0)


def smooth(x):
    """smoothstep9 and its first two derivatives in x (clamped to [0, 1])."""
    x = np.clip(x, 0.0, 1.0)
    s = x**5 * (126.0 + x * (-420.0 + x * (540.0 + x * (-315.0 + 70.0 * x))))
    s1 = 630.0 * x**4 * (1 - x) ** 4
    s2 = 2520.0 * x**3 * (1 - x) ** 3 * (1 - 2 * x)
    return s, s1, s2
