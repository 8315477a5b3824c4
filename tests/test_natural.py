"""Tests of the planar natural-coordinate builder `jaxctc.natural`.

Each expected value comes from an independent derivation (stated in the test): rigid-body kinetic
energy in terms of centre-of-mass velocity and angular velocity, the power of a cable tension,
of a force, of a couple, and the minimal-coordinate pendulum equation.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxctc
from jaxctc.natural import Mechanism, bar_mass_block

RNG = np.random.default_rng(1234)


def perp(v):
    return np.array([-v[1], v[0]])


def two_point_bar(m, L, c, J, fixed_first=False):
    mech = Mechanism(g=9.81)
    mech.point("A", fixed=(0.3, -0.2) if fixed_first else None)
    mech.point("B")
    mech.bar("A", "B", mass=m, length=L, com=c, inertia=J, name="bar")
    return mech


@pytest.mark.parametrize("trial", range(5))
def test_bar_kinetic_energy(trial):
    """1/2 q'^T M q' = 1/2 m |v_c|^2 + 1/2 J w^2 for velocities satisfying the bar constraint
    (rigid-body kinetic energy, v_c = v1 + c L w e_perp, v2 = v1 + L w e_perp)."""
    m, L, c, J = RNG.uniform(0.5, 3.0), RNG.uniform(0.2, 1.5), RNG.uniform(-0.2, 1.2), RNG.uniform(0.0, 0.5)
    model = two_point_bar(m, L, c, J).build()
    th, w = RNG.uniform(-np.pi, np.pi), RNG.normal()
    r1, v1 = RNG.normal(size=2), RNG.normal(size=2)
    e = np.array([np.cos(th), np.sin(th)])
    r2, v2 = r1 + L * e, v1 + L * w * perp(e)
    q, qd = jnp.asarray(np.r_[r1, r2]), jnp.asarray(np.r_[v1, v2])
    assert abs(float(model.phi(q, 0.0)[0])) < 1e-12
    T_model = 0.5 * qd @ model.M(q) @ qd
    vc = v1 + c * L * w * perp(e)
    T_rigid = 0.5 * m * vc @ vc + 0.5 * J * w**2
    np.testing.assert_allclose(T_model, T_rigid, rtol=1e-12)


def test_bar_with_fixed_end_energy_and_default_inertia():
    """Fixed first end: only r2 is a coordinate; T = 1/2 (m c^2 L^2 + J) w^2 (rotation about the
    fixed point, parallel-axis theorem) with the default J = m L^2/12."""
    m, L = 2.0, 0.8
    mech = two_point_bar(m, L, 0.5, None, fixed_first=True)
    model = mech.build()
    assert model.dims(jnp.zeros(2)).n == 2
    np.testing.assert_allclose(model.params["J_bar"], m * L**2 / 12)
    th, w = 0.7, 1.3
    e = np.array([np.cos(th), np.sin(th)])
    q = jnp.asarray(np.array([0.3, -0.2]) + L * e)
    qd = jnp.asarray(L * w * perp(e))
    T_model = 0.5 * qd @ model.M(q) @ qd
    np.testing.assert_allclose(T_model, 0.5 * (m * L**2 / 4 + m * L**2 / 12) * w**2, rtol=1e-12)
    np.testing.assert_allclose(model.phi(q, 0.0), [0.0], atol=1e-12)


def test_bar_mass_block_formula():
    """B = m [[(1-c)^2, c(1-c)], [c(1-c), c^2]] + J/L^2 [[1, -1], [-1, 1]] (written out)."""
    m, L, c, J = 3.0, 0.5, 0.3, 0.1
    B = np.asarray(bar_mass_block(m, L, c, J))
    k = J / L**2
    np.testing.assert_allclose(B, [[m * 0.49 + k, m * 0.21 - k], [m * 0.21 - k, m * 0.09 + k]], rtol=1e-14)


def cable_mech():
    mech = Mechanism()
    mech.point("O", fixed=(0.1, 0.4))
    mech.point("A")
    mech.point("B")
    mech.point_mass("A", 1.0)
    mech.point_mass("B", 2.0)
    mech.cable("A", "B", name="AB")
    mech.cable("O", "A", name="OA")
    return mech


@pytest.mark.parametrize("trial", range(4))
def test_cable_column_does_the_work_of_the_tension(trial):
    """(H u) . q' = -u l' with l' = (r2 - r1).(v2 - v1)/l (power of a tension pulling together)."""
    model = cable_mech().build()
    q, qd = jnp.asarray(RNG.normal(size=4)), jnp.asarray(RNG.normal(size=4))
    H = model.H(q)
    for col, (p1, v1, p2, v2) in enumerate(
        [(q[0:2], qd[0:2], q[2:4], qd[2:4]), (jnp.array([0.1, 0.4]), jnp.zeros(2), q[0:2], qd[0:2])]
    ):
        d = np.asarray(p2 - p1)
        ldot = d @ np.asarray(v2 - v1) / np.linalg.norm(d)
        u = RNG.uniform(0.1, 5.0)
        np.testing.assert_allclose(float(u * H[:, col] @ qd), -u * ldot, rtol=1e-12)
    assert model.names["u"] == ("AB", "OA")


