"""Small hand-written models for the foundation tests (independent of jaxctc.natural)."""

import jax.numpy as jnp

import jaxctc

G = 9.81


def pendulum(m=2.0, L=1.0):
    """Point mass on a massless rod from the origin, natural coordinates q = [x, z] (m = 1)."""
    return jaxctc.Model(
        mass=m * jnp.eye(2),
        forces=lambda q, qd, t, p: jnp.array([0.0, m * G]),
        inputs=jnp.array([[1.0], [0.0]]),
        constraints=lambda q, t, p: jnp.array([q @ q - L**2]),
    )


def double_pendulum(params=None):
    """Two point masses on rods, q = [x1, z1, x2, z2], m = 2; callable mass, inputs, and a
    rheonomic (moving pivot) first constraint, so phi_t and the mixed terms of gamma are exercised."""
    params = params or dict(m1=1.0, m2=0.7, L1=1.0, L2=0.8, a=0.1, w=2.0, k=3.0)

    def mass(q, p):
        return jnp.diag(jnp.array([p["m1"], p["m1"], p["m2"], p["m2"]]))

    def forces(q, qd, t, p):
        # gravity (minus sign of (3.1)) and a linear damper on mass 2
        return jnp.array([0.0, p["m1"] * G, p["k"] * 0.1 * qd[2], p["m2"] * G + p["k"] * 0.1 * qd[3]])

    def inputs(q, p):
        r = q[2:] - q[:2]
        e = r / jnp.linalg.norm(r)
        return jnp.array([[1.0, -e[1]], [0.0, e[0]], [0.0, e[1]], [1.0, -e[0]]])

    def constraints(q, t, p):
        pivot = jnp.array([p["a"] * jnp.sin(p["w"] * t), 0.0])
        r1 = q[:2] - pivot
        r2 = q[2:] - q[:2]
        return jnp.array([r1 @ r1 - p["L1"] ** 2, r2 @ r2 - p["L2"] ** 2])

    return jaxctc.Model(mass, forces, inputs, constraints, params, constant_mass=True)


def free_masses():
    """Two unconstrained point masses joined by a spring (m = 0)."""
    k = 50.0
    return jaxctc.Model(
        mass=jnp.diag(jnp.array([1.0, 1.0, 2.0, 2.0])),
        forces=lambda q, qd, t, p: jnp.concatenate([k * (q[:2] - q[2:]), k * (q[2:] - q[:2])]) + jnp.array([0, G, 0, 2 * G]),
        inputs=jnp.eye(4)[:, :2],
    )
