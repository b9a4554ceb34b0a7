"""Scenario builder, impact energetics and self-gravity (issue 4)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph.impact import config, scenario

from jaxsph.impact import model as impact_model
from jaxsph.post import energetics
from jaxsph import gravity
from jaxsph import lattice
from jaxsph.materials.library import MaterialSet, material

BASALT = MaterialSet((material("basalt"),))
MESH_RMS_MAX = 0.02


def test_seed_preset_energetics():
    # the seed's case: Q/Q*_D = 9.837 (reference-data.md section 0); 1 % as the issue asks
    p = impact_model.plan(config.validate(config.preset("seed-1km")), "")
    e = p.energetics
    assert e["Q_over_QstarD"] == pytest.approx(9.837, rel=0.01)
    assert e["Q"] == pytest.approx(5065.3, rel=1e-3)
    assert e["QstarD"] == pytest.approx(514.9, rel=1e-3)
    # t_max default: OpenSPH's 3600 s x R/50 km = 36 s for R = 500 m
    assert p.t_end == pytest.approx(36.0)


@pytest.mark.parametrize("ratio, radius", [(1.0, 425.0), (0.02, 115.0), (50.0, 1566.0)])
def test_qstar_law_matches_opensph_unit_test(ratio, radius):
    # OpenSPH core/physics/test/Functions.cpp: R_t = 5 km, 5 km/s, rho 2700; impactor radii for
    # Q/Q*_D = 1 / 0.02 / 50 tabulated with relative tolerance 0.1 (reference-data.md section 1)
    law = energetics.qstar_law("basalt", 5000.0)
    qs = law(5000.0, 2700.0)
    m_t = 2700.0 * 4 / 3 * math.pi * 5000.0**3
    m_p = 2 * ratio * qs * m_t / 5000.0**2
    r_p = (m_p / (2700.0 * 4 / 3 * math.pi)) ** (1 / 3)
    assert r_p == pytest.approx(radius, rel=0.1)


def test_scaling_laws():
    assert float(energetics.largest_remnant_ls2012(1.0)) == pytest.approx(0.5)
    assert float(energetics.largest_remnant_ls2012(1.8)) == pytest.approx(0.1)  # both branches meet there
    assert float(energetics.largest_remnant_ls2012(1.8 * 4)) == pytest.approx(0.1 / 8)
    assert float(energetics.largest_remnant_ba99(1.0)) == pytest.approx(0.5)
    assert float(energetics.largest_remnant_ba99(3.0)) == pytest.approx(-0.2)


def test_hcp_lattice_neighbours_and_count():
    p = lattice.hcp_box(3.0, 1.0)
    c = p[np.argmin(np.linalg.norm(p - [0.3, 0.2, 0.1], axis=1))]
    d = np.sort(np.linalg.norm(p - c, axis=1))[1:14]
    np.testing.assert_allclose(d[:12], 1.0, atol=1e-12)  # 12 nearest neighbours at a
    assert d[12] == pytest.approx(math.sqrt(2.0))
    for kind in ("hcp", "cubic"):
        a = lattice.spacing_for_count(4 / 3 * math.pi, 5000, kind)
        n = len(lattice.fill_ellipsoid(1.0, a, kind))
        assert abs(n / 5000 - 1) < 0.05, (kind, n)  # surface effects ~ 3 a / R


def test_build_mass_frame_and_geometry():
    bodies = [scenario.Body("target", "basalt", radius=500.0, particles=1500),
              scenario.Body("projectile", "basalt", radius=60.0, particles=30)]
    imp = scenario.Impact("target", "projectile", 5000.0, 30.0, clearance=50.0)
    s = scenario.build(bodies, BASALT, jax.random.key(0), impact=imp)
    m = np.asarray(s.state.m)
    x, v = np.asarray(s.state.x), np.asarray(s.state.v)
    m_exact = 2700.0 * 4 / 3 * math.pi * (500.0**3 + 60.0**3)
    assert m.sum() == pytest.approx(m_exact, rel=1e-12)
    np.testing.assert_allclose((m[:, None] * x).sum(0) / m.sum(), 0.0, atol=1e-9)
    np.testing.assert_allclose((m[:, None] * v).sum(0) / m.sum(), 0.0, atol=1e-9)
    # geometry: moving the projectile back by the clearance puts the centres R_t + R_p apart
    # with the line of centres at the impact angle to the velocity
    t_pos, p_pos = np.asarray(s.bodies[0].position), np.asarray(s.bodies[1].position)
    rel = p_pos - t_pos - np.array([50.0, 0.0, 0.0])
    assert np.linalg.norm(rel) == pytest.approx(560.0)
    assert math.degrees(math.atan2(rel[1], rel[0])) == pytest.approx(30.0)
    vt = v[s.body == 0].mean(0)
    vp = v[s.body == 1].mean(0)
    np.testing.assert_allclose(vp - vt, [-5000.0, 0.0, 0.0], atol=1e-9)
    # flaws dealt per body
    assert np.all(np.asarray(s.state.n_flaws) >= 1)


def test_spin_and_jitter():
    w = (0.0, 0.0, 1e-3)
    b = [scenario.Body("t", "basalt", radius=100.0, particles=500, spin=w, jitter=0.2)]
    s = scenario.build(b, BASALT, jax.random.key(1))
    x, v = np.asarray(s.state.x), np.asarray(s.state.v)
    np.testing.assert_allclose(v, np.cross(np.asarray(w), x), atol=1e-12)
    s2 = scenario.build(b, BASALT, jax.random.key(1))
    np.testing.assert_array_equal(np.asarray(s2.state.x), x)  # same key, same particles
    s3 = scenario.build(b, BASALT, jax.random.key(2))
    assert not np.array_equal(np.asarray(s3.state.x), x)


@pytest.mark.parametrize("kw, match", [
    (dict(angle=90.0), "angle"), (dict(angle=-1.0), "angle"), (dict(speed=0.0), "speed")])
def test_bad_impact(kw, match):
    bodies = [scenario.Body("target", "basalt", radius=500.0, particles=100),
              scenario.Body("projectile", "basalt", radius=50.0, particles=10)]
    args = dict(target="target", projectile="projectile", speed=5000.0, angle=45.0) | kw
    with pytest.raises(ValueError, match=match):
        scenario.build(bodies, BASALT, jax.random.key(0), impact=scenario.Impact(**args))


def test_overlapping_bodies_and_bad_radius():
    bodies = [scenario.Body("a", "basalt", radius=100.0, particles=50),
              scenario.Body("b", "basalt", radius=100.0, particles=50, position=(150.0, 0.0, 0.0))]
    with pytest.raises(ValueError, match="overlap"):
        scenario.build(bodies, BASALT, jax.random.key(0))
    with pytest.raises(ValueError, match="positive"):
        scenario.build([scenario.Body("a", "basalt", radius=-1.0, particles=5)], BASALT, jax.random.key(0))


# -- gravity ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sphere():
    s = scenario.build([scenario.Body("t", "basalt", radius=500.0, particles=4000)], BASALT, jax.random.key(0))
    return s


def test_uniform_sphere_potential_energy(sphere):
    st = sphere.state
    W = float(gravity.potential_energy(gravity.DirectGravity(), st.x, st.m, st.h, st.active))
    W0 = gravity.uniform_sphere_energy(float(np.sum(st.m)), 500.0)
    # discretisation: the lattice sphere's surface sits within about half a spacing of R, and
    # W ~ 1/R, so |W/W0 - 1| <~ a/(2R) (= 0.045 here); the softening (eps = h) adds O((h/R)^2)
    a = sphere.spacing["t"]
    assert abs(W / W0 - 1) < a / (2 * 500.0), W / W0 - 1


def test_direct_gravity_momentum_tiles_and_far_field(sphere):
    st = sphere.state
    g = gravity.DirectGravity(tile=1024)
    a = np.asarray(g.acceleration(st.x, st.m, st.h, st.active))
    m = np.asarray(st.m)
    # pairwise symmetric softening: total force vanishes to round-off
    assert np.abs((m[:, None] * a).sum(0)).max() < 1e-12 * m.sum() * np.abs(a).max()
    a2 = np.asarray(gravity.DirectGravity(tile=300).acceleration(st.x, st.m, st.h, st.active))
    np.testing.assert_allclose(a2, a, rtol=1e-11, atol=1e-14 * np.abs(a).max())
    # outside a uniform sphere the field is that of a point mass (shell theorem), to the
    # lattice's discretisation (surface within a/2: ~ 3 a / (2R) relative at most)
    probe = jnp.concatenate([st.x, jnp.array([[2000.0, 0.0, 0.0]])])
    mm = jnp.concatenate([st.m, jnp.zeros(1)])
    hh = jnp.concatenate([st.h, jnp.full(1, float(st.h[0]))])
    aa = g.acceleration(probe, mm, hh, jnp.ones(st.n + 1, bool))
    expect = -gravity.G_SI * float(m.sum()) / 2000.0**2
    assert float(aa[-1, 0]) == pytest.approx(expect, rel=1e-3)
    # gravity attracts inward everywhere in the sphere
    r = np.asarray(st.x)
    assert np.all(np.sum(a * r, axis=1)[np.linalg.norm(r, axis=1) > 100.0] < 0)


def test_mesh_gravity_against_direct(sphere):
    # particle-mesh against the softened direct sum: the two differ by the mesh's
    # cloud-in-cell assignment and by their softening (about a cell, 17 m, against h = 73 m).
    # Measured RMS 0.99 % at 4 000 particles and 64 cells (0.26 % at 20 000; finer meshes are
    # not better, they resolve the lattice's graininess that the direct sum softens away);
    # the bound is that with a factor 2 for lattice placement.
    st = sphere.state
    a_d = np.asarray(gravity.DirectGravity().acceleration(st.x, st.m, st.h, st.active))
    a_m, phi_m = gravity.MeshGravity(cells=64).field(st.x, st.m, st.h, st.active)
    err = np.linalg.norm(np.asarray(a_m) - a_d, axis=1)
    rms = np.sqrt(np.mean(np.sum(a_d**2, axis=1)))
    assert np.sqrt(np.mean(err**2)) / rms < MESH_RMS_MAX
    m = np.asarray(st.m)
    # cloud-in-cell both ways with a central-difference gradient: no net self-force
    assert np.abs((m[:, None] * np.asarray(a_m)).sum(0)).max() < 1e-12 * m.sum() * rms
    W = 0.5 * float(np.sum(m * np.asarray(phi_m)))
    W0 = gravity.uniform_sphere_energy(float(m.sum()), 500.0)
    assert abs(W / W0 - 1) < 0.02