def test_thruster_global_and_bar_frame_power():
    """(H u) . q' = u d . v_p with v_p = (1-s) v1 + s v2 the velocity of the point of application
    and d the global direction, or d = a e1 + b e2 in the bar frame (e1 along the bar)."""
    mech = Mechanism()
    mech.point("A")
    mech.point("B")
    mech.bar("A", "B", mass=1.0, length=1.0, name="bar")
    mech.thruster("bar", (0.0, 2.0), frame="global", at=0.25, name="Fg")
    mech.thruster("bar", (3.0, 4.0), frame="bar", name="Fb")
    mech.force("A", (1.0, 1.0), name="FA")
    model = mech.build()
    q, qd = jnp.asarray(RNG.normal(size=4)), jnp.asarray(RNG.normal(size=4))
    H = np.asarray(model.H(q))
    r1, r2, v1, v2 = (np.asarray(x) for x in (q[0:2], q[2:4], qd[0:2], qd[2:4]))
    e1 = (r2 - r1) / np.linalg.norm(r2 - r1)
    np.testing.assert_allclose(H[:, 0] @ qd, np.array([0.0, 1.0]) @ (0.75 * v1 + 0.25 * v2), rtol=1e-12)
    d_bar = 0.6 * e1 + 0.8 * perp(e1)
    np.testing.assert_allclose(H[:, 1] @ qd, d_bar @ (0.5 * v1 + 0.5 * v2), rtol=1e-12)
    np.testing.assert_allclose(H[:, 2] @ qd, np.array([1.0, 1.0]) / np.sqrt(2) @ v1, rtol=1e-12)
    pt, dr = mech.drawing().force_geometry("Fb", q, model.params)
    np.testing.assert_allclose(pt, 0.5 * (r1 + r2))
    np.testing.assert_allclose(dr, d_bar, rtol=1e-12)


def test_torque_column_power_of_a_couple():
    """(H tau) . q' = tau (w_body - w_reaction), w = cross(d, d')/|d|^2 for a bar direction d."""
    mech = Mechanism()
    mech.point("O", fixed=(0.0, 0.0))
    mech.point("E")
    mech.point("T")
    mech.bar("O", "E", 1.0, 0.5, name="l1")
    mech.bar("E", "T", 1.0, 0.4, name="l2")
    mech.torque("l1", name="t1")
    mech.torque("l2", reaction="l1", name="t2")
    model = mech.build()
    q, qd = jnp.asarray(RNG.normal(size=4)), jnp.asarray(RNG.normal(size=4))
    H = np.asarray(model.H(q))

    def omega(d, dd):
        return (d[0] * dd[1] - d[1] * dd[0]) / (d @ d)

    qn, qdn = np.asarray(q), np.asarray(qd)
    w1 = omega(qn[0:2], qdn[0:2])
    w2 = omega(qn[2:4] - qn[0:2], qdn[2:4] - qdn[0:2])
    np.testing.assert_allclose(H[:, 0] @ qdn, w1, rtol=1e-12)
    np.testing.assert_allclose(H[:, 1] @ qdn, w2 - w1, rtol=1e-12)


