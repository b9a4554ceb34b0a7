"""Solid verification problems against exact or published solutions (float64).

Norms, tolerances and why:

* Rod: relative error of the plane P-wave speed against sqrt((K + 4 mu/3)/rho0);
  tolerance 3 % (issue 3).  Measured -3.2 %, -1.3 %, -0.8 % at 20, 40, 80
  particles per wavelength: the test runs 40.
* Rotation: one full turn (4 300 steps) of a spinning elastic sphere with the
  correction matrix.  max |S| <= rho omega^2 R^2 (the centrifugal stress scale;
  measured max 1.2e-3 against 3.9e-3; without the correction S reached 0.08)
  and |L_z / L_z(0) - 1| <= 1e-5 (measured 6.7e-7 over two turns).
* Rings (slow, 2-D, dx = 0.1, 4 432 particles): the rings touch (t ~ 16),
  rebound and separate: at t = 180 their main bodies are farther apart than the
  kernel support and receding; each ring's main friends-of-friends body holds
  >= 99 % of its particles (measured: 3 of 2 216 torn off each ring at the
  contact, float32); energy within 1e-3 (measured 1.1e-5, float32).
"""

import pytest

from jaxsph.verify.verdicts import RINGS_ENERGY_MAX, RINGS_STRAY_FRACTION, ROD_SPEED_MAX, ROTATION_LZ_PER_TURN
from jaxsph.verify import run_rings, run_rod, run_rotation


def test_rod_p_wave_speed(tmp_path):
    r = run_rod(40, str(tmp_path), progress=False)
    assert abs(r["rel_error"]) <= ROD_SPEED_MAX, r
    assert len(r["snapshots"]) == 2


@pytest.mark.slow  # 61 s; the rigid-rotation Jaumann test (test_solid) stays in the default run
def test_rotating_sphere_objectivity_and_angular_momentum(tmp_path):
    import h5py

    r = run_rotation(1.0, str(tmp_path), progress=False)
    assert r["max_abs_S"] <= r["centrifugal_stress"], r
    assert r["max_rel_Lz_drift"] <= ROTATION_LZ_PER_TURN, r
    with h5py.File(r["snapshots"][-1]) as f:
        assert f["deviatoric_stress"].shape == (r["n"], 9)


@pytest.mark.slow
@pytest.mark.campaign  # 10-20 min on 2 cores (1184 s in a shared run); passed 2026-12-16
def test_colliding_rings_rebound_and_separate_intact(tmp_path):
    r = run_rings(0.1, 180.0, str(tmp_path), progress=False)
    assert r["first_contact"] is not None and 12.0 < r["first_contact"] < 20.0, r
    assert r["separated"], r
    for strays, n in zip(r["stray_particles_per_ring"], r["ring_particles"]):
        assert strays <= RINGS_STRAY_FRACTION * n, r
    assert r["max_rel_energy_error"] <= RINGS_ENERGY_MAX, r
    assert 0.7 <= r["rho_range"][0] and r["rho_range"][1] <= 1.5, r  # no clumping
