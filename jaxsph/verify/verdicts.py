"""Pass/fail verdicts of the verification problems: each compares a run's result (the dict the ``run_*``
function of :mod:`jaxsph.verify` returns) with the exact or similarity solution under a stated tolerance
and returns ``(ok, lines)``, the lines being the report ``jaxsph verify`` prints.  The tolerances are those
of tests/test_verification*.py, where the reasoning behind each figure is stated."""

from __future__ import annotations

SOD_L1_MAX = 0.05  # L1 density error over -0.4 < x < 0.4 at t = 0.2, at the default dx = 1/80
SOD_DX = 1 / 80  # the tolerance applies at this resolution or finer
SEDOV_FRONT_MAX = 0.05  # relative shock-radius error
ROD_SPEED_MAX = 0.03  # relative error of the P-wave speed
ROTATION_LZ_PER_TURN = 1e-5  # relative angular-momentum drift per turn (measured 3.4e-7)
RINGS_ENERGY_MAX = 1e-3  # relative total-energy error over the run
RINGS_STRAY_FRACTION = 0.01  # particles torn off a ring at the contact, as a fraction of the ring


def _word(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def sod(r: dict, dx: float) -> tuple[bool, list[str]]:
    ok = r["L1_density"] <= SOD_L1_MAX or dx > SOD_DX
    return ok, [f"Sod: {r['n']} particles, {r['steps']} steps, {r['wall_s']:.1f} s wall",
                f"  L1(density) over -0.4 < x < 0.4 at t = 0.2: {r['L1_density']:.5f} "
                f"(tolerance {SOD_L1_MAX} at dx <= 1/80) -> {_word(ok)}"]


def sedov(r: dict) -> tuple[bool, list[str]]:
    ok = abs(r["rel_error_front"]) <= SEDOV_FRONT_MAX
    return ok, [f"Sedov: {r['n']} particles, {r['steps']} steps, {r['wall_s']:.1f} s wall",
                f"  shock radius at t = {r['t']}: measured {r['R_front']:.4f}, similarity solution "
                f"{r['R_exact']:.4f} (xi0 = {r['xi0']:.5f}), relative error {r['rel_error_front']:+.3%} "
                f"(tolerance {SEDOV_FRONT_MAX:.0%}) -> {_word(ok)}",
                f"  density peak at r = {r['R_peak']:.4f} ({r['rel_error_peak']:+.2%}), "
                f"peak density {r['peak_density']:.2f} (exact jump 4)"]


def rod(r: dict) -> tuple[bool, list[str]]:
    ok = abs(r["rel_error"]) <= ROD_SPEED_MAX
    return ok, [f"Rod: {r['n']} particles, {r['steps']} steps, {r['wall_s']:.1f} s wall",
                f"  P-wave speed {r['c_measured']:.5f}, exact sqrt((K + 4mu/3)/rho0) = {r['c_exact']:.5f}: "
                f"{r['rel_error']:+.2%} (tolerance {ROD_SPEED_MAX:.0%}) -> {_word(ok)}"]


def rotation(r: dict, turns: float) -> tuple[bool, list[str]]:
    bound = ROTATION_LZ_PER_TURN * turns
    ok = r["max_rel_Lz_drift"] <= bound and r["max_abs_S"] <= r["centrifugal_stress"]
    return ok, [f"Rotation: {r['n']} particles, {turns:g} turns, {r['steps']} steps, {r['wall_s']:.1f} s wall",
                f"  |L_z/L_z(0) - 1| <= {r['max_rel_Lz_drift']:.2e} (bound {bound:.1e}); max |S| = "
                f"{r['max_abs_S']:.3e} (bound rho omega^2 R^2 = {r['centrifugal_stress']:.3e}) -> {_word(ok)}"]


def bar(r: dict) -> tuple[bool, list[str]]:
    """Fracture's invariants: no damage before the weakest flaw's threshold or without an active flaw, D never
    decreases, some material fails completely and fully damaged material carries no tension."""
    ok = (r["damage_before_threshold"] == 0 and r["damaged_without_active_flaw"] == 0
          and r["damage_decreases"] == 0 and r["fully_damaged"] > 0 and r["max_tension_fully_damaged"] <= 1e-12)
    return ok, [f"Bar: {r['n']} particles, {r['steps']} steps, {r['wall_s']:.1f} s wall; weakest flaw at strain "
                f"{r['weakest_threshold']:.2e}",
                f"  {r['fully_damaged']} particles fully damaged, mean D {r['mean_damage']:.3f}; damage before the "
                f"weakest threshold: {r['damage_before_threshold']}; damaged without an active flaw: "
                f"{r['damaged_without_active_flaw']}; decreases of D: {r['damage_decreases']}; largest tension in "
                f"fully damaged material: {r['max_tension_fully_damaged']} -> {_word(ok)}"]


def rings(r: dict) -> tuple[bool, list[str]]:
    intact = all(s <= RINGS_STRAY_FRACTION * n for s, n in zip(r["stray_particles_per_ring"], r["ring_particles"]))
    ok = r["separated"] and intact and r["max_rel_energy_error"] <= RINGS_ENERGY_MAX
    return ok, [f"Rings: {r['n']} particles ({'2-D' if r['dim'] == 2 else 'z-periodic slab'}), {r['steps']} steps, "
                f"{r['wall_s']:.1f} s wall",
                f"  first contact at t = {r['first_contact']}; at the end the rings are "
                f"{r['gap_between_rings_final']:.3f} apart (kernel support {r['support']:.3f}) and recede at "
                f"{r['receding_speed_final']:+.4f} (approach {2 * r['initial_vx_left_ring']:.4f})",
                f"  particles outside each ring's main body: {r['stray_particles_per_ring']} of "
                f"{r['ring_particles']} (tolerance {RINGS_STRAY_FRACTION:.0%}); density range {r['rho_range'][0]:.3f} "
                f".. {r['rho_range'][1]:.3f}; |E/E0 - 1| <= {r['max_rel_energy_error']:.2e} "
                f"(tolerance {RINGS_ENERGY_MAX:.0e}) -> {_word(ok)}"]
