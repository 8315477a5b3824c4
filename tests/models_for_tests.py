"""Small hand-written models for the foundation tests (independent of jaxctc.natural), and a
probe of JAX's loop transformations."""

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


def smoothstep13_coefficients():
    """Monomial coefficients c_0..c_13 of the degree-13 rest-to-rest polynomial s(tau): s(0) = 0,
    s(1) = 1, derivatives 1..6 zero at both ends (C^6), the exact integers of the generalised
    smoothstep c_{7+k} = (-1)^k C(6 + k, k) C(13, 6 - k), k = 0..6."""
    import math

    import numpy as np

    c = np.zeros(14)
    for k in range(7):
        c[7 + k] = (-1) ** k * math.comb(6 + k, k) * math.comb(13, 6 - k)
    return c


def mass_chain(masses=(1.0, 2.0, 1.5), springs=(40.0, 60.0), amplitude=1.0, t0=1.0, T=3.0):
    """Three masses on a line joined by springs k1 (1-2), k2 (2-3), force u on the LAST mass;
    task: the FIRST mass follows y(t) = amplitude s((t - t0) / T) (degree-13 rest-to-rest on
    [t0, t0 + T]), written in MONOMIAL form sum_k a_k t^k (large, cancelling coefficients).

    Unconstrained (m = 0), linear, flat: relative degree 6.  Exact input by hand from the chain
    equations m1 x1'' = k1 (x2 - x1), m2 x2'' = -k1 (x2 - x1) + k2 (x3 - x2), m3 x3'' = -k2 (x3 - x2) + u:

        x2 = y + m1 y'' / k1,   x3 = x2 + (m1 y'' + m2 x2'') / k2,   u = m1 y'' + m2 x2'' + m3 x3'',

    evaluated with numpy polynomials in tau = (t - t0) / T (no autodiff, no monomial round-off).

    Returns:
        (model, servo, exact) with exact(t) -> dict(q=(3,), qd=(3,), u=(1,)) (numpy).
    """
    import numpy as np
    from numpy.polynomial import Polynomial

    m1, m2, m3 = masses
    k1, k2 = springs
    c = smoothstep13_coefficients()
    y_tau = amplitude * Polynomial(c)
    a = np.asarray(y_tau(Polynomial([-t0 / T, 1.0 / T])).coef, dtype=float)  # powers of t
    K = jnp.array([[k1, -k1, 0.0], [-k1, k1 + k2, -k2], [0.0, -k2, k2]])
    model = jaxctc.Model(
        mass=jnp.diag(jnp.array([m1, m2, m3])),
        forces=lambda q, qd, t, p: K @ q,
        inputs=jnp.array([[0.0], [0.0], [1.0]]),
    )

    def sigma(q, t, p):
        terms = [p["a"][k] * t**k for k in range(p["a"].shape[0])]
        return jnp.stack([q[0] - sum(terms[1:], terms[0])])

    servo = jaxctc.ServoConstraint(sigma, {"a": jnp.asarray(a)})

    def d(P, k):  # k-th time derivative of a polynomial in tau
        return P.deriv(k) / T**k if k else P

    x1 = y_tau
    x2 = x1 + (m1 / k1) * d(x1, 2)
    x3 = x2 + (m1 * d(x1, 2) + m2 * d(x2, 2)) / k2
    u = m1 * d(x1, 2) + m2 * d(x2, 2) + m3 * d(x3, 2)

    def exact(t):
        tau = (np.asarray(t, dtype=float) - t0) / T
        q = np.stack([x1(tau), x2(tau), x3(tau)], axis=-1)
        qd = np.stack([d(x, 1)(tau) for x in (x1, x2, x3)], axis=-1)
        return dict(q=q, qd=qd, u=np.asarray(u(tau))[..., None])

    return model, servo, exact


def record_transformed_bodies(monkeypatch, module, name: str, min_eqns: int = 20) -> list:
    """Patch JAX's jaxpr transformation `module.name` (batching.batch_jaxpr, ad.jvp_jaxpr) to
    record the id of every jaxpr of at least `min_eqns` equations it transforms (loop bodies;
    small shared helpers may recur); returns the list it appends to."""
    seen, transform = [], getattr(module, name)

    def recording(closed_jaxpr, *args, **kwargs):
        if len(closed_jaxpr.jaxpr.eqns) >= min_eqns:
            seen.append(id(closed_jaxpr))
        return transform(closed_jaxpr, *args, **kwargs)

    monkeypatch.setattr(module, name, recording)
    return seen
