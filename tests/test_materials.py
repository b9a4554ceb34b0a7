"""Materials from configs (new, based_on, overrides) and the per-material yield model (issue 14)."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph.impact import config

from jaxsph.impact import model as impact_model
from jaxsph.solids import solid
from jaxsph.materials.library import MaterialSet, material
from jaxsph.solids.rheology import Rheology
from jaxsph.solids.solid import Solid
from jaxsph.state import make_state

BODIES = """
[[bodies]]
name = "target"
material = "{mat}"
radius = 10.0
particles = 200
"""


def _cfg(materials_toml: str, mat: str):
    return config.loads(materials_toml + BODIES.format(mat=mat))


def test_granite_yields_by_collins_from_a_config():
    # Before issue 14 the yield model was model-wide (von Mises) and no config key reached it: granite's
    # cohesion and friction were silently ignored (Y = Y_M = 1.5 GPa at every pressure).
    cfg = _cfg("", "granite")
    mats = impact_model.materials_of(cfg)
    assert mats.materials[0].yield_model == "collins"
    model = impact_model.model_of(cfg, mats, 1.0)
    prm = {"yield_stress": jnp.asarray([1.5e9]), "cohesion": jnp.asarray([9e7]),
           "friction_intact": jnp.asarray([2.0]), "friction_damaged": jnp.asarray([0.8]),
           "melt_energy": jnp.asarray([0.0]), "yield_model": mats.yield_codes(jnp.asarray([0]))}
    y0 = float(model.rheology.yield_stress(prm, jnp.asarray([0.0]), jnp.zeros(1), jnp.zeros(1))[0])
    assert y0 == pytest.approx(9e7)  # the cohesion at zero pressure, not Y_M


def test_yield_model_is_per_material_in_one_run():
    mats = MaterialSet((material("basalt"), material("granite")))
    model = Solid(mats)
    st = make_state(np.array([[0.0, 0, 0], [100.0, 0, 0]]), np.zeros((2, 3)), 1.0,
                    np.array([2700.0, 2680.0]), 0.0, 1.0, material=np.array([0, 1], np.int32))
    st = solid.prepare(st)
    prm = model.params(st)
    p = jnp.asarray([1e8, 1e8])
    Y = np.asarray(model.rheology.yield_stress(prm, p, st.u, jnp.zeros(2)))
    assert Y[0] == pytest.approx(3.5e9)  # basalt: von Mises Y0 (melt weakening off at u = 0)
    yi = 9e7 + 2.0 * 1e8 / (1 + 2.0 * 1e8 / (1.5e9 - 9e7))
    assert Y[1] == pytest.approx(yi, rel=1e-12)  # granite: Collins intact strength at p = 0.1 GPa


def test_collins_material_keeps_its_deviator_under_damage():
    # damage counted once: at D = 1 a Collins particle's deviator is not zeroed by (1 - D) S (its damaged
    # friction acts through Y), while the von Mises basalt particle's is (Benz & Asphaug)
    mats = MaterialSet((material("basalt"), material("granite")))
    model = Solid(mats, fracture=None)
    st = solid.prepare(make_state(np.array([[0.0, 0, 0], [100.0, 0, 0]]), np.zeros((2, 3)), 1.0,
                                  np.array([2700.0, 2680.0]), 0.0, 1.0, material=np.array([0, 1], np.int32)))
    S = 1e7 * jnp.diag(jnp.asarray([2.0, -1.0, -1.0]))
    st = dataclasses.replace(st, S=jnp.stack([S, S]), damage=jnp.ones(2))
    sig = np.asarray(model.stress(st, jnp.zeros(2)))
    np.testing.assert_allclose(sig[0], 0.0, atol=1e-6)
    np.testing.assert_allclose(sig[1], np.asarray(S), rtol=1e-12)


def test_double_counted_damage_is_refused():
    granite = MaterialSet((material("granite"),))
    with pytest.raises(ValueError, match="Collins material counts damage twice"):
        Solid(granite, rheology=Rheology(damage_weakens_yield=True), damage_on_deviator=False)
    with pytest.raises(ValueError, match="counts damage twice"):
        Solid(MaterialSet((material("basalt"),)), rheology=Rheology(damage_weakens_yield=True))
    Solid.compatible("opensph", MaterialSet((material("basalt"),)))  # OpenSPH: damage through Y only


def test_new_material_based_on_a_library_entry():
    cfg = _cfg("""
