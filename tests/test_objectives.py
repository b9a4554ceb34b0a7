"""Smooth observables: agreement with their discrete counterparts and gradients
against central finite differences (float64).

FD tolerance.  Each observable is a smooth function of the state at fixed
fragment labels, so the central difference has truncation error O(eps^2 f''')
and round-off O(1e-16 f / eps); at eps = 1e-6 (relative) both are far below
1e-5 of the derivative for these O(1) functions, so 1e-5 relative is the bar
(measured agreement: 1e-8 to 1e-10).  Through the impact simulation the same
check uses 1e-3: the loss is smooth but strongly curved (measured at the test's
point: eps = 1e-4 gives 5e-5 (m) and 6e-3 (mu) relative error, eps = 1e-6
gives 2e-6 and 1e-7), and 1e-3 leaves room for the summation-order round-off
of the 40-step run.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph.impact import config
from jaxsph.post import fragments
from jaxsph.sph import neighbors
from jaxsph.fit import objectives
from jaxsph.fit.experiment import Experiment, make_experiment
from jaxsph.space import open_space
from jaxsph.state import make_state

G = 6.674e-11


@pytest.fixture(scope="module")
def clusters():
    """Three separated clumps of particles plus a few loners, with velocities and damage."""
    rng = np.random.default_rng(1)
    pts, vel = [], []
    for c, n, vc in (((0, 0, 0), 120, (0, 0, 0)), ((30, 0, 0), 40, (2.0, 0, 0)), ((0, 40, 0), 15, (0, -3.0, 0))):
        p = rng.normal(size=(n, 3)) * (4.0 if n > 50 else 2.0) + np.asarray(c, float)
        pts.append(p)
        vel.append(np.asarray(vc) + 0.3 * rng.normal(size=(n, 3)))
    pts.append(rng.uniform(-60, 60, size=(6, 3)) + np.array([0, 0, 80.0]))
    vel.append(rng.normal(size=(6, 3)) * 20)
    x, v = np.concatenate(pts), np.concatenate(vel)
    n = len(x)
    st = make_state(x, v, 1.0e6, 2700.0, 0.0, 2.0)
    D = np.clip(rng.uniform(-0.3, 1.2, n), 0, 1)
    st = dataclasses.replace(st, damage=jnp.asarray(D ** (1 / 3)))
    spec, nl = neighbors.allocate(open_space(), st.x, st.h, st.active, skin_fraction=0.2)
    return st, nl


def test_labels_equal_numpy_friends_of_friends(clusters):
    st, nl = clusters
    lab = np.asarray(objectives.fragment_labels(st.x, st.h, st.active, nl.idx))
    ref = fragments.friends_of_friends(np.asarray(st.x), np.asarray(st.h), link=1.0)
    # same partition (labels may be named differently)
    pairs = {(a, b) for a, b in zip(lab, ref)}
    assert len(pairs) == len(set(lab)) == len(set(ref.tolist()))
    D = np.asarray(st.D)
    lab_d = np.asarray(objectives.fragment_labels(st.x, st.h, st.active, nl.idx, linkable=jnp.asarray(D < 0.5)))
    ref_d = fragments.friends_of_friends(np.asarray(st.x), np.asarray(st.h), damage=D, damage_threshold=0.5)
    assert len({(a, b) for a, b in zip(lab_d, ref_d)}) == len(set(ref_d.tolist())) == len(set(lab_d.tolist()))
    assert len(set(lab_d.tolist())) > len(set(lab.tolist()))  # damage splits fragments


def test_bound_clump_tends_to_the_discrete_estimate(clusters):
    """At a small temperature the smooth membership is the BA99 iteration's (fragments.bound_mass)."""
    st, nl = clusters
    m = np.asarray(st.m) * 1e3  # heavy enough that gravity binds the main clump, not everything
    lab = objectives.fragment_labels(st.x, st.h, st.active, nl.idx)
    seed = objectives.largest_group(lab, jnp.asarray(m))
    bound, m_b, _ = fragments.bound_mass(np.asarray(st.x), np.asarray(st.v), m, np.asarray(seed),
                                         softening=np.asarray(st.h))
    scale = G * m.sum() / 10.0
    c = objectives.bound_clump(st.x, st.v, jnp.asarray(m), st.active, seed, energy_scale=scale, G=G,
                               softening=st.h, temperature=1e-4, iterations=60)
    assert 0.05 < m_b / m.sum() < 0.95  # the test is not trivial
    assert float(c.fraction) == pytest.approx(m_b / m.sum(), rel=1e-6)
    assert np.array_equal(np.asarray(c.weight) > 0.5, bound)