def test_gravity_springs_dampers_in_C():
    """C = dV/dq + dR/dq': point mass C_z = +m g; bar C_z = m g (1-c), m g c at its ends;
    spring and damper: C . q' = k (l - l0) l' + c l'^2 (their power)."""
    g = 9.7
    mech = Mechanism(g=g)
    mech.point("A")
    mech.point("B")
    mech.point_mass("A", 2.0)
    mech.bar("A", "B", mass=3.0, length=1.0, com=0.25, name="bar")
    model = mech.build()
    q = jnp.asarray(RNG.normal(size=4))
    np.testing.assert_allclose(model.C(q, q * 0, 0.0), [0, 2.0 * g + 3.0 * g * 0.75, 0, 3.0 * g * 0.25], rtol=1e-14)

    mech = Mechanism(g=0.0)
    mech.point("A")
    mech.point("B")
    mech.point_mass("A", 1.0)
    mech.point_mass("B", 1.0)
    mech.spring("A", "B", k=50.0, rest_length=0.3, name="s")
    mech.damper("A", "B", c=2.0, name="d")
    model = mech.build()
    q, qd = np.asarray(RNG.normal(size=4)), np.asarray(RNG.normal(size=4))
    dv = q[2:4] - q[0:2]
    l = np.linalg.norm(dv)
    ld = dv @ (qd[2:4] - qd[0:2]) / l
    np.testing.assert_allclose(model.C(jnp.asarray(q), jnp.asarray(qd), 0.0) @ qd, 50.0 * (l - 0.3) * ld + 2.0 * ld**2, rtol=1e-12)


def test_slider_and_distance_constraints():
    """slider: e_n . (r - origin), e_n the axis turned by +90 deg; distance: |r2-r1|^2 - L^2."""
    mech = Mechanism()
    mech.point("A")
    mech.point("B")
    mech.point_mass("A", 1.0)
    mech.point_mass("B", 1.0)
    mech.slider("A", axis=(1.0, 1.0), origin=(0.0, 1.0), name="s")
    mech.distance("A", "B", 2.0, name="link")
    model = mech.build()
    q = jnp.asarray([1.0, 3.0, 2.0, 2.0])
    np.testing.assert_allclose(model.phi(q, 0.0), [(-1.0 * 1.0 + 1.0 * 2.0) / np.sqrt(2), 2.0 - 4.0], rtol=1e-14)
    assert model.names["phi"] == ("s", "link")


def test_pendulum_matches_minimal_coordinates():
    """Point mass on a massless bar from a fixed pivot: theta'' = -(g/L) cos(theta) (theta from +x
    towards +z), from the minimal-coordinate Lagrangian m L^2 theta'' = -m g L cos(theta)."""
    g, L = 9.81, 0.7
    mech = Mechanism(g=g)
    mech.point("O", fixed=(0.0, 0.0))
    mech.point("P")
    mech.point_mass("P", 1.5)
    mech.bar("O", "P", mass=0.0, length=L, name="rod")
    model = mech.build()
    th, w = -0.4, 0.9
    e = np.array([np.cos(th), np.sin(th)])
    q, qd = jnp.asarray(L * e), jnp.asarray(L * w * perp(e))
    qdd, lam = jaxctc.forward_dynamics(model, q, qd, 0.0, jnp.zeros(0))
    thdd = (q[0] * qdd[1] - q[1] * qdd[0]) / L**2
    np.testing.assert_allclose(thdd, -g / L * np.cos(th), rtol=1e-10)


