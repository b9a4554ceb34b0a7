"""Hydro RHS: exact linear momentum and energy balance of the pairwise forms,
and the custom-VJP pair loop against plain autodiff."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph.sph import neighbors
from jaxsph.sph.equations import ArtificialConductivity, BalsaraSwitch, Hydro, MonaghanViscosity
from jaxsph.kernels import CubicSpline
from jaxsph.materials.library import MaterialSet, gas
from jaxsph.sph.pairs import _forward, pair_sum
from jaxsph.space import Space, periodic_box
from jaxsph.state import make_state


def cloud(n=400, seed=0, spread=1.0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, spread, (n, 3))
    v = rng.normal(0, 0.3, (n, 3))
    rho = rng.uniform(0.8, 1.2, n)
    u = rng.uniform(1.0, 2.0, n)
    m = rng.uniform(0.5, 1.5, n) * spread**3 / n
    h = 1.3 * (m / rho) ** (1 / 3) * rng.uniform(0.9, 1.1, n)
    return make_state(x, v, m, rho, u, h)


@pytest.mark.parametrize("space", [Space(), periodic_box((0, 0, 0), (1, 1, 1))])
def test_momentum_and_energy_balance_to_roundoff(space):
    st = cloud()
    model = Hydro(MaterialSet((gas(1.4),)), space=space, viscosity=MonaghanViscosity(alpha=1.0, beta=2.0))
    spec, nl = neighbors.allocate(space, st.x, st.h, st.active)
    d, aux = model.rhs(st, nl)
    mom_rate = np.asarray(jnp.sum(st.m[:, None] * d.v, axis=0))
    scale = float(jnp.sum(st.m * jnp.linalg.norm(d.v, axis=1)))
    assert np.max(np.abs(mom_rate)) < 1e-13 * scale
    e_rate = float(jnp.sum(st.m * (jnp.sum(st.v * d.v, axis=1) + d.u)))
    e_scale = float(jnp.sum(st.m * jnp.abs(d.u)))
    assert abs(e_rate) < 1e-12 * e_scale
    # viscosity only heats
    model0 = Hydro(MaterialSet((gas(1.4),)), space=space, viscosity=MonaghanViscosity(alpha=0.0, beta=0.0))
    d0, _ = model0.rhs(st, nl)
    assert float(jnp.sum(st.m * (d.u - d0.u))) > 0


def test_padding_particles_do_not_interact():
    st = cloud(200)
    act = np.ones(200, bool)
    act[::3] = False
    st2 = make_state(st.x, st.v, st.m, st.rho, st.u, st.h, active=act)
    model = Hydro(MaterialSet((gas(1.4),)))
    _, nl = neighbors.allocate(model.space, st2.x, st2.h, st2.active)
    d, _ = model.rhs(st2, nl)
    assert np.all(np.asarray(d.v)[~act] == 0) and np.all(np.asarray(d.u)[~act] == 0)
    # same as the state with the inactive particles removed
    sub = make_state(np.asarray(st.x)[act], np.asarray(st.v)[act], np.asarray(st.m)[act], np.asarray(st.rho)[act],
                     np.asarray(st.u)[act], np.asarray(st.h)[act])
    _, nls = neighbors.allocate(model.space, sub.x, sub.h, sub.active)
    ds, _ = model.rhs(sub, nls)
    np.testing.assert_allclose(np.asarray(d.v)[act], np.asarray(ds.v), rtol=1e-12, atol=1e-14)


def test_custom_vjp_matches_plain_autodiff():
    st = cloud(150, seed=3)
    model = Hydro(MaterialSet((gas(1.4),)))
    _, nl = neighbors.allocate(model.space, st.x, st.h, st.active)
    static = model.pair_terms()
    import equinox as eqx

    from jaxsph.sph.equations import CombinedTerms

    theta, static = eqx.partition(static, eqx.is_array)
    fn = CombinedTerms(static)
    rho, p, c = model.thermo(st, nl)
    fields = model._pair_fields(st, rho, p, c)
    w = {k: jnp.asarray(np.random.default_rng(1).normal(size=st.n)) for k in ("drho", "dv0", "dv1", "dv2", "du")}

    def loss(f, summer):
        out = summer(f)
        return sum(jnp.sum(w[k] * out[k]) for k in w)

    custom = jax.grad(lambda f: loss(f, lambda g: pair_sum(fn, nl.idx, g, g, theta, batch_size=32)))(fields)
    plain = jax.grad(lambda f: loss(f, lambda g: _forward(fn, nl.idx, g, g, theta, 32)))(fields)
    for k in fields:
        np.testing.assert_allclose(np.asarray(custom[k]), np.asarray(plain[k]), rtol=1e-9, atol=1e-12 *
                                   float(jnp.max(jnp.abs(plain[k])) + 1e-300))


def _du_of_term(term, st, nl, p, space=Space()):
    """du/dt of one pair term alone on state ``st`` with pressures ``p``."""
    from jaxsph.sph.equations import PairTerms

    fields = {"x0": st.x[:, 0], "x1": st.x[:, 1], "x2": st.x[:, 2], "v0": st.v[:, 0], "v1": st.v[:, 1],
              "v2": st.v[:, 2], "m": st.m, "rho": st.rho, "h": st.h, "u": st.u, "P": p}
    return pair_sum(PairTerms(space, CubicSpline(), (term,), ("du",)), nl.idx, fields, fields)["du"]


@pytest.mark.parametrize("signal", ["pressure", "velocity"])
def test_conductivity_conserves_energy_and_vanishes_for_uniform_u(signal):
    st = cloud(300, seed=5)
    _, nl = neighbors.allocate(Space(), st.x, st.h, st.active)
    p = jnp.asarray(np.random.default_rng(2).uniform(0.5, 2.0, st.n))
    term = ArtificialConductivity(alpha=1.0, signal=signal)
    du = _du_of_term(term, st, nl, p)
    scale = float(jnp.sum(st.m * jnp.abs(du)))
    assert scale > 0
    # pairwise antisymmetric: no net heat
    assert abs(float(jnp.sum(st.m * du))) < 1e-13 * scale
    # heat flows from hot to cold: the hottest particle cools, the coldest warms
    assert float(du[jnp.argmax(st.u)]) < 0 < float(du[jnp.argmin(st.u)])
    uniform = dataclasses.replace(st, u=jnp.full_like(st.u, 1.7))
    assert np.all(np.asarray(_du_of_term(term, uniform, nl, p)) == 0.0)


def test_conductivity_is_off_by_default_and_on_in_hydro():
    st = cloud(200, seed=6)
    mats = MaterialSet((gas(1.4),))
    _, nl = neighbors.allocate(Space(), st.x, st.h, st.active)
    d0, _ = Hydro(mats).rhs(st, nl)
    d1, _ = Hydro(mats, conductivity=ArtificialConductivity(alpha=1.0)).rhs(st, nl)
    np.testing.assert_array_equal(np.asarray(d0.v), np.asarray(d1.v))
    diff = d1.u - d0.u
    assert float(jnp.max(jnp.abs(diff))) > 0
    assert abs(float(jnp.sum(st.m * diff))) < 1e-13 * float(jnp.sum(st.m * jnp.abs(diff)))


def _lattice(n=12, dx=0.1):
    g = (np.arange(n) + 0.5) * dx
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    m = np.full(len(x), dx**3)
    return x, m, 1.3 * dx


def test_balsara_factor_compression_and_rotation():
    x, m, h = _lattice()
    centre = x.mean(axis=0)
    r = x - centre
    inner = np.all(np.abs(r) < 0.25, axis=1)  # kernel support inside the cube
    model = Hydro(MaterialSet((gas(1.4),)), viscosity_switch=BalsaraSwitch())
    c = jnp.full(len(x), 1.0)
    omega = 2.0
    for v, expect in ((-r, 1.0), (np.cross([0.0, 0.0, omega], r), 0.0)):
        st = make_state(x, v, m, np.ones(len(x)), np.ones(len(x)), np.full(len(x), h))
        _, nl = neighbors.allocate(model.space, st.x, st.h, st.active)
        f = np.asarray(model.switch_factor(st, nl, st.rho, c))[inner]
        divv, curl = model.velocity_derivatives(st, nl, st.rho)
        # on a lattice the SPH gradient of a linear field is exact up to the isotropic
        # lattice moment kappa ~ 1 (cubic symmetry), hence the 2 % on the magnitudes
        if expect == 1.0:  # v = -r: div v = -3, curl v = 0
            div = np.asarray(divv)[inner]
            np.testing.assert_allclose(div, -3.0, rtol=0.02)
            assert max(float(np.max(np.abs(np.asarray(cv)[inner]))) for cv in curl) < 1e-10
            np.testing.assert_allclose(f, np.abs(div) / (np.abs(div) + 1e-4 / h), rtol=1e-10)
            assert np.min(f) > 0.999  # 1 - eps c / (h |div v|) = 1 - 2.6e-4 here
        else:  # rigid rotation: div v = 0, curl v = 2 omega z
            np.testing.assert_allclose(np.asarray(curl[2])[inner], 2 * omega, rtol=0.02)
            assert np.max(np.abs(np.asarray(divv)[inner])) < 1e-10
            assert np.max(f) < 1e-9


def test_balsara_scales_only_the_viscosity():
    st = cloud(200, seed=7)
    mats = MaterialSet((gas(1.4),))
    _, nl = neighbors.allocate(Space(), st.x, st.h, st.active)
    inviscid = Hydro(mats, viscosity=MonaghanViscosity(alpha=0.0, beta=0.0))
    plain, switched = Hydro(mats), Hydro(mats, viscosity_switch=BalsaraSwitch())
    (d0, _), (d1, _), (d2, aux) = (m.rhs(st, nl) for m in (inviscid, plain, switched))
    f = np.asarray(aux["viscosity_switch"])
    assert np.all((f >= 0) & (f <= 1)) and f.min() < 0.99
    # the viscous part shrinks, the conservation of the pairwise form stays exact
    assert float(jnp.sum(st.m * (d2.u - d0.u))) < float(jnp.sum(st.m * (d1.u - d0.u)))
    assert float(jnp.sum(st.m * (d2.u - d0.u))) > 0
    mom = np.asarray(jnp.sum(st.m[:, None] * d2.v, axis=0))
    assert np.max(np.abs(mom)) < 1e-13 * float(jnp.sum(st.m * jnp.linalg.norm(d2.v, axis=1)))
    e_rate = float(jnp.sum(st.m * (jnp.sum(st.v * d2.v, axis=1) + d2.u)))
    assert abs(e_rate) < 1e-12 * float(jnp.sum(st.m * jnp.abs(d2.u)))


@pytest.mark.slow  # 53 s under load, mostly compiling
def test_new_terms_differentiate_finitely():
    st = cloud(120, seed=8)
    mats = MaterialSet((gas(1.4),))
    _, nl = neighbors.allocate(Space(), st.x, st.h, st.active)
    model = Hydro(mats, conductivity=ArtificialConductivity(alpha=1.0), viscosity_switch=BalsaraSwitch())

    def loss(u, v):
        d, _ = model.rhs(dataclasses.replace(st, u=u, v=v), nl)
        return jnp.sum(d.u**2) + jnp.sum(d.v**2)

    gu, gv = jax.grad(loss, argnums=(0, 1))(st.u, st.v)
    assert np.all(np.isfinite(np.asarray(gu))) and np.all(np.isfinite(np.asarray(gv)))