def test_bound_clump_uses_the_clumps_own_potential():
    """A particle at the centre of a uniform sphere (mass M, radius R) escapes when
    v^2/2 > 1.5 G M / R (the potential there); a point-mass clump would bind it at
    any speed (-G M / r diverges at the centre: issue 14, defect 4).  Checked
    either side of the escape speed (+-10 %); the lattice's potential differs
    from the uniform sphere's 1.5 G M / R by the lattice's graininess (measured
    below to 2 %), so +-10 % is decisive."""
    from jaxsph import lattice

    R, rho = 100.0, 2700.0
    pts = lattice.fill_ellipsoid((R, R, R), lattice.spacing_for_count(4.0 / 3.0 * np.pi * R**3, 600))
    n = len(pts)
    M = 4.0 / 3.0 * np.pi * R**3 * rho
    m = np.full(n + 1, M / n)
    m[-1] = 1e-6 * M / n  # a test particle
    x = np.vstack([pts, [[0.0, 0.0, 0.0]]])
    h = np.full(n + 1, 1.3 * (M / n / rho) ** (1 / 3))
    phi0 = float(fragments.clump_potential(x, m, np.arange(n + 1) < n, softening=h, G=G)[-1])
    assert phi0 == pytest.approx(-1.5 * G * M / R, rel=0.02)
    v_esc = np.sqrt(-2.0 * phi0)
    seed = jnp.asarray(np.arange(n + 1) < n, float)
    for factor, bound in ((0.9, True), (1.1, False)):
        v = np.zeros((n + 1, 3))
        v[-1, 0] = factor * v_esc
        c = objectives.bound_clump(jnp.asarray(x), jnp.asarray(v), jnp.asarray(m), jnp.ones(n + 1, bool), seed,
                                   energy_scale=G * M / R, softening=jnp.asarray(h), G=G, temperature=1e-3)
        assert (float(c.weight[-1]) > 0.5) is bound
        assert float(c.fraction) == pytest.approx(1.0, abs=1e-6)
    # point masses (no softening) keep finite position gradients (the softened branch of the
    # pair potential is never taken, and must not leak inf * 0 into reverse mode)
    # (the lattice alone: the test particle sits on a lattice site, a true point-mass singularity)
    vel = jnp.asarray(np.random.default_rng(0).normal(size=(n, 3)) * v_esc)
    g = jax.grad(lambda xx: objectives.bound_clump(xx, vel, jnp.asarray(m[:n]), jnp.ones(n, bool), jnp.ones(n),
                                                   energy_scale=G * M / R, G=G, temperature=0.5).fraction)(
        jnp.asarray(pts))
    assert np.all(np.isfinite(np.asarray(g)))


def test_an_empty_clump_stays_finite_in_float32():
    """Everything unbound (fast, light particles): the clump's mass is 0 and its velocity and
    position are 0/0.  The floors must be representable in float32 (a 1e-300 floor rounds to 0
    there) and the gradient must stay finite."""
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(50, 3)) * 100.0, jnp.float32)
    v = jnp.asarray(rng.normal(size=(50, 3)) * 1e3, jnp.float32)
    m = jnp.full(50, 1.0, jnp.float32)

    def f(vv):
        c = objectives.bound_clump(x, vv, m, jnp.ones(50, bool), jnp.ones(50, jnp.float32), energy_scale=1e-6,
                                   G=G, temperature=1e-3, iterations=5)
        return c.fraction + jnp.sum(c.velocity) + jnp.sum(c.position), c

    (val, c), g = jax.value_and_grad(f, has_aux=True)(v)
    assert c.fraction.dtype == jnp.float32
    assert float(c.fraction) == 0.0 and np.all(np.asarray(c.velocity) == 0.0)
    assert np.isfinite(float(val)) and np.all(np.isfinite(np.asarray(g)))
    hist = objectives.speed_histogram(jnp.zeros((3, 3), jnp.float32), jnp.ones(3, jnp.float32),
                                      jnp.ones(3, jnp.float32), jnp.zeros(3, jnp.float32),
                                      jnp.asarray([0.1, 1.0], jnp.float32))
    assert np.all(np.isfinite(np.asarray(hist)))


def _fd(f, x, direction, eps):
    return (f(x + eps * direction) - f(x - eps * direction)) / (2 * eps)


