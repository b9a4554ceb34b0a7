"""SPH -> N-body handoff: the particles of a fragmentation snapshot become hard spheres.

When: at the end of the fragmentation phase, which the run's own criterion
decides (``run.end_time``; with "auto", once damage and the flow's kinetic
energy have settled over two sound-crossing times -- Durda et al.'s "ejecta
flow fields established with no further fragmentation" -- at the latest at
``run.t_max``).  The handoff snapshot is written so the N-body phase can be
rerun alone (``jaxsph reaccumulate``).

How (OpenSPH's ``equal_volume``): each active particle becomes a sphere with its
mass, position and velocity and the radius of its mass at the material's
reference density, r = (3 m / (4 pi rho0))^(1/3); spins start at zero; the
system is moved to its centre-of-mass frame.  Equal-volume spheres on a close-
packed lattice overlap by about 10 %; overlapping pairs merge only if slow
enough (see :mod:`jaxsph.nbody.collisions`), otherwise they pass through each other.

Option ``keep_intact``: each intact fragment -- a friends-of-friends group of
particles whose damage is below ``intact_damage`` (link |r| < h0_i + h0_j, h0 the initial
smoothing length) --
becomes one sphere with the fragment's mass, volume (sum of m/rho0), centre of
mass, velocity and spin (its angular momentum over its inertia tensor's mean).

Vapour (``remove_vapour``, on by default; OpenSPH's handoff removes vapour
too): particles whose specific internal energy exceeds their material's
vaporisation energy (``vapour_energy`` [J/kg] per particle; by default the
Tillotson complete-vaporisation energy E_cv of the material, none for other
EOS) are gas, not debris that can reaccumulate as solid spheres, and are left
out.  OpenSPH's threshold is higher -- its "sublimation energy", 4.87e8 J/kg
for basalt (Tillotson's E0), 27 x E_cv; ``vapour_energy = 4.87e8`` reproduces
it.  In the seed case no particle exceeds either at the handoff.  Their mass
and count are reported (``info["vapour_mass_kg"]``) and stay in the total
mass that M_LR/M_tot refers to (the colliding mass, as in Durda et al.).
"""

from __future__ import annotations

import json

import numpy as np

from jaxsph.materials.library import MaterialSet
from jaxsph.post import fragments as fr
from jaxsph import io
from jaxsph.nbody.spheres import Spheres, make_spheres, radius_from_mass, write_spheres

NEEDED = ("x", "v", "m", "material_type")


