"""Handoff: vapour removal (issue 14, defect 8)."""

import numpy as np
import pytest

from jaxsph.nbody import handoff
from jaxsph.impact import pipeline
from jaxsph.materials.library import MaterialSet, material


def _arrays(e):
    n = len(e)
    x = np.stack([np.arange(n) * 10.0, np.zeros(n), np.zeros(n)], 1)
    return {"x": x, "v": np.zeros((n, 3)), "m": np.arange(1.0, n + 1.0), "material_type": np.zeros(n, np.int32),
            "e": np.asarray(e, np.float64)}


def test_vaporisation_energy_is_the_tillotson_e_cv():
    mats = MaterialSet((material("basalt"), material("ice")))
    np.testing.assert_array_equal(mats.vaporisation_energies(), [1.82e7, 3.04e6])


def test_vapour_is_left_out_and_counted():
    arr = _arrays([1e5, 2e7, 3e6, 5e7])  # particles 1 and 3 above basalt's E_cv = 1.82e7 J/kg
    s, info = handoff.spheres_from_arrays(arr, 2700.0, vapour_energy=1.82e7)
    assert info["bodies"] == 2 and info["vapour_particles"] == 2 and info["vapour_mass_kg"] == 2.0 + 4.0
    np.testing.assert_array_equal(np.asarray(s.origin)[np.asarray(s.active)], [0, 2])
    kept, info0 = handoff.spheres_from_arrays(arr, 2700.0)  # option off: nothing removed
    assert info0["bodies"] == 4 and info0["vapour_mass_kg"] == 0.0


def test_all_vapour_is_an_error():
    with pytest.raises(ValueError, match="above the vaporisation energy"):
        handoff.spheres_from_arrays(_arrays([2e7, 3e7]), 2700.0, vapour_energy=1.82e7)


def test_vapour_mass_stays_in_the_total(tmp_path):
    bodies = {"m": np.array([6.0, 1.0]), "r": np.array([1.0, 0.5]), "v": np.zeros((2, 3)),
              "x": np.array([[0.0, 0, 0], [10.0, 0, 0]]), "aside": np.zeros(2, bool)}
    res = pipeline.outcome(bodies, None, str(tmp_path), t=1.0, plots=False,
                           extra={"handoff": {"vapour_mass_kg": 3.0}})
    assert res["M_LR_over_M_tot"] == pytest.approx(0.6) and res["total_mass_kg"] == 10.0
