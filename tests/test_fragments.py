"""Fragment statistics (issue 14, defect 4): the bound-mass iteration in the clump's own
potential, and a friends-of-friends linking length tied to the initial particle spacing."""

import numpy as np
import pytest

from jaxsph.post import fragments
from jaxsph import gravity

G = gravity.G_SI


def _uniform_sphere(R=1000.0, M=1e15, a=100.0):
    """Particles of a simple-cubic lattice (spacing a) inside radius R, at rest, total mass M."""
    g = np.arange(-R, R + a, a)
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    x = x[np.linalg.norm(x, axis=1) < R - 0.5 * a]
    # the mass of the lattice's ball, so the discrete sphere has the continuum radius R
    m = np.full(len(x), M / len(x))
    return x, m


@pytest.mark.parametrize("method", ["direct", "tree"])
def test_bound_mass_uses_the_clump_potential_not_a_point_mass(method):
    """Light particles near the centre of a uniform sphere (M, R): escape speed from radius r is
    sqrt(G M (3 R^2 - r^2) / R^3) (-> sqrt(3 G M / R) at the centre), not infinite.  Those at 0.9 of
    it are bound, those at 1.1 escape; a point mass would call both bound (v^2 < 2 G M / r)."""
    R, M = 1000.0, 1e15
    x, m = _uniform_sphere(R, M)
    n0 = len(x)
    Reff = 100.0 * (3 * n0 / (4 * np.pi)) ** (1 / 3)  # the lattice ball's radius: a^3 per particle
    rng = np.random.default_rng(0)
    r_t = np.array([30.0, 50.0, 70.0, 30.0, 50.0, 70.0])
    u = rng.normal(size=(6, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    xt = u * r_t[:, None] + 7.0  # off the lattice nodes
    r_t = np.linalg.norm(xt, axis=1)
    v_esc = np.sqrt(G * M * (3 * Reff**2 - r_t**2) / Reff**3)
    f = np.array([0.9, 0.9, 0.9, 1.1, 1.1, 1.1])
    d = rng.normal(size=(6, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    xa = np.concatenate([x, xt])
    va = np.concatenate([np.zeros_like(x), d * (f * v_esc)[:, None]])
    ma = np.concatenate([m, np.full(6, 1e-6 * m[0])])
    h = np.full(len(ma), 1.3 * 100.0)
    seed = np.zeros(len(ma), bool)
    seed[:n0] = True
    bound, mb, it = fragments.bound_mass(xa, va, ma, seed, softening=h, method=method)
    assert bound[:n0].all()
    assert bound[n0:].tolist() == [True, True, True, False, False, False]
    assert mb == pytest.approx(M, rel=1e-8)  # and the three slow light ones
    # the potential at the centre against the uniform sphere's -3 G M / (2 R): a few per cent
    # from the lattice's discreteness and the softening
    phi = fragments.clump_potential(xa, ma, seed, softening=h)
    np.testing.assert_allclose(phi[n0:], -G * M * (3 * Reff**2 - r_t**2) / (2 * Reff**3), rtol=0.02)


def test_bound_mass_incremental_potential_matches_a_fresh_sum():
    """The potential updated by joiners and leavers equals the direct sum over the final members."""
    rng = np.random.default_rng(4)
    x = rng.normal(0, 100.0, (300, 3))
    m = rng.uniform(0.5, 1.5, 300) * 1e12
    v = rng.normal(0, 0.5, (300, 3))
    v[:30] += 8.0
    seed = np.zeros(300, bool)
    seed[30:100] = True  # grows and sheds members
    bound, mb, it = fragments.bound_mass(x, v, m, seed, softening=np.full(300, 5.0))
    assert it > 2 and 0 < bound.sum() < 300
    phi = fragments.clump_potential(x, m, bound, softening=np.full(300, 5.0))
    V = (m[bound, None] * v[bound]).sum(0) / mb
    again = 0.5 * np.sum((v - V) ** 2, 1) + phi < 0
    np.testing.assert_array_equal(again, bound)


def test_the_tree_potential_and_bound_mass_agree_with_the_direct_sum():
    """The tree path of large clumps (the default theta = 0.4, quadrupoles): the members' potential at
    members and non-members within the tree's measured accuracy (BENCHMARKS.md: on a uniform sphere
    of 1e4 the acceleration's RMS and worst errors are 1.1e-3 and 3.6e-3 of the RMS force at
    theta = 0.4, 1.6e-3 and 5.3e-3 on the first tree at 0.5; the potential, one order higher in the
    opening ratio, is held to the first tree's bounds; it measures 1.1e-4 and 4.7e-4 here), and the
    same bound set on a clump that grows and sheds members."""
    rng = np.random.default_rng(4)
    x = rng.normal(0, 100.0, (3000, 3))
    m = rng.uniform(0.5, 1.5, 3000) * 1e12
    eps = np.full(3000, 5.0)
    member = np.zeros(3000, bool)
    member[300:2000] = True
    tree = fragments._tree_potential(x, m, eps, member, G)
    direct = fragments.clump_potential(x, m, member, softening=eps)
    err = np.abs(tree / direct - 1.0)
    assert np.sqrt(np.mean(err**2)) <= 1.6e-3 and err.max() <= 5.3e-3
    x, m, v = x[:300], m[:300], rng.normal(0, 0.5, (300, 3))
    v[:30] += 8.0
    seed = np.zeros(300, bool)
    seed[30:100] = True
    b_tree, m_tree, it_tree = fragments.bound_mass(x, v, m, seed, softening=eps[:300], method="tree")
    b_dir, m_dir, it_dir = fragments.bound_mass(x, v, m, seed, softening=eps[:300], method="direct")
    assert it_dir > 2 and 0 < b_dir.sum() < 300
    np.testing.assert_array_equal(b_tree, b_dir)
    with pytest.raises(ValueError, match="method = 'fast'"):
        fragments.bound_mass(x, v, m, seed, method="fast")


def test_an_expanding_cloud_is_not_linked_through_its_grown_smoothing_lengths():
    """Particles of a lattice (spacing a, h0 = 1.3 a) after a homologous expansion by 8x: every
    pair is now 8 a apart and h has grown to 10 h0.  Linking with the evolved h (2 h = 26 a) joins
    the whole cloud into one fragment; linking with h0 from the particles' mass and reference
    density (the scenario's own formula) leaves every particle its own fragment."""
    rho0, a = 2700.0, 10.0
    g = np.arange(-5, 6) * a
    x0 = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    x0 = x0[np.linalg.norm(x0, axis=1) <= 5 * a]
    m = np.full(len(x0), rho0 * a**3)  # simple cubic: the volume per particle is a^3
    h0 = fragments.initial_smoothing_length(m, rho0, eta=1.3)
    np.testing.assert_allclose(h0, 1.3 * a, rtol=1e-12)
    x = 8.0 * x0
    h = 10.0 * h0
    assert len(np.unique(fragments.friends_of_friends(x, h))) == 1  # the defect: one body
    lab = fragments.friends_of_friends(x, h0)
    assert len(np.unique(lab)) == len(x)
    # the undisturbed lattice is still one fragment with h0
    assert len(np.unique(fragments.friends_of_friends(x0, h0))) == 1


def test_initial_smoothing_length_refuses_a_bad_eta():
    with pytest.raises(ValueError, match="physics.eta"):
        fragments.initial_smoothing_length([1.0], 2700.0, eta=0.0)


def test_friend_pairs_with_unequal_radii_match_brute_force():
    """The k-d tree search is queried at twice the largest radius and filtered per pair: a small particle
    next to a large one (a fine projectile beside the target) must link exactly when d < r_i + r_j."""
    rng = np.random.default_rng(3)
    x = rng.random((300, 3))
    r = rng.uniform(0.01, 0.08, 300)
    i, j = fragments.friend_pairs(x, r)
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    bi, bj = np.nonzero(np.triu(d < r[:, None] + r[None, :], k=1))
    assert sorted(zip(i.tolist(), j.tolist())) == sorted(zip(bi.tolist(), bj.tolist()))
    assert len(bi) > 100