def test_params_override_and_drawing():
    mech = cable_mech()
    model = mech.build(params={"m_A": 4.0})
    np.testing.assert_allclose(model.M(jnp.zeros(4))[0, 0], 4.0)
    d = mech.drawing()
    assert [p.name for p in d.points] == ["O", "A", "B"]
    assert d.points[0].fixed and d.points[1].index == 0 and d.points[2].index == 2
    assert [c.name for c in d.cables] == ["AB", "OA"] and d.cables[1].input_index == 1
    pos = d.positions(jnp.arange(4.0), model.params)
    np.testing.assert_allclose(pos["O"], [0.1, 0.4])
    np.testing.assert_allclose(pos["B"], [2.0, 3.0])
    assert model.constant_mass
    assert mech.coordinate_names == ("x_A", "z_A", "x_B", "z_B")
    with pytest.raises(ValueError, match="unknown parameter 'm_Z'"):
        mech.build(params={"m_Z": 1.0})


def test_params_are_differentiable_and_vmappable():
    """d(M)/d(m_A) = I2 block at A; vmap over point masses."""
    mech = cable_mech()
    model = mech.build()
    q = jnp.zeros(4)

    def m00(mA):
        return model.replace(params={**model.params, "m_A": mA}).M(q)[0, 0]

    np.testing.assert_allclose(jax.grad(m00)(2.0), 1.0)
    np.testing.assert_allclose(jax.vmap(m00)(jnp.array([1.0, 2.0, 3.0])), [1.0, 2.0, 3.0])


def test_centre_of_mass_and_damper_keys():
    """A bar's centre-of-mass fraction is params["com_<bar>"] (also the default application point
    of a thruster on it), a damper's coefficient params["c_<damper>"]; M follows com_ overrides."""
    mech = Mechanism(g=0.0)
    mech.point("A")
    mech.point("B")
    mech.bar("A", "B", mass=2.0, length=0.5, com=0.3, inertia=0.1, name="bar")
    mech.damper("A", "B", c=1.5, name="d")
    mech.thruster("bar", name="F")
    p = mech.params
    assert "c_bar" not in p and float(p["com_bar"]) == 0.3 and float(p["s_F"]) == 0.3 and float(p["c_d"]) == 1.5
    model = mech.build(params={"com_bar": 0.6})
    B = np.asarray(bar_mass_block(2.0, 0.5, 0.6, 0.1))
    np.testing.assert_allclose(model.M(jnp.zeros(4)), np.kron(B, np.eye(2)), rtol=1e-14)
    with pytest.raises(ValueError, match="Drawing: unknown point 'Z'; known points: \\['A', 'B'\\]"):
        mech.drawing().position("Z", jnp.zeros(4), p)


def test_builder_errors_are_clear():
    mech = Mechanism()
    mech.point("A", fixed=(0.0, 0.0))
    mech.point("B")
    with pytest.raises(ValueError, match="unknown point 'C'"):
        mech.bar("A", "C", 1.0, 1.0)
    with pytest.raises(ValueError, match="unknown point 'Q'"):
        mech.cable("Q", "B")
    with pytest.raises(ValueError, match="bar 'AB' must have positive length, got length 0"):
        mech.bar("A", "B", 1.0, 0.0, name="AB")
    with pytest.raises(ValueError, match="distance 'AB' must have positive length, got length -1"):
        mech.distance("A", "B", -1.0, name="AB")
    with pytest.raises(ValueError, match="direction of 'F' must be non-zero"):
        mech.thruster("B", (0.0, 0.0), name="F")
    with pytest.raises(ValueError, match="point 'A' is fixed"):
        mech.point_mass("A", 1.0)
    with pytest.raises(ValueError, match="duplicate name 'B'"):
        mech.point("B")
    mech.bar("A", "B", 1.0, 1.0, name="AB")
    with pytest.raises(ValueError, match="duplicate name 'AB'"):
        mech.cable("A", "B", name="AB")
    with pytest.raises(ValueError, match="same point 'B'"):
        mech.bar("B", "B", 1.0, 1.0)
    with pytest.raises(ValueError, match="unknown point or bar 'X'"):
        mech.thruster("X")
    with pytest.raises(ValueError, match="unknown bar 'nope'"):
        mech.torque("nope")
    mech.point("C")
    with pytest.raises(ValueError, match=r"free point\(s\) \['C'\] carry no mass"):
        mech.build()
    with pytest.raises(ValueError, match="no free points"):
        Mechanism().build()