[materials.weak_basalt]
based_on = "basalt"
yield_model = "collins"
strength = { cohesion = 1e7, friction_intact = 1.2, friction_damaged = 0.6 }
fracture = { set = "ba94_nakamura" }
""", "weak_basalt")
    (m,) = impact_model.materials_of(cfg).materials
    assert m.name == "weak_basalt" and m.yield_model == "collins" and m.rho0 == 2700.0
    assert m.strength["cohesion"] == 1e7 and m.strength["shear_modulus"] == 2.27e10
    assert m.fracture == {"weibull_k": 5.0e34, "weibull_m": 8.5}
    assert float(m.eos.A) == 2.67e10


def test_new_material_from_scratch():
    cfg = _cfg("""
[materials.glass]
rho0 = 2500.0
eos = { kind = "murnaghan", rho0 = 2500.0, bulk_modulus = 4e10, n = 4.0 }
strength = { shear_modulus = 3e10, bulk_modulus = 4e10, yield_stress = 5e9 }
fracture = { weibull_k = 1e40, weibull_m = 10.0 }
""", "glass")
    (m,) = impact_model.materials_of(cfg).materials
    assert m.rho0 == 2500.0 and m.yield_model == "von_mises"
    p, c = m.eos.pressure_and_sound_speed(jnp.asarray(2500.0), jnp.asarray(0.0))
    assert float(p) == 0.0 and float(c) == pytest.approx((4e10 / 2500.0) ** 0.5)


@pytest.mark.parametrize("toml, match", [
    ('[materials.x]\nbased_on = "basalt_typo"\n', "materials.x.based_on = 'basalt_typo': unknown material"),
    ('[materials.x]\nrho0 = 1000.0\neos = { kind = "ANEOS" }\n', "materials.x.eos.kind = 'ANEOS': unknown EOS"),
    ('[materials.x]\nrho0 = 1000.0\n', "to define a new material give materials.x.rho0 and materials.x.eos"),
    ('[materials.x]\nbased_on = "basalt"\ncolour = "grey"\n', "materials.x.colour: unknown key"),
    ('[materials.x]\nbased_on = "basalt"\nyield_model = "tresca"\n', "materials.x.yield_model = 'tresca'"),
    ('[materials.x]\nbased_on = "basalt"\nyield_model = "collins"\n', "materials.x.strength.cohesion: required"),
    ('[materials.x]\nbased_on = "basalt"\nrho0 = -5.0\n', "materials.x.rho0 = -5.0"),
    ('[materials.x]\nrho0 = 1.0\neos = { kind = "murnaghan", rho0 = 1.0, bulk_modulus = 1.0 }\n'
     'fracture = { weibull_k = 1e30 }\n', "give both weibull_k"),
    ('[materials.x]\nbased_on = "basalt"\neos = { A_typo = 1.0 }\n', "materials.x.eos.A_typo: unknown key"),
    ('[materials.x]\nbased_on = "basalt"\nstrength = 5\n', "materials.x.strength = 5: must be a table"),
])
def test_bad_material_tables_name_the_key(toml, match):
    with pytest.raises(config.ConfigError, match=match.replace("(", r"\(").replace(".", r"\.")):
        _cfg(toml, "basalt")


def test_body_with_an_undefined_material_names_it():
    with pytest.raises(config.ConfigError, match=r"bodies\[0\]\.material = 'unobtainium': unknown material"):
        _cfg("", "unobtainium")