@pytest.mark.parametrize("term", ["largest_remnant", "sfd", "speeds", "damage"])
def test_observable_gradients_match_finite_differences(clusters, term):
    st, nl = clusters
    obs = objectives.Observation(sfd_diameters=jnp.asarray([60.0, 100.0, 200.0, 400.0, 600.0]),
                                 speed_edges=jnp.asarray([0.1, 0.5, 1.0, 2.0, 5.0, 50.0]),
                                 damage_edges=jnp.asarray([-0.5, 0.1, 0.5, 0.9, 1.5]), intact_width=0.1,
                                 bound_temperature=0.5)
    m = st.m * 1e3
    ref0 = objectives.observe(dataclasses.replace(st, m=m), nl.idx, obs, rho0=2700.0, energy_scale=G * 1e9 * 181 / 10.0,
                              link_h=st.h, G=G)
    ref = {term: ref0[term] * 0.8 + 0.01}
    rng = np.random.default_rng(4)
    dv = jnp.asarray(rng.normal(size=st.v.shape))
    dx = jnp.asarray(rng.normal(size=st.x.shape)) * 0.1
    dd = jnp.asarray(rng.normal(size=st.damage.shape)) * 0.1

    def loss(s):
        # label inputs fixed: x, h only enter the labels through stop_gradient, and the
        # perturbations below are too small to change them (checked)
        o = objectives.observe(dataclasses.replace(st, x=st.x + s * dx, v=st.v + s * dv,
                                                   damage=st.damage + s * dd, m=m),
                               nl.idx, obs, rho0=2700.0, energy_scale=G * 1e9 * 181 / 10.0, link_h=st.h, G=G)
        return objectives.loss_terms(o, ref)[term], o

    f = jax.jit(lambda s: loss(s)[0])
    g = float(jax.grad(f)(0.0))
    eps = 1e-6
    fd = float((f(eps) - f(-eps)) / (2 * eps))
    assert np.isfinite(g) and abs(g) > 0
    assert g == pytest.approx(fd, rel=1e-5)
    def labels(s):
        x, D = st.x + s * dx, (st.damage + s * dd) ** 3
        geo = objectives.fragment_labels(x, st.h, st.active, nl.idx)
        intact = objectives.fragment_labels(x, st.h, st.active, nl.idx, linkable=D < obs.intact_threshold)
        return np.asarray(geo), np.asarray(intact), np.asarray(D < obs.intact_threshold)

    for a, b in zip(labels(eps), labels(-eps)):
        assert np.array_equal(a, b)


@pytest.fixture(scope="module")
def small_impact():
    cfg = config.validate(config.preset("seed-1km", particles=500))
    start = {"weibull_m": 6.3, "shear_modulus": 2.95e10}
    exp = make_experiment(cfg, end_time=0.08, margin=1.5, check=[start])
    obs = objectives.default_observation(exp.target_radius)
    ref = eqx.filter_jit(Experiment.observe)(exp, eqx.filter_jit(Experiment.run)(exp, {})[0], obs)
    return exp, obs, ref, start


@pytest.mark.slow
def test_gradient_through_the_impact_matches_finite_differences(small_impact):
    """d loss / d (ln m, ln mu) through the first 0.08 s of the seed impact (500
    particles, ~40 steps, two-level checkpointing) against central differences of
    the same function.  (Past ~0.15 s this model's damage dynamics are chaotic and
    no single-trajectory gradient is meaningful: BENCHMARKS.md.)"""
    exp, obs, ref, start = small_impact
    target = {k: ref[k] for k in ("damage", "speeds", "sfd")}

    def loss(theta):
        s, _ = exp.run({"weibull_m": start["weibull_m"] * jnp.exp(theta[0]),
                        "shear_modulus": start["shear_modulus"] * jnp.exp(theta[1])})
        t = objectives.loss_terms(exp.observe(s, obs), target)
        return t["damage"] + t["speeds"] + t["sfd"]

    f = eqx.filter_jit(loss)
    g = np.asarray(eqx.filter_jit(jax.grad(loss))(jnp.zeros(2)))
    eps = 1e-6
    for i in range(2):
        e = jnp.zeros(2).at[i].set(eps)
        fd = float((f(e) - f(-e)) / (2 * eps))
        assert g[i] == pytest.approx(fd, rel=1e-3), (i, g, fd)
    # the start lies 30 % below the true m and 30 % above the true mu: the gradient points home
    assert g[0] < 0 < g[1]
