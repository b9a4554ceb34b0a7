"""The N-body phase (issue 5): tree gravity against the direct sum, the collision search,
merging and bouncing conservation, the leapfrog's energy, a cold collapse, the handoff,
the pipeline and its bad input."""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import cli, io
from jaxsph.nbody import collisions as col, handoff
from jaxsph.impact import config
from jaxsph import gravity
from jaxsph.nbody import reaccumulation as ra
from jaxsph.nbody import spheres as sp
from jaxsph.gravity import tree

G = gravity.G_SI


def _cluster(n, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 3))
    x[: n // 10] *= 0.1       # a dense core
    x[-10:] *= 30.0           # and far outliers (ejecta)
    m = rng.uniform(0.5, 1.5, n)
    return x, m


# -- tree gravity -----------------------------------------------------------------------------

def test_tree_matches_direct_sum_with_an_error_that_falls_with_theta():
    """Barnes-Hut with quadrupoles against the exact sum at 1 500 clustered particles.

    Tolerances: a quadrupole expansion accepted at r > b_max / theta errs by
    O(theta^3) per node.  The bounds were set on the first tree (Morton buckets), which
    measured 3.1e-4 (theta = 0.3) and 2.5e-3 (0.5) here; the k-d tree measures 4.2e-4 and
    3.2e-3 (its tighter nodes are accepted nearer), inside the same bounds.  The ratio test
    (>= theta ratio^3 = 4.6) checks the order, not a tuned number."""
    x, m = _cluster(1500)
    act = np.ones(len(m), bool)
    act[7] = False
    x, m, h, act = jnp.asarray(x), jnp.asarray(m), jnp.full(len(m), 1e-4), jnp.asarray(act)
    a0, p0 = gravity.DirectGravity(G=1.0).field(x, m, h, act)
    errs = {}
    for theta in (0.3, 0.5):
        a, p = jax.jit(tree.TreeGravity(G=1.0, theta=theta).field)(x, m, h, act)
        rel = (jnp.linalg.norm(a - a0, axis=1) / jnp.linalg.norm(a0, axis=1))[act]
        errs[theta] = float(jnp.sqrt(jnp.mean(rel**2)))
        assert float(jnp.max(jnp.abs(p - p0)[act] / jnp.abs(p0)[act])) < (3e-4 if theta == 0.3 else 2e-3)
    assert errs[0.3] < 6e-4 and errs[0.5] < 4e-3, errs
    assert errs[0.5] / errs[0.3] > 4.6, errs


def test_eager_gravity_compiles_once_per_shape():
    """The N-body driver evaluates the field eagerly after its set-aside checks; a lax.map over a
    new closure compiled at every call (~1 s at 2e4 bodies, 32 times on a late segment of the seed
    case).  A second call with other values and the same shapes must not compile."""
    from jax import monitoring

    x, m = _cluster(600)
    x, m, h = jnp.asarray(x), jnp.asarray(m), jnp.full(len(m), 1e-3)
    act = jnp.ones(len(m), bool)
    compiles = []

    def listen(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(duration)

    monitoring.register_event_duration_secs_listener(listen)
    try:
        x2, act2 = x * 1.5, act.at[3].set(False)
        for g in (tree.TreeGravity(G=1.0), gravity.DirectGravity(G=1.0, tile=128)):
            g.field(x, m, h, act)[0].block_until_ready()
            compiles.clear()
            g.field(x2, m, h, act2)[0].block_until_ready()
            assert not compiles, (type(g).__name__, len(compiles))
    finally:
        monitoring.unregister_event_duration_listener(listen)


@pytest.mark.parametrize("x64", [True, False])
def test_compaction_at_a_new_body_count_compiles_nothing(x64):
    """The driver's host-side steps (the output spheres, ``compact``'s selection and padding) meet
    a new body count at every output and compaction, and every member of a sweep has its own.
    Done with eager JAX ops (boolean indexing, concatenate, ``jnp.asarray`` of a numpy array) they
    compiled a program per count, ~1.4 MiB each that XLA:CPU keeps: 68-176 programs and
    98-320 MiB per warm member of a 300-particle sweep.  Three compactions that move out 150, 151
    and 152 escapers must compile nothing after the first, move exactly those bodies and keep the
    precision's dtype."""
    from jax import monitoring

    jax.config.update("jax_enable_x64", x64)
    dtype = np.float64 if x64 else np.float32
    rng = np.random.default_rng(3)
    n = 200
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    x = dirs * rng.uniform(1e4, 2e4, n)[:, None]
    x[:50] = rng.normal(size=(50, 3)) * 100.0  # a clump that stays
    v = dirs * 10.0  # escapers recede along their own rays: none can touch another
    model = ra.NBody(gravity=gravity.DirectGravity(), rules=col.CollisionRules(), dt_max=20.0)
    compiles = []

    def listen(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(duration)

    cases = []
    for gone in (150, 151, 152):
        aside = np.zeros(n, bool)
        aside[n - gone:] = True
        s = sp.make_spheres(x, v, rng.uniform(1e9, 2e9, n), np.full(n, 1.0), aside=aside)
        cases.append((s, ra.init(model, sp.pad(s, sp.slots_for(n)))))
    monitoring.register_event_duration_secs_listener(listen)
    try:
        for k, (s, c) in enumerate(cases):
            compiles.clear()
            c2, out = ra.compact(c)
            s_out = sp.make_spheres(out.x, out.v, out.m, out.r, out.w, aside=out.aside, origin=out.origin)
            jax.block_until_ready((c2, s_out))
            if k:
                assert not compiles, (k, len(compiles))
            kept = n - (150 + k)
            assert c2.s.n == sp.slots_for(kept) and int(np.sum(np.asarray(c2.s.alive))) == kept
            assert c2.s.x.dtype == c2.acc.dtype == s_out.m.dtype == dtype and c2.s.origin.dtype == np.int32
            assert not np.asarray(c2.s.alive)[kept:].any() and (np.asarray(c2.s.origin)[kept:] == -1).all()
            assert (np.asarray(c2.s.m)[kept:] == 0).all() and (np.asarray(c2.acc)[kept:] == 0).all()
            np.testing.assert_array_equal(np.asarray(c2.s.x)[:kept], np.asarray(s.x)[:kept])
            np.testing.assert_array_equal(np.asarray(c2.acc)[:kept], np.asarray(c.acc)[:kept])
            np.testing.assert_array_equal(np.asarray(out.origin), np.arange(kept, n))
            np.testing.assert_array_equal(np.asarray(s_out.m), np.asarray(s.m)[kept:])
    finally:
        monitoring.unregister_event_duration_listener(listen)


def test_tree_buckets_are_compact_boxes_of_the_active_particles():
    """The k-d order: every particle once, padding and inactive particles never inside a bucket
    with mass-carrying ones' extent, and no bucket straddling the body.

    On a uniform ball of 5 000 points the largest bucket radius b_max is 1.9x the median (the
    first tree's Morton buckets, cut at equal counts along the curve, measured 12x on a uniform
    sphere: a bucket spanning the whole body); the bound is 3x."""
    rng = np.random.default_rng(5)
    n = 5000
    x = rng.normal(size=(n, 3))
    x *= (rng.uniform(size=n) ** (1 / 3) / np.linalg.norm(x, axis=1))[:, None]
    act = rng.uniform(size=n) > 0.1
    t = tree.build(jnp.asarray(x), jnp.ones(n), jnp.full(n, 1e-3), jnp.asarray(act))
    order = np.asarray(t.order)
    # the first n slots hold every particle once, the padding the rest (the walks write the
    # results of slots 0 .. n - 1 back to the particles)
    assert sorted(order[:n].tolist()) == list(range(n)) and np.all(order[n:] == n)
    # inactive particles sort after the active ones of their node: within a bucket too
    live = np.concatenate([act, [False]])[order].reshape(t.n_buckets, t.bucket)
    assert not np.any(~live[:, :-1] & live[:, 1:])
    leaves = np.asarray(t.bmax)[2**t.levels - 1:]
    full = live.sum(1) == t.bucket
    assert leaves[full].max() < 3.0 * np.median(leaves[full]), (leaves[full].max(), np.median(leaves[full]))


def test_tree_softening_matches_direct_for_overlapping_spheres():
    """Pairs closer than their softening are summed directly with the same law.

    The worst particle's force error is normalised by the RMS force (a per-particle relative
    error is meaningless near the box's centre, where a -> 0).  At the default theta = 0.4 it
    measures 7.2e-3 (5.8e-3 on the first tree's Morton buckets); the bound is twice that.  A
    softened pair summed with the Newtonian law instead would err by O(1) for that pair."""
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.uniform(-1, 1, (400, 3)))
    m = jnp.asarray(rng.uniform(1, 2, 400))
    h = jnp.full(400, 0.2)  # every particle overlaps many others
    act = jnp.ones(400, bool)
    a0, p0 = gravity.DirectGravity(G=1.0).field(x, m, h, act)
    g = tree.TreeGravity(G=1.0)
    assert g.theta == 0.4
    a, p = g.field(x, m, h, act)
    rms = jnp.sqrt(jnp.mean(jnp.sum(a0**2, axis=1)))
    assert float(jnp.max(jnp.linalg.norm(a - a0, axis=1)) / rms) < 1.5e-2
    assert float(jnp.max(jnp.abs(p - p0) / jnp.abs(p0))) < 2e-3


def test_contact_candidates_are_exactly_the_pairs_that_can_touch():
    rng = np.random.default_rng(1)
    n = 600
    x = rng.uniform(-100, 100, (n, 3))
    v = rng.normal(size=(n, 3)) * 2.0
    v[:50] += 15.0  # a fast co-moving jet
    r = rng.uniform(1.0, 4.0, n)
    act = np.ones(n, bool)
    act[3] = False
    dt = 1.5
    t = tree.build(jnp.asarray(x), jnp.asarray(np.where(act, 1.0, 0.0)), jnp.asarray(r), jnp.asarray(act))
    mo = tree.motion(t, jnp.asarray(v), jnp.asarray(r))
    idx, count, overflow = tree.contact_candidates(t, mo, dt, capacity=64)
    assert not bool(overflow)
    gap = (np.linalg.norm(x[:, None] - x[None], axis=-1) - np.linalg.norm(v[:, None] - v[None], axis=-1) * dt
           - r[:, None] - r[None])
    want = (gap < 0) & act[:, None] & act[None] & ~np.eye(n, dtype=bool)
    idx = np.asarray(idx)
    for i in range(n):
        got = set(idx[i, : int(count[i])].tolist())
        assert got == set(np.flatnonzero(want[i]).tolist()), i
    assert np.asarray(count).sum() > n  # the test has pairs to find
    # receivers walk in chunks (a speed setting): the lists must not depend on it
    idx64, count64, _ = tree.contact_candidates(t, mo, dt, capacity=64, chunk=64)
    assert np.array_equal(np.asarray(idx64), idx) and np.array_equal(np.asarray(count64), np.asarray(count))


# -- collisions -------------------------------------------------------------------------------

def _pairs_state():
    x = np.array([[0, 0, 0], [30, 0, 0], [1000, 0, 0], [1030, 0, 5], [0, 2000, 0], [0, 2030, 0],
                  [5000, 0, 0]], float)
    v = np.array([[1, 0, 0], [-1, 0, 0], [2, 0.1, 0], [-1, 0, 0], [0, 1, 0.2], [0, -1, 0], [0, 0, 0]], float)
    m = np.array([1e9, 2e9, 1e9, 1e9, 3e9, 1e9, 1e9])
    w = np.random.default_rng(0).normal(size=(7, 3)) * 1e-3
    return sp.make_spheres(x, v, m, np.full(7, 10.0), w)


def test_simultaneous_mergers_conserve_mass_momentum_and_angular_momentum():
    s = _pairs_state()
    model = ra.NBody(gravity=gravity.DirectGravity(), rules=col.CollisionRules(), dt_max=20.0)
    c = ra.init(model, s)
    c2 = ra.segment(model, c, 20.0, 100)
    assert int(c2.merges) == 3
    # the heavier body keeps the slot; the equal-mass pair keeps the lower index
    assert np.asarray(c2.s.alive).tolist() == [False, True, True, False, True, False, True]
    M0 = float(jnp.sum(s.m))
    assert abs(float(jnp.sum(c2.s.m)) / M0 - 1) < 1e-15
    pscale = float(jnp.sum(s.m[:, None] * jnp.abs(s.v)))
    assert float(jnp.max(jnp.abs(sp.momentum(c2.s) - sp.momentum(s)))) < 1e-14 * pscale
    L0 = sp.angular_momentum(s)
    assert float(jnp.linalg.norm(sp.angular_momentum(c2.s) - L0) / jnp.linalg.norm(L0)) < 1e-12
    # merged volume: r^3 summed
    np.testing.assert_allclose(float(c2.s.r[1]), 10.0 * 2.0 ** (1 / 3), rtol=1e-12)


def test_a_chain_of_contacts_merges_in_successive_passes():
    """Three spheres in a row closing in: one pass merges a pair, the next the third."""
    x = np.array([[0, 0, 0], [21, 0, 0], [42, 0, 0]], float)
    v = np.array([[0.5, 0, 0], [0, 0, 0], [-0.5, 0, 0]])
    s = sp.make_spheres(x, v, [1e9, 1.5e9, 1e9], [10.0, 10.0, 10.0])
    rules = col.CollisionRules(passes=4)
    cand = jnp.array([[1, 2], [0, 2], [0, 1]], jnp.int32)
    s2, out = col.drift(s, cand, 10.0, rules)
    assert int(out.merges) == 2 and int(jnp.sum(s2.alive)) == 1
    np.testing.assert_allclose(float(jnp.sum(s2.m)), 3.5e9, rtol=1e-15)
    np.testing.assert_allclose(np.asarray(sp.momentum(s2)), np.asarray(sp.momentum(s)), atol=1e-6)


def test_bounce_restitution_and_conservation():
    x = np.array([[0, 0, 0], [25, 3, 0]], float)
    v = np.array([[1.0, 0.2, 0], [-1.0, 0, 0.1]])
    s = sp.make_spheres(x, v, [2e9, 1e9], [10.0, 5.0], np.array([[0, 0, 1e-2], [1e-3, 0, 0]]))
    rules = col.CollisionRules(mode="merge_or_bounce", merge_speed=0.0, restitution_normal=0.5,
                               restitution_tangential=0.5)
    cand = jnp.array([[1], [0]], jnp.int32)
    s2, out = col.drift(s, cand, 20.0, rules)
    assert int(out.bounces) == 1 and int(out.merges) == 0
    # normal relative speed at contact reversed and halved
    t_c = None
    d0, u0 = x[1] - x[0], v[1] - v[0]
    a, b, c = u0 @ u0, d0 @ u0, d0 @ d0 - 15.0**2
    t_c = (-b - np.sqrt(b * b - a * c)) / a
    n = d0 + u0 * t_c
    n /= np.linalg.norm(n)
    u1 = np.asarray(s2.v[1] - s2.v[0])
    np.testing.assert_allclose(u1 @ n, -0.5 * (u0 @ n), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(sp.momentum(s2)), np.asarray(sp.momentum(s)), rtol=1e-13, atol=1e-3)
    L0 = np.asarray(sp.angular_momentum(s))
    np.testing.assert_allclose(np.asarray(sp.angular_momentum(s2)), L0, rtol=1e-12, atol=1e-12 * np.abs(L0).max())
    assert float(sp.kinetic_energy(s2)) < float(sp.kinetic_energy(s))
    assert float(out.dissipated) > 0


def test_restitution_outside_unit_interval_is_refused():
    with pytest.raises(ValueError, match="restitution_normal"):
        col.CollisionRules(mode="merge_or_bounce", restitution_normal=1.5)
    text = config.preset_text("seed-1km") + "\n"
    text = text.replace("restitution_tangential = 1.0", "restitution_tangential = -0.1")
    with pytest.raises(config.ConfigError, match=r"reaccumulation.restitution_tangential = -0.1"):
        config.loads(text)


def test_zero_or_negative_masses_and_radii_are_refused():
    with pytest.raises(ValueError, match="'m' must be > 0.*body 1"):
        sp.make_spheres(np.zeros((2, 3)), np.zeros((2, 3)), [1.0, 0.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="'r' must be > 0"):
        sp.make_spheres(np.zeros((2, 3)), np.zeros((2, 3)), [1.0, 1.0], [1.0, -2.0])


# -- integrator ------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["direct", "tree"])
def test_two_body_orbit_keeps_energy_over_100_orbits(kind):
    """Eccentric (e = 0.5) orbit, 200 kick-drift-kick steps per period: |dE/E| < 1e-4."""
    m1 = m2 = 1e12
    a, e = 2000.0, 0.5
    r_apo = a * (1 + e)
    M = m1 + m2
    v_apo = np.sqrt(G * M * (1 - e) / r_apo)
    x = np.array([[-r_apo / 2, 0, 0], [r_apo / 2, 0, 0]])
    v = np.array([[0, -v_apo / 2, 0], [0, v_apo / 2, 0]])
    T = 2 * np.pi * np.sqrt(a**3 / (G * M))
    grav = gravity.DirectGravity() if kind == "direct" else tree.TreeGravity()
    model = ra.NBody(gravity=grav, rules=col.CollisionRules(), dt_max=T / 200, accel_factor=1.0)
    c = ra.init(model, sp.make_spheres(x, v, [m1, m2], [5.0, 5.0]))
    e0 = ra.energy(c)
    c2 = ra.segment(model, c, 100 * T, 10**6)
    e1 = ra.energy(c2)
    E0, E1 = e0["kinetic"] + e0["potential"], e1["kinetic"] + e1["potential"]
    assert int(c2.merges) == 0 and float(c2.t) == pytest.approx(100 * T, rel=1e-12)
    assert abs(E1 / E0 - 1) < 1e-4


def _cold_cloud(n=300, Rc=1000.0, rho_c=100.0):
    """n cold basalt spheres uniformly in a ball: (spheres, total mass, radius, free-fall time)."""
    rng = np.random.default_rng(1)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    x = u * Rc * rng.uniform(size=(n, 1)) ** (1 / 3)
    M = rho_c * 4 / 3 * np.pi * Rc**3
    m = np.full(n, M / n)
    tff = np.sqrt(3 * np.pi / (32 * G * rho_c))
    return sp.make_spheres(x, np.zeros((n, 3)), m, sp.radius_from_mass(m, 2700.0)), M, Rc, tff


# slow: ~30 s on 2 cores; the default set keeps to the README's ~15 minutes
@pytest.mark.slow
def test_cold_cloud_collapses_into_one_body():
    """300 cold spheres in a uniform cloud (rho = 100 kg/m^3): after 2 free-fall times one
    body holds the mass; mass and momentum are conserved to round-off.  (The energy
    ledger of such a merger cascade is not checked: see reaccumulation's docstring.)"""
    s, M, Rc, tff = _cold_cloud()
    # the direct sum: its pair forces are equal and opposite, so momentum holds to round-off
    # (the tree's are not: about 1e-4 of M v_circ here)
    model = ra.NBody(gravity=gravity.DirectGravity(), rules=col.CollisionRules(), dt_max=tff / 100)
    res = ra.run(model, s, 2 * tff, outputs=[tff], energy_tolerance=10.0, log=lambda msg: None)
    fb = ra.final_bodies(res)
    assert fb["m"].max() / M > 0.99
    assert abs(fb["m"].sum() / M - 1) < 1e-14
    pscale = M * np.sqrt(G * M / Rc)
    assert np.abs((fb["m"][:, None] * fb["v"]).sum(0)).max() < 1e-12 * pscale


def test_elastic_bounces_keep_the_energy_of_a_collapsing_cloud():
    """With eps_n = eps_t = 1 and no merging, collisions are conservative: the energy
    error of the same collapse stays below 1e-3 (measured 8e-5) through the bounce."""
    s, M, Rc, tff = _cold_cloud()
    rules = col.CollisionRules(mode="merge_or_bounce", merge_speed=0.0, restitution_normal=1.0,
                               restitution_tangential=1.0)
    model = ra.NBody(gravity=gravity.DirectGravity(), rules=rules, dt_max=tff / 400, accel_factor=0.05)
    res = ra.run(model, s, 1.2 * tff, outputs=[tff], energy_tolerance=1e-3, log=lambda msg: None)
    assert res.history[-1]["bounces"] > 10
    assert max(abs(h["energy_error"]) for h in res.history) < 1e-3


def test_escapers_are_set_aside_and_stay_in_the_outputs():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(50, 3)) * 100.0
    v = np.zeros((50, 3))
    x[0] = [400.0, 0, 0]
    v[0] = [50.0, 0, 0]  # far above the cluster's escape speed, receding
    m = np.full(50, 1e10)
    s = sp.make_spheres(x, v, m, np.full(50, 5.0))
    model = ra.NBody(gravity=gravity.DirectGravity(), rules=col.CollisionRules(), dt_max=5.0)
    res = ra.run(model, s, 200.0, outputs=[20.0], aside_distance=300.0, log=lambda msg: None)
    fb = ra.final_bodies(res)
    k = int(np.flatnonzero(fb["origin"] == 0)[0])
    assert fb["aside"][k]
    assert fb["x"][k, 0] > 400.0 + 50.0 * 150  # it kept flying in the output
    assert abs(fb["m"].sum() / m.sum() - 1) < 1e-15
    assert all(abs(h["energy_error"]) < 1e-3 for h in res.history)


# -- handoff and pipeline ----------------------------------------------------------------------

def _write_sph(path, n=40, **over):
    rng = np.random.default_rng(0)
    arr = dict(x=rng.normal(size=(n, 3)) * 10, v=rng.normal(size=(n, 3)), m=np.full(n, 1e6),
               material_type=np.zeros(n, np.int32), sml=np.full(n, 3.0),
               DIM_root_of_damage_tensile=np.where(np.arange(n) < n // 2, 0.0, 1.0))
    arr.update(over)
    io.atomic_h5(path, lambda f: [f.create_dataset(k, data=a) for k, a in arr.items() if a is not None])
    return arr


def test_handoff_conserves_mass_and_momentum_and_checks_its_input(tmp_path):
    p = str(tmp_path / "a.h5")
    arr = _write_sph(p)
    s, info = handoff.spheres_from_arrays(arr, 2700.0)
    assert s.n == 40 and info["bodies"] == 40
    np.testing.assert_allclose(float(jnp.sum(s.m)), arr["m"].sum(), rtol=1e-15)
    np.testing.assert_allclose(np.asarray(sp.momentum(s)), 0.0, atol=1e-6 * 1e6)
    np.testing.assert_allclose(np.asarray(s.r), (3 * 1e6 / (4 * np.pi * 2700.0)) ** (1 / 3), rtol=1e-12)
    s2, info2 = handoff.spheres_from_arrays(arr, 2700.0, keep_intact=True, intact_damage=0.5)
    assert s2.n < s.n and info2["multi_particle_fragments"] >= 1
    np.testing.assert_allclose(float(jnp.sum(s2.m)), arr["m"].sum(), rtol=1e-14)
    np.testing.assert_allclose(float(jnp.sum(s2.r**3)), float(jnp.sum(s.r**3)), rtol=1e-12)  # volume kept
    bad = str(tmp_path / "b.h5")
    _write_sph(bad, v=None)
    with pytest.raises(ValueError, match=r"lacks \['v'\]"):
        handoff.from_snapshot(bad, rho0=2700.0)
    arr["m"][5] = -1.0
    with pytest.raises(ValueError, match="masses must be > 0"):
        handoff.spheres_from_arrays(arr, 2700.0)


def test_sphere_snapshot_round_trip_and_missing_fields(tmp_path):
    s = _pairs_state()
    p = sp.write_spheres(str(tmp_path / "s.h5"), s, 12.5, 3, config="x")
    s2, attrs = sp.read_spheres(p)
    assert attrs["time"] == 12.5 and attrs["kind"] == "spheres"
    for f in dataclasses.fields(s):
        np.testing.assert_array_equal(np.asarray(getattr(s2, f.name)), np.asarray(getattr(s, f.name)))
    import h5py

    with h5py.File(p, "a") as f:
        del f["radius"]
    with pytest.raises(ValueError, match=r"missing datasets \['radius'\]"):
        sp.read_spheres(p)


def test_energy_error_past_the_bound_warns_and_says_where():
    s = _pairs_state()
    s = dataclasses.replace(s, m=s.m * 1e8)  # strongly bound: a 20 s step is far too long
    model = ra.NBody(gravity=gravity.DirectGravity(), rules=col.CollisionRules(mode="merge_or_bounce",
                     merge_speed=0.0, restitution_normal=1.0), dt_max=200.0, accel_factor=50.0)
    with pytest.warns(RuntimeWarning, match=r"between t = 0 s and t = [0-9.e+]+ s \(steps \d+-\d+\)"):
        ra.run(model, s, 4000.0, outputs=[1000.0], energy_tolerance=1e-6, log=lambda msg: None)


SMALL_IMPACT = """
[run]
name = "tiny"
end_time = 0.01
output_interval = 0.005
[physics]
damage_limit = 0.0
[[bodies]]
name = "target"
material = "basalt"
radius = 500.0
particles = 250
[[bodies]]
name = "projectile"
material = "basalt"
radius = 100.0
[impact]
speed = 5000.0
angle = 30.0
[reaccumulation]
end_time = 200.0
output_times = [50.0]
"""


# slow: 94 s on 2 cores (SPH, handoff and N-body compiled twice); the default run stays under ~15 minutes, .ci/run runs it
@pytest.mark.slow
def test_impact_pipeline_end_to_end_and_rerun_from_the_handoff(tmp_path, capsys, check_xdmf):
    out = str(tmp_path / "run")
    cfgp = tmp_path / "tiny.toml"
    cfgp.write_text(SMALL_IMPACT)
    assert cli.main(["impact", str(cfgp), "--out", out, "--quiet"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert 0 < res["M_LR_over_M_tot"] <= 1 and res["bodies"] >= 1
    for f in ("tiny.handoff.h5", "tiny.nbody.0000.h5", "tiny.nbody.0001.h5", "nbody.csv", "bodies.csv",
              "outcome.json", "sfd_final.png", "velocities_final.png", "remnant_law.png"):
        assert os.path.exists(os.path.join(out, f)), f
    h, attrs = sp.read_spheres(os.path.join(out, "tiny.handoff.h5"))
    fin, fattrs = sp.read_spheres(os.path.join(out, "tiny.nbody.0001.h5"))
    assert fattrs["time"] == pytest.approx(attrs["time"] + 200.0)
    np.testing.assert_allclose(float(jnp.sum(fin.m)), float(jnp.sum(h.m)), rtol=1e-13)
    assert "M_LR_ls2012" in json.load(open(os.path.join(out, "outcome.json")))
    # one XDMF over both phases: the SPH particles, then the N-body spheres (issue 19)
    grids = check_xdmf(os.path.join(out, "tiny.xdmf"))
    n_sph = len(io.snapshots(out, "tiny"))
    assert len(grids) == n_sph + 2 and "smoothing_length" in grids[n_sph - 1][2] and "radius" in grids[n_sph][2]
    assert grids[-1][0] == pytest.approx(fattrs["time"])
    np.testing.assert_array_equal(grids[-1][2]["radius"], np.asarray(fin.r))
    again = str(tmp_path / "again")
    assert cli.main(["reaccumulate", os.path.join(out, "tiny.handoff.h5"), "--out", again, "--quiet"]) == 0
    capsys.readouterr()
    a = json.load(open(os.path.join(out, "outcome.json")))
    b = json.load(open(os.path.join(again, "outcome.json")))
    assert a["M_LR_over_M_tot"] == b["M_LR_over_M_tot"] and a["bodies"] == b["bodies"]
    # bad input: a handoff file without the needed fields
    bad = str(tmp_path / "bad.h5")
    _write_sph(bad)
    assert cli.main(["reaccumulate", bad, "--out", str(tmp_path / "x")]) == 2
    assert "missing datasets ['radius']" in capsys.readouterr().err


# -- setting aside: binding to the largest remnant, collisions among escapers (issue 14, defect 3) ----

def _moving_system():
    """A big body at rest with a slow companion on a bound orbit, and a heavy body far away
    receding at 20 m/s: the whole system's centre of mass moves at ~8.9 m/s relative to the big
    body, 2.4 x the companion's escape speed there (sqrt(2 G M / r) = 3.65 m/s at 1 km)."""
    x = np.array([[0.0, 0, 0], [1000.0, 0, 0], [-1.0e5, 0, 0]])
    v = np.array([[0.0, 0, 0], [0.0, 1.5, 0], [-20.0, 0, 0]])
    m = np.array([1e14, 1e9, 8e13])
    return sp.make_spheres(x, v, m, sp.radius_from_mass(m, 3000.0))


def test_a_companion_bound_to_the_largest_remnant_is_not_set_aside():
    """Binding is judged against the largest remnant's clump, not in the frame of the whole
    system: the slow companion stays; the heavy receding body (E = 200 - 0.12 J/kg) goes."""
    s = _moving_system()
    model = ra.NBody(gravity=gravity.DirectGravity(), rules=col.CollisionRules())
    c = ra.init(model, s)
    c2, went, removed = ra.set_aside(model, c, 500.0)
    assert went.tolist() == [False, False, True]
    assert np.asarray(c2.s.active).tolist() == [True, True, False]
    assert removed > 0


def test_set_aside_bodies_on_a_collision_course_still_merge():
    """Two escapers on one ray, the rear one faster: both are set aside at the first check
    (unbound, receding, far), and they still merge ~1000 s later; mass and momentum are kept."""
    x = np.array([[0.0, 0, 0], [1.0e5, 0, 0], [0.9e5, 0, 0]])
    v = np.array([[0.0, 0, 0], [20.0, 0, 0], [30.0, 0, 0]])
    m = np.array([1e14, 1e9, 1e9])
    s = sp.make_spheres(x, v, m, np.array([200.0, 10.0, 10.0]))
    model = ra.NBody(gravity=gravity.DirectGravity(), rules=col.CollisionRules(), dt_max=10.0)
    res = ra.run(model, s, 2000.0, outputs=[500.0], aside_distance=1000.0, log=lambda msg: None)
    assert res.history[0]["aside"] == 2  # both aside by t = 500 s, before they meet
    fb = ra.final_bodies(res)
    assert len(fb["m"]) == 2 and res.history[-1]["merges"] == 1
    k = int(np.argmin(fb["m"]))
    assert fb["aside"][k] and fb["m"][k] == pytest.approx(2e9, rel=1e-14)
    # momentum of the pair (the big body's pull before the first check slows them by ~7e-5 m/s)
    np.testing.assert_allclose(fb["v"][k], [25.0, 0, 0], rtol=1e-5)
    assert abs(fb["m"].sum() / m.sum() - 1) < 1e-15
    # the escapers' collision is outside the active bodies' energy ledger
    assert all(abs(h["energy_error"]) < 1e-6 for h in res.history)


def test_can_touch_matches_the_closest_approach_in_time():
    """The straight-line contact test against the closest approach at t* = max(0, -d.u/|u|^2),
    and against a time grid (a sampled minimum is never below the true one)."""
    rng = np.random.default_rng(5)
    n = 80
    x = rng.uniform(-300, 300, (n, 3))
    v = rng.normal(size=(n, 3)) * 3.0
    r = rng.uniform(5.0, 30.0, n)
    got = ra.can_touch(x, v, r)
    d = x[None, :, :] - x[:, None, :]
    u = v[None, :, :] - v[:, None, :]
    uu = np.sum(u * u, -1)
    np.fill_diagonal(uu, 1.0)
    ts = np.maximum(0.0, -np.sum(d * u, -1) / uu)
    dmin = np.linalg.norm(d + u * ts[..., None], axis=-1)
    hit = dmin < r[:, None] + r[None, :]
    np.fill_diagonal(hit, False)
    want = hit.any(1)
    assert 0 < want.sum() < n  # not trivial
    np.testing.assert_array_equal(got, want)
    t = np.linspace(0.0, 400.0, 2001)
    for i in np.flatnonzero(~got)[:10]:
        dd = np.linalg.norm(d[i][None] + u[i][None] * t[:, None, None], axis=-1).min(0)
        gap = dd - r - r[i]
        gap[i] = np.inf
        assert gap.min() > 0


def test_diverging_escapers_leave_the_arrays_but_a_pair_on_collision_course_stays():
    """A radial spray of escapers: set aside, they cannot meet again, so compaction moves them
    out of the compiled arrays; the pair closing in on one ray stays until it has merged."""
    rng = np.random.default_rng(6)
    k = 40
    u = rng.normal(size=(k, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    x = np.concatenate([[[0.0, 0, 0], [1.0e5, 0, 0], [0.9e5, 0, 0]], 2000.0 * u])
    v = np.concatenate([[[0.0, 0, 0], [20.0, 0, 0], [30.0, 0, 0]], 15.0 * u])
    m = np.concatenate([[1e14, 1e9, 1e9], np.full(k, 1e8)])
    s = sp.make_spheres(x, v, m, np.concatenate([[200.0, 10.0, 10.0], np.full(k, 3.0)]))
    model = ra.NBody(gravity=gravity.DirectGravity(), rules=col.CollisionRules(), dt_max=10.0)
    res = ra.run(model, s, 2000.0, outputs=[500.0], aside_distance=1000.0, log=lambda msg: None)
    moved_out = np.concatenate([np.asarray(o.origin)[np.asarray(o.alive)] for _, o in res.escaped])
    assert set(moved_out.tolist()) >= set(range(3, 3 + k))  # the spray left the arrays
    # the closing pair (they meet at ~1000 s) never left before it merged
    early = [np.asarray(o.origin)[np.asarray(o.alive)] for t, o in res.escaped if t < 990.0]
    assert early and not {1, 2} & set(np.concatenate(early).tolist())
    fb = ra.final_bodies(res)
    assert res.history[-1]["merges"] == 1 and len(fb["m"]) == 2 + k
    assert abs(fb["m"].sum() / m.sum() - 1) < 1e-15


def test_a_float32_phase_ends_at_an_output_time_that_float32_cannot_hold():
    """float32(0.005) and float32(0.01) lie below 0.005 and 0.01: the segment stops there, and the
    driver must count that as the output (it called the segment again forever before)."""
    jax.config.update("jax_enable_x64", False)
    try:
        m = np.array([1e12, 1e12], np.float32)
        s = sp.make_spheres(np.array([[0, 0, 0], [1000.0, 0, 0]], np.float32), np.zeros((2, 3), np.float32), m,
                            sp.radius_from_mass(m, 2700.0).astype(np.float32))
        assert s.x.dtype == np.float32
        model = ra.NBody(gravity=gravity.DirectGravity(), rules=col.CollisionRules(), dt_max=0.002)
        res = ra.run(model, s, 0.01, outputs=[0.005], log=lambda msg: None)
        assert [r["t"] for r in res.history] == pytest.approx([0.005, 0.01], rel=1e-6)
    finally:
        jax.config.update("jax_enable_x64", True)