def spheres_from_arrays(arr: dict, rho0, *, keep_intact: bool = False, intact_damage: float = 0.5,
                        link: float = 1.0, vapour_energy=None, eta: float = 1.3, dtype=None) -> tuple[Spheres, dict]:
    """Spheres from snapshot arrays (``io.read_arrays``); ``rho0`` per particle [kg/m^3];
    ``vapour_energy`` per particle [J/kg] (None or inf: keep every particle)."""
    missing = [k for k in NEEDED if k not in arr]
    if keep_intact:
        missing += [k for k in ("DIM_root_of_damage_tensile",) if k not in arr]
    if missing:
        raise ValueError(f"handoff: the snapshot lacks {missing} (needs {list(NEEDED)}"
                         f"{' and DIM_root_of_damage_tensile for keep_intact' if keep_intact else ''})")
    act = arr["active"].astype(bool) if "active" in arr else np.ones(len(arr["m"]), bool)
    vapour = np.zeros_like(act)
    if vapour_energy is not None:
        if "e" not in arr:
            raise ValueError("handoff: removing vapour needs the specific internal energy 'e' in the snapshot")
        vapour = act & (np.asarray(arr["e"], np.float64) > np.broadcast_to(vapour_energy, act.shape))
    m_vapour = float(np.sum(np.asarray(arr["m"], np.float64)[vapour]))
    if vapour.any() and vapour.sum() == act.sum():
        raise ValueError(f"handoff: every one of the {int(act.sum())} particles is above the vaporisation energy; "
                         f"nothing is left to reaccumulate")
    act = act & ~vapour
    x = np.asarray(arr["x"], np.float64)[act]
    v = np.asarray(arr["v"], np.float64)[act]
    m = np.asarray(arr["m"], np.float64)[act]
    rho0 = np.broadcast_to(np.asarray(rho0, np.float64), act.shape)[act]
    if m.size == 0:
        raise ValueError("handoff: the snapshot has no active particles")
    bad = ~(m > 0) | ~np.isfinite(m)
    if bad.any():
        raise ValueError(f"handoff: particle masses must be > 0; {int(bad.sum())} are not (first: index "
                         f"{int(np.flatnonzero(act)[np.argmax(bad)])}, m = {m[np.argmax(bad)]!r})")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(v))):
        raise ValueError("handoff: non-finite positions or velocities in the snapshot")
    M = m.sum()
    X = (m[:, None] * x).sum(0) / M
    V = (m[:, None] * v).sum(0) / M
    x, v = x - X, v - V
    origin = np.flatnonzero(act)
    w = np.zeros_like(x)
    vol = m / rho0
    info = {"particles": int(act.sum()), "centre_of_mass_m": X.tolist(), "centre_of_mass_velocity_m_s": V.tolist(),
            "radius": "equal volume at rho0", "keep_intact": bool(keep_intact),
            "vapour_particles": int(vapour.sum()), "vapour_mass_kg": m_vapour}
    if keep_intact:
        # linked over the initial smoothing length (initial spacing), not the evolved sml (fragments)
        h0 = fr.initial_smoothing_length(m, rho0, eta)
        D = io.damage_of(arr)[act]
        labels = fr.friends_of_friends(x, h0, link=link, damage=D, damage_threshold=intact_damage)
        frags = fr.properties(labels, x, v, m, rho0, D)
        lab = frags.label
        k = len(frags)
        fvol = np.bincount(lab, vol, k)
        first = np.full(k, len(m))
        np.minimum.at(first, lab, np.arange(len(m)))
        x, v, m, w = frags.position, frags.velocity, frags.mass, frags.spin
        vol, origin = fvol, origin[first]
        info.update({"intact_damage": intact_damage, "fragments": int(k),
                     "multi_particle_fragments": int(np.sum(frags.particles > 1))})
    r = radius_from_mass(m, m / vol)
    info["bodies"] = int(len(m))
    return make_spheres(x, v, m, r, w, origin=origin, dtype=dtype), info


def from_snapshot(path: str, materials: MaterialSet | None = None, *, eta: float = 1.3, rho0=None,
                  keep_intact: bool = False, intact_damage: float = 0.5, remove_vapour: bool = True,
                  vapour_energy: float | None = None, dtype=None) -> tuple[Spheres, dict]:
    """Spheres from an SPH snapshot.  ``materials``: the run's material set, which gives each particle's
    rho0 (by ``material_type``) and, with ``remove_vapour``, its Tillotson E_cv; or give ``rho0`` [kg/m^3]
    and ``vapour_energy`` [J/kg] directly.  ``eta``: the run's h0 = eta (m/rho0)^(1/3) (the linking length
    of ``keep_intact``).  ``jaxsph.impact.model.snapshot_inputs(path)`` reads materials and eta from the
    config the snapshot carries.  ``remove_vapour``: leave out particles above the vaporisation energy."""
    arr, attrs = io.read_arrays(path) if _has_sph_fields(path) else (None, None)
    if arr is None:
        raise ValueError(f"handoff: {path} is not an SPH snapshot with {list(NEEDED)}")
    if materials is None and (rho0 is None or (remove_vapour and vapour_energy is None)):
        raise ValueError(f"handoff: {path}: pass the run's materials, or rho0 (kg/m^3) and vapour_energy (J/kg)")
    mid = np.asarray(arr["material_type"])
    if rho0 is None:
        rho0 = materials.reference_densities()[mid]
    e_vap = None
    if remove_vapour:
        e_vap = materials.vaporisation_energies()[mid] if vapour_energy is None else float(vapour_energy)
    s, info = spheres_from_arrays(arr, rho0, keep_intact=keep_intact, intact_damage=intact_damage,
                                  vapour_energy=e_vap, eta=eta, dtype=dtype)
    info.update({"source": str(path), "time_s": float(attrs.get("time", 0.0))})
    return s, info


def _has_sph_fields(path: str) -> bool:
    import h5py

    with h5py.File(path, "r") as f:
        missing = [k for k in NEEDED if k not in f]
    if missing:
        raise ValueError(f"handoff: the snapshot {path} lacks {missing} (needs {list(NEEDED)})")
    return True


def write(path: str, s: Spheres, info: dict, t: float, config: str = "") -> str:
    return write_spheres(path, s, t, 0, config=config, attrs={"source": info.get("source", ""),
                                                                  "handoff": json.dumps(info)})
