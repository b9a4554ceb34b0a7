"""Solid model: stress rate, conservation, correction, yielding, bad input."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph.solids import fracture, solid, tensor
from jaxsph import lattice
from jaxsph.sph import neighbors
from jaxsph.sph.equations import ArtificialStress, Hydro
from jaxsph.materials.library import MaterialSet, elastic_solid, material
from jaxsph.solids.rheology import Rheology
from jaxsph.solids.solid import Solid
from jaxsph.state import make_state

OMEGA = 0.3


def random_dev(rng, n, scale):
    S = rng.normal(size=(n, 3, 3)) * scale
    S = S + S.transpose(0, 2, 1)
    return S - np.trace(S, axis1=1, axis2=2)[:, None, None] / 3 * np.eye(3)


def sphere(dx=0.2, radius=1.0):
    g = np.arange(-radius, radius + 1e-9, dx)
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    return x[np.linalg.norm(x, axis=1) <= radius + 1e-9]


def cloud(n=300, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 1, (n, 3))
    v = rng.normal(0, 0.05, (n, 3))
    rho = rng.uniform(0.9, 1.1, n)
    m = rng.uniform(0.5, 1.5, n) / n
    h = 1.3 * (m / rho) ** (1 / 3)
    st = solid.prepare(make_state(x, v, m, rho, rng.uniform(0, 0.1, n), h))
    return dataclasses.replace(st, S=jnp.asarray(random_dev(rng, n, 0.05)))


# -- tensor helpers ------------------------------------------------------------------------
def test_largest_eigenvalue_values_and_gradient():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(500, 3, 3))
    A = A + A.transpose(0, 2, 1)
    lam = tensor.largest_eigenvalue(jnp.asarray(A))
    np.testing.assert_allclose(lam, np.linalg.eigvalsh(A)[:, -1], atol=1e-12)
    g = jax.grad(lambda a: jnp.sum(tensor.largest_eigenvalue(a)))(jnp.asarray(A))
    D = rng.normal(size=A.shape)
    D = D + D.transpose(0, 2, 1)
    eps = 1e-6
    fd = (np.linalg.eigvalsh(A + eps * D)[:, -1] - np.linalg.eigvalsh(A - eps * D)[:, -1]) / (2 * eps)
    np.testing.assert_allclose(np.sum(np.asarray(g) * D, axis=(1, 2)), fd, atol=1e-7)
    # degenerate states solids sit on: finite values and derivatives
    for M, expect in ((-2.0 * np.eye(3), -2.0), (np.diag([3.0, -1, -1]), 3.0), (np.zeros((3, 3)), 0.0)):
        val, gr = jax.value_and_grad(tensor.largest_eigenvalue)(jnp.asarray(M))
        assert float(val) == pytest.approx(expect, abs=1e-12)
        assert np.all(np.isfinite(gr)) and float(jnp.trace(gr)) == pytest.approx(1.0)


# -- stress rate -----------------------------------------------------------------------------
def test_jaumann_rate_of_a_rigid_rotation_is_exact_with_correction():
    x = sphere()
    n = len(x)
    W = np.array([[0, -OMEGA, 0], [OMEGA, 0, 0], [0, 0, 0]])
    S = random_dev(np.random.default_rng(1), n, 1e-2)
    st = dataclasses.replace(solid.prepare(make_state(x, x @ W.T, 0.008, 1.0, 0.0, 0.26)), S=jnp.asarray(S))
    mats = MaterialSet((elastic_solid(1.0, 1.0),))
    spec, nl = neighbors.allocate(Solid(mats).space, st.x, st.h, st.active)
    expect = W @ S - S @ W
    d, aux = Solid(mats, correction=True).rhs(st, nl)
    assert int(aux["correction_fallbacks"]) == 0
    np.testing.assert_allclose(np.asarray(d.S), expect, atol=1e-14)
    # without the Jaumann term the rate is zero instead: the switch does what it says
    d0, _ = Solid(mats, correction=True, jaumann=False).rhs(st, nl)
    np.testing.assert_allclose(np.asarray(d0.S), 0.0, atol=1e-14)
    assert np.max(np.abs(expect)) > 1e-3


def test_corrected_velocity_gradient_is_exact_for_linear_fields():
    x = sphere()
    A = np.random.default_rng(2).normal(size=(3, 3)) * 0.1
    st = solid.prepare(make_state(x, x @ A.T, 0.008, 1.0, 0.0, 0.26))
    mats = MaterialSet((elastic_solid(1.0, 0.7),))
    model = Solid(mats, correction=True)
    spec, nl = neighbors.allocate(model.space, st.x, st.h, st.active)
    d, aux = model.rhs(st, nl)
    mu = 0.7
    expect = 2 * mu * (0.5 * (A + A.T) - np.trace(A) / 3 * np.eye(3))
    np.testing.assert_allclose(np.asarray(d.S), np.broadcast_to(expect, d.S.shape), atol=1e-13)
    np.testing.assert_allclose(np.asarray(d.rho), -np.trace(A), atol=1e-13)


@pytest.mark.parametrize("correction", [False, True])
@pytest.mark.parametrize("art", [False, True])
def test_momentum_and_energy_balance_with_full_stress(correction, art):
    st = cloud()
    st = dataclasses.replace(st, damage=jnp.asarray(np.random.default_rng(3).uniform(0, 0.8, st.n)))
    mats = MaterialSet((elastic_solid(1.0, 0.5, yield_stress=1.0),))
    model = Solid(mats, correction=correction, artificial_stress=ArtificialStress() if art else None)
    spec, nl = neighbors.allocate(model.space, st.x, st.h, st.active)
    d, aux = model.rhs(st, nl)
    scale = float(jnp.sum(st.m * jnp.linalg.norm(d.v, axis=1)))
    assert np.max(np.abs(np.asarray(jnp.sum(st.m[:, None] * d.v, axis=0)))) < 1e-13 * scale
    e_rate = float(jnp.sum(st.m * (jnp.sum(st.v * d.v, axis=1) + d.u)))
    assert abs(e_rate) < 1e-12 * float(jnp.sum(st.m * jnp.abs(d.u)))


def test_conductivity_and_viscosity_switch_act_in_solids():
    """Price (2008) conductivity and the Balsara switch, chosen in a config, reach the solid
    RHS (before issue 14 ``Solid`` ignored both): the conductive heat sums to zero (it only
    moves u), total energy and momentum stay exact, and the switch factor lies in [0, 1]."""
    from jaxsph.impact import config
    from jaxsph.impact import model as impact_model
    from jaxsph.sph.equations import ArtificialConductivity, BalsaraSwitch

    st = cloud()
    st = dataclasses.replace(st, u=jnp.asarray(np.random.default_rng(5).uniform(0, 1.0, st.n)))
    mats = MaterialSet((elastic_solid(1.0, 0.5, yield_stress=1.0),))
    base = Solid(mats)
    spec, nl = neighbors.allocate(base.space, st.x, st.h, st.active)
    d0, _ = base.rhs(st, nl)
    for extra in (dict(conductivity=ArtificialConductivity(alpha=1.0, signal="velocity")),
                  dict(viscosity_switch=BalsaraSwitch())):
        d, aux = Solid(mats, **extra).rhs(st, nl)
        scale = float(jnp.sum(st.m * jnp.abs(d.u)))
        assert abs(float(jnp.sum(st.m * (jnp.sum(st.v * d.v, axis=1) + d.u)))) < 1e-12 * scale
        assert np.max(np.abs(np.asarray(jnp.sum(st.m[:, None] * d.v, axis=0)))) < 1e-13 * float(
            jnp.sum(st.m * jnp.linalg.norm(d.v, axis=1)))
        if "conductivity" in extra:
            heat = st.m * (d.u - d0.u)
            assert float(jnp.max(jnp.abs(heat))) > 1e-3 * scale / st.n  # it acts
            assert abs(float(jnp.sum(heat))) < 1e-12 * float(jnp.sum(jnp.abs(heat)))
            np.testing.assert_allclose(np.asarray(d.v), np.asarray(d0.v), rtol=0, atol=1e-14)
        else:
            f = np.asarray(aux["viscosity_switch"])
            assert f.min() >= 0.0 and f.max() <= 1.0 and f.min() < 0.99  # some shear is damped
            assert float(jnp.max(jnp.abs(d.v - d0.v))) > 0.0
    raw = config.preset("seed-1km", particles=200)
    raw.setdefault("physics", {}).update(conductivity=0.5, conductivity_signal="velocity", viscosity_switch="balsara")
    model = impact_model.model_of(config.validate(raw), impact_model.materials_of(config.validate(raw)), 1.0)
    assert model.conductivity.alpha == 0.5 and model.conductivity.signal == "velocity"
    assert isinstance(model.viscosity_switch, BalsaraSwitch)
    raw["physics"]["viscosity_switch"] = "cullen"
    with pytest.raises(config.ConfigError, match="viscosity_switch"):
        config.validate(raw)


def test_stress_force_with_zero_deviator_equals_the_hydro_pressure_force():
    # without viscosity: the solid's viscosity uses the longitudinal sound speed
    from jaxsph.sph.equations import MonaghanViscosity

    st = dataclasses.replace(cloud(), S=jnp.zeros((300, 3, 3)))
    mats = MaterialSet((elastic_solid(1.0, 0.5),))
    nov = MonaghanViscosity(alpha=0.0, beta=0.0)
    hydro, sol = Hydro(mats, viscosity=nov), Solid(mats, viscosity=nov)
    spec, nl = neighbors.allocate(hydro.space, st.x, st.h, st.active)
    dh, _ = hydro.rhs(st, nl)
    ds, aux = sol.rhs(st, nl)
    for f in ("v", "rho", "u", "h"):
        np.testing.assert_allclose(np.asarray(getattr(ds, f)), np.asarray(getattr(dh, f)), rtol=1e-11, atol=1e-13)


def test_singular_correction_falls_back_without_nan():
    # a line of particles: the moment matrix has rank 1
    x = np.zeros((6, 3))
    x[:, 0] = np.arange(6) * 0.1
    st = dataclasses.replace(solid.prepare(make_state(x, np.ones((6, 3)) * 0.01, 1e-3, 1.0, 0.0, 0.13)))
    model = Solid(MaterialSet((elastic_solid(1.0, 1.0),)), correction=True)
    spec, nl = neighbors.allocate(model.space, st.x, st.h, st.active)
    d, aux = model.rhs(st, nl)
    assert int(aux["correction_fallbacks"]) == 6
    for leaf in jax.tree_util.tree_leaves(d):
        assert np.all(np.isfinite(np.asarray(leaf)))


# -- yielding --------------------------------------------------------------------------------
def _uniaxial_run(mapping, n_steps=400):
    """Strain-rate-driven material points: the interior of a lattice cube under
    v = (edot x, 0, 0), positions held (a homogeneous uniaxial-strain test)."""
    dx = 0.1
    x = lattice.cubic_box((0, 0, 0), (1, 1, 1), dx)
    edot, mu, Y = 1e-3, 1.0, 1e-2
    v = np.zeros_like(x)
    v[:, 0] = edot * x[:, 0]
    st = solid.prepare(make_state(x, v, dx**3, 1.0, 0.0, 1.3 * dx))
    model = Solid(MaterialSet((elastic_solid(10.0, mu, yield_stress=Y),)), correction=True,
                  rheology=Rheology(return_mapping=mapping), density="continuity")
    spec, nl = neighbors.allocate(model.space, st.x, st.h, st.active)
    dt = 0.05

    @jax.jit
    def run(st):
        def body(s, _):
            d, _ = model.rhs(s, nl)
            s = model.constrain(dataclasses.replace(s, S=s.S + dt * d.S), nl)
            return s, (s.S[:, 0, 0], model.rheology.equivalent_stress(s.S))

        return jax.lax.scan(body, st, None, length=n_steps)

    _, (sxx, seq) = run(st)
    t = dt * np.arange(1, n_steps + 1)
    return t, np.asarray(sxx), np.asarray(seq), edot, mu, Y


def test_uniaxial_strain_plateaus_on_the_von_mises_surface():
    t, sxx, seq, edot, mu, Y = _uniaxial_run("radial")
    # elastic: S_xx = 2 mu (2/3) edot t, sqrt(3 J2) = 2 mu edot t, until that reaches Y (t = 5)
    el = t < 4.5
    np.testing.assert_allclose(sxx[el], np.broadcast_to(4 / 3 * mu * edot * t[el, None], sxx[el].shape), rtol=1e-10)
    # plastic: S_xx = 2/3 Y exactly, sqrt(3 J2) = Y, and never above it
    pl = t > 5.5
    np.testing.assert_allclose(sxx[pl], 2 / 3 * Y, rtol=1e-10)  # every particle: correction exact for linear v
    assert np.all(seq <= Y * (1 + 1e-12))


def test_squared_return_mapping_over_returns():
    t, sxx, seq, edot, mu, Y = _uniaxial_run("squared")
    pl = t > 5.5
    assert np.all(seq <= Y * (1 + 1e-12))
    # miluphcuda's min(Y^2/3J2, 1) lands inside the surface: with increments of
    # 2 mu edot dt = 1 % of Y per step the fixed point sits about half an increment below Y
    assert np.mean(seq[pl]) < 0.998 * Y


def test_collins_yield_rises_with_pressure_and_damage_weakens_it():
    prm = {"yield_stress": jnp.asarray(1.5e9), "cohesion": jnp.asarray(9e7), "friction_intact": jnp.asarray(2.0),
           "friction_damaged": jnp.asarray(0.8), "melt_energy": jnp.asarray(0.0)}
    rh = Rheology(model="collins")
    p = jnp.asarray([-1e8, 0.0, 1e8, 1e9, 1e11])
    y_int = np.asarray(rh.yield_stress(prm, p, jnp.zeros(5), jnp.zeros(5)))
    y_dam = np.asarray(rh.yield_stress(prm, p, jnp.zeros(5), jnp.ones(5)))
    assert y_int[0] == pytest.approx(9e7) and y_int[1] == pytest.approx(9e7)
    assert np.all(np.diff(y_int[1:]) > 0) and y_int[-1] < 1.5e9
    np.testing.assert_allclose(y_dam, np.minimum(0.8 * np.maximum(np.asarray(p), 0), y_int))


# -- bad input -------------------------------------------------------------------------------
@pytest.mark.parametrize("group,key,value", [
    ("strength", "shear_modulus", 0.0), ("strength", "shear_modulus", -1e9), ("strength", "bulk_modulus", -1.0),
    ("strength", "yield_stress", -1.0), ("fracture", "weibull_m", 0.0), ("fracture", "weibull_k", -5.0),
])
def test_bad_material_parameters_name_the_parameter(group, key, value):
    with pytest.raises(ValueError, match=f"{group}.{key}"):
        material("basalt", **{group: {key: value}})


def test_bad_model_options_are_errors():
    mats = MaterialSet((elastic_solid(1.0, 1.0),))
    with pytest.raises(ValueError, match="return_mapping"):
        Solid(mats, rheology=Rheology(return_mapping="cube"))
    with pytest.raises(ValueError, match="fracture.width"):
        fracture.GradyKipp(width=0.0)
    with pytest.raises(ValueError, match="conventions"):
        Solid.compatible("sph5", mats)
    with pytest.raises(ValueError, match="solid.prepare"):
        st = make_state(np.zeros((1, 3)), np.zeros((1, 3)), 1.0, 1.0, 0.0, 1.0)
        Solid(mats).rhs(st, None)


def test_compatibility_presets_set_the_documented_switches():
    mats = MaterialSet((material("basalt"),))
    o = Solid.compatible("opensph", mats)
    assert (o.jaumann, o.damage_on_deviator, o.rheology.damage_weakens_yield) == (False, False, True)
    assert (o.signal_speed, o.timestep.courant, o.timestep.courant_viscosity, o.timestep.divergence,
            o.timestep.acceleration, o.timestep.damage) == ("bulk", 0.2, False, 0.005, None, None)
    m = Solid.compatible("miluphcuda", mats)
    assert m.rheology.return_mapping == "squared" and m.correction and m.correction_det_range == (0.2, 5.0)
    assert (m.signal_speed, m.timestep.courant, m.timestep.courant_viscosity) == ("bulk", 0.8, False)
    b = Solid.compatible("benz_asphaug", mats)
    assert b.jaumann and b.damage_on_deviator and b.rheology.return_mapping == "radial"



def _basalt_ball(damage: float):
    x = sphere(dx=2.0, radius=8.0)
    mats = MaterialSet((material("basalt"),))
    st = solid.prepare(make_state(x, np.zeros_like(x), 2700.0 * 8.0, 2700.0, 0.0, 1.3 * 2.0))
    st = dataclasses.replace(st, damage=jnp.full(st.n, damage ** (1 / 3)))
    _, nl = neighbors.allocate(Solid(mats).space, st.x, st.h, st.active)
    return mats, st, nl


def test_miluphcuda_preset_time_step_is_its_courant_condition():
    # miluphcuda's default integrator bounds dt by 0.4 h_support / c (EOS sound speed, no viscosity
    # term): 0.8 h / c in jaxsph's h. At rest at rho0, u = 0: c^2 = dP/drho = A / rho0 for Tillotson.
    # Before issue 14 the preset divided by c_long (1 + 1.2 alpha) with c_long = 4593 m/s: 5x smaller.
    mats, st, nl = _basalt_ball(0.0)
    m = Solid.compatible("miluphcuda", mats, fracture=None)
    deriv, aux = m.rhs(st, nl)
    dt = float(m.time_step(st, deriv, aux))
    assert dt == pytest.approx(0.8 * 2.6 / np.sqrt(2.67e10 / 2700.0), rel=1e-9)
    o = Solid.compatible("opensph", mats, fracture=None)
    deriv, aux = o.rhs(st, nl)
    assert float(o.time_step(st, deriv, aux)) == pytest.approx(0.2 * 2.6 / np.sqrt(2.67e10 / 2700.0), rel=1e-9)


def test_signal_speed_loses_the_shear_modulus_with_damage():
    # Benz & Asphaug conventions: a fully damaged particle has (1 - D) S = 0, so no shear wave: the
    # viscosity / Courant speed is the EOS sound speed there, the longitudinal speed when intact
    c_bulk, c_long = np.sqrt(2.67e10 / 2700.0), np.sqrt((2.67e10 + 4 / 3 * 2.27e10) / 2700.0)
    for D, expect in ((0.0, c_long), (1.0, c_bulk), (0.5, np.sqrt(c_bulk**2 + 0.5 * (c_long**2 - c_bulk**2)))):
        mats, st, nl = _basalt_ball(D)
        _, aux = Solid(mats).rhs(st, nl)
        np.testing.assert_allclose(np.asarray(aux["c"]), expect, rtol=1e-9)


def test_the_crack_growth_law_is_chosen_in_the_config_for_every_conventions():
    from jaxsph.impact import config
    from jaxsph.impact import model as impact_model

    mats_of = lambda raw: impact_model.materials_of(config.validate(raw))
    law = {}
    for conv in ("benz_asphaug", "opensph", "miluphcuda"):
        for extra in ({}, {"flaw_count_exponent": 0.5}, {"damage_rate": "continuum"}):
            raw = config.preset("seed-1km", particles=200)
            raw.setdefault("physics", {}).update(conventions=conv, **extra)
            frac = impact_model.model_of(config.validate(raw), mats_of(raw), 1.0).fracture
            law[conv, tuple(extra.items())] = (frac.rate, frac.count_exponent)
    # "auto": each code's own exponent; an explicit one wins over the conventions
    assert law["benz_asphaug", ()] == ("flaws", 1.0) and law["miluphcuda", ()] == ("flaws", 1.0)
    assert law["opensph", ()] == ("flaws", pytest.approx(1.0 / 3.0))
    for conv in ("benz_asphaug", "opensph", "miluphcuda"):
        assert law[conv, (("flaw_count_exponent", 0.5),)] == ("flaws", 0.5)
        assert law[conv, (("damage_rate", "continuum"),)][0] == "continuum"
    raw = config.preset("seed-1km", particles=200)
    for key, bad in (("flaw_count_exponent", 0.0), ("flaw_count_exponent", "fast"), ("damage_rate", "ba95")):
        raw["physics"] = {key: bad}
        with pytest.raises(config.ConfigError, match=f"physics.{key}"):
            config.validate(raw)
