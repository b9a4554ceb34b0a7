"""Materials: an equation of state plus (for solids) strength and flaw parameters.

The library lives in ``jaxsph/materials/data/materials.toml`` (SI units, with sources).
``material("basalt", eos={"A": 2.0e10})`` returns the library entry with
overrides; ``material("weak_basalt", based_on="basalt", strength={...})``
starts a new material from a library entry; a name that is not in the
library with ``rho0`` and an ``eos`` table holding its ``kind`` defines a new
material completely.  A TOML config's ``[materials.NAME]`` table takes the
same keys (``based_on``, ``rho0``, ``eos``, ``strength``, ``fracture``,
``yield_model``).  Unknown names and keys are errors that name the key.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.resources
import tomllib
from typing import Any, Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from jaxsph.materials.eos import EOS_KINDS, EquationOfState

YIELD_MODELS = ("elastic", "von_mises", "collins")  # the yield models of jaxsph.solids.rheology, by name


def yield_code(name: str) -> int:
    """The integer a yield model is carried as per particle (index in YIELD_MODELS)."""
    return YIELD_MODELS.index(name)


STRENGTH_KEYS = ("shear_modulus", "bulk_modulus", "yield_stress", "melt_energy", "cohesion",
                 "friction_intact", "friction_damaged")
FRACTURE_KEYS = ("weibull_k", "weibull_m")


class Material(eqx.Module):
    """One material.  ``rho0`` is the reference density (kg m^-3) used for
    initial conditions and for sphere radii at the N-body handoff.
    ``yield_model``: "von_mises" (default), "collins" (needs yield_stress =
    Y_M, cohesion, friction_intact, friction_damaged) or "elastic"."""

    name: str = eqx.field(static=True)
    eos: EquationOfState
    rho0: float | Float[Array, ""]
    strength: dict = eqx.field(default_factory=dict)
    fracture: dict = eqx.field(default_factory=dict)
    yield_model: str = eqx.field(static=True, default="von_mises")


# (key, test, requirement) for strength and fracture parameters; checked eagerly
_RULES = {
    "shear_modulus": (lambda v: v > 0, "must be > 0"),
    "bulk_modulus": (lambda v: v > 0, "must be > 0"),
    "yield_stress": (lambda v: v >= 0, "must be >= 0"),
    "melt_energy": (lambda v: v > 0, "must be > 0"),
    "cohesion": (lambda v: v >= 0, "must be >= 0"),
    "friction_intact": (lambda v: v >= 0, "must be >= 0"),
    "friction_damaged": (lambda v: v >= 0, "must be >= 0"),
    "weibull_k": (lambda v: v > 0, "must be > 0 (flaws per m^3)"),
    "weibull_m": (lambda v: v > 0, "must be > 0"),
}


def check_parameters(mat: "Material") -> None:
    """Eager validation of a material's strength and fracture values (concrete
    numbers only; traced values under jit/grad are left alone) and of its
    yield model."""
    if mat.yield_model not in YIELD_MODELS:
        raise ValueError(f"materials.{mat.name}.yield_model = {mat.yield_model!r}: choose one of {list(YIELD_MODELS)}")
    if mat.yield_model == "collins":
        for key in ("yield_stress", "cohesion", "friction_intact", "friction_damaged"):
            if key not in mat.strength:
                raise ValueError(f"materials.{mat.name}.strength.{key}: required by yield_model = \"collins\" "
                                 "(Collins et al. 2004: Y_M = yield_stress, cohesion [Pa], friction_intact, "
                                 "friction_damaged)")
    for group in ("strength", "fracture"):
        for key, val in getattr(mat, group).items():
            if key not in _RULES:
                continue
            try:
                v = float(val)
            except (TypeError, jax.errors.ConcretizationTypeError):
                continue
            test, req = _RULES[key]
            if not (v == v and test(v)):
                raise ValueError(f"materials.{mat.name}.{group}.{key} = {v!r}: {req}")


class MaterialSet(eqx.Module):
    """The materials of a run; particle ``material`` ids index this tuple."""

    materials: tuple[Material, ...]

    def __check_init__(self):
        if len(self.materials) == 0:
            raise ValueError("MaterialSet needs at least one material")
        for mat in self.materials:
            check_parameters(mat)

    def per_particle(self, material_id: Int[Array, " n"], group: str, key: str, default: float, dtype):
        """A strength/fracture parameter per particle (``default`` where a material lacks it)."""
        vals = [jnp.asarray(getattr(mat, group).get(key, default), dtype) for mat in self.materials]
        if len(vals) == 1:
            return jnp.broadcast_to(vals[0], material_id.shape)
        return jnp.stack(vals)[material_id]

    def reference_densities(self) -> np.ndarray:
        """rho0 of each material [kg/m^3], indexed by material id (host array, for post-processing)."""
        return np.array([float(m.rho0) for m in self.materials])

    def vaporisation_energies(self) -> np.ndarray:
        """Each material's Tillotson complete-vaporisation energy E_cv [J/kg], inf for other EOS."""
        return np.array([float(getattr(m.eos, "E_cv", np.inf)) for m in self.materials])

    def yield_codes(self, material_id: Int[Array, " n"]):
        """Each particle's yield model as a ``rheology.YIELD_MODELS`` index."""
        codes = jnp.asarray([yield_code(m.yield_model) for m in self.materials], jnp.int32)
        return codes[material_id]

    def pressure_and_sound_speed(self, material_id: Int[Array, " n"], rho, u):
        p = jnp.zeros_like(rho)
        c = jnp.zeros_like(rho)
        for k, mat in enumerate(self.materials):
            pk, ck = mat.eos.pressure_and_sound_speed(rho, u)
            sel = material_id == k
            p = jnp.where(sel, pk, p)
            c = jnp.where(sel, ck, c)
        return p, c


@functools.lru_cache(maxsize=1)
def library() -> dict[str, Any]:
    text = importlib.resources.files("jaxsph.materials").joinpath("data/materials.toml").read_text()
    return tomllib.loads(text)


def available() -> list[str]:
    return sorted(library())


def eos_from_dict(d: Mapping[str, Any], where: str = "eos") -> EquationOfState:
    d = dict(d)
    kind = d.pop("kind", None)
    if kind not in EOS_KINDS:
        raise ValueError(f"{where}.kind = {kind!r}: unknown EOS; choose one of {sorted(EOS_KINDS)}")
    cls = EOS_KINDS[kind]
    if kind == "table":
        # a table is read from a file: {kind = "table", file = "path", c_min = 0.0};
        # a relative path is relative to the current working directory
        for key in d:
            if key not in ("file", "c_min"):
                raise ValueError(f"{where}.{key}: unknown parameter for EOS 'table'; known: ['c_min', 'file']")
        if "file" not in d:
            raise ValueError(f"{where}.file: required for EOS 'table' (path of the table file, relative to the "
                             f"current working directory)")
        if not isinstance(d["file"], str):
            raise ValueError(f"{where}.file = {d['file']!r}: must be a path string")
        c_min = d.get("c_min", 0.0)
        if isinstance(c_min, bool) or not isinstance(c_min, (int, float)) or not c_min >= 0:
            raise ValueError(f"{where}.c_min = {c_min!r}: must be a number >= 0 (m/s)")
        try:
            return cls.from_file(d["file"], c_min=float(c_min))
        except ValueError as exc:
            raise ValueError(f"{where}.file = {d['file']!r}: {exc}") from None
    fields = {f.name for f in dataclasses.fields(cls)}
    for key in d:
        if key not in fields:
            raise ValueError(f"{where}.{key}: unknown parameter for EOS {kind!r}; known: {sorted(fields)}")
    try:
        return cls(**d)
    except TypeError as exc:  # missing required parameter
        raise ValueError(f"{where}: {exc}") from None


MATERIAL_KEYS = ("based_on", "rho0", "eos", "strength", "fracture", "yield_model", "description")


def material(name: str, *, based_on: str | None = None, eos: Mapping[str, Any] | None = None,
             strength: Mapping[str, Any] | None = None, fracture: Mapping[str, Any] | None = None,
             rho0: float | None = None, yield_model: str | None = None, description: str | None = None) -> Material:
    """A material: a library entry with overrides, a new one ``based_on`` a
    library entry, or (a name not in the library) a new one defined by
    ``rho0`` and ``eos`` (with its ``kind``) and optionally ``strength``,
    ``fracture`` and ``yield_model``.  Each override dict replaces keys of the
    base; an ``eos`` with another ``kind`` than the base's replaces the base's
    EOS entirely.  ``description`` is accepted for configs and not used."""
    lib = library()
    where = f"materials.{name}"
    if based_on is not None:
        if based_on not in lib:
            raise ValueError(f"{where}.based_on = {based_on!r}: unknown material; available: {available()}")
        entry = lib[based_on]
    elif name in lib:
        entry = lib[name]
    else:
        if eos is None or "kind" not in eos or rho0 is None:
            raise ValueError(f"material {name!r} is not in the library (available: {available()}); to define a new "
                             f"material give {where}.rho0 and {where}.eos with its kind (one of "
                             f"{sorted(EOS_KINDS)}), or {where}.based_on = a library material")
        entry = {"eos": {}, "rho0": rho0}
    if rho0 is not None:
        try:
            ok = float(rho0) > 0 and float(rho0) < float("inf")
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ValueError(f"{where}.rho0 = {rho0!r}: must be a positive density (kg m^-3)")
    eos = dict(eos or {})
    # another EOS family: the base's parameters do not apply (eos_from_dict checks the new kind's keys)
    replaced = eos.get("kind", entry["eos"].get("kind")) != entry["eos"].get("kind")
    eos_d = {} if replaced else dict(entry["eos"])
    for key, val in eos.items():
        if not replaced and key not in eos_d and key != "kind":
            raise ValueError(f"{where}.eos.{key}: unknown key; known: {sorted(eos_d)}")
        eos_d[key] = val
    st = dict(entry.get("strength", {}))
    for key, val in (strength or {}).items():
        if key not in STRENGTH_KEYS:
            raise ValueError(f"{where}.strength.{key}: unknown key; known: {list(STRENGTH_KEYS)}")
        st[key] = val
    fr = {k: v for k, v in entry.get("fracture", {}).items() if k in FRACTURE_KEYS}
    sets = entry.get("fracture", {}).get("sets", {})
    fracture = dict(fracture or {})
    if "set" in fracture:
        chosen = fracture.pop("set")
        if chosen not in sets:
            raise ValueError(f"{where}.fracture.set = {chosen!r}: unknown Weibull set; available: {sorted(sets)}")
        fr.update({k: sets[chosen][k] for k in FRACTURE_KEYS})
    for key, val in fracture.items():
        if key not in FRACTURE_KEYS:
            raise ValueError(f"{where}.fracture.{key}: unknown key; known: {list(FRACTURE_KEYS) + ['set']}")
        fr[key] = val
    if fr and set(fr) != set(FRACTURE_KEYS):
        raise ValueError(f"{where}.fracture: give both weibull_k [m^-3] and weibull_m (or a set), got {sorted(fr)}")
    ym = yield_model if yield_model is not None else entry.get("yield_model", "von_mises")
    mat = Material(name=name, eos=eos_from_dict(eos_d, f"{where}.eos"),
                   rho0=float(rho0 if rho0 is not None else entry["rho0"]), strength=st, fracture=fr, yield_model=ym)
    check_parameters(mat)
    return mat


def gas(gamma: float, name: str = "ideal_gas") -> Material:
    """An ideal-gas 'material' for the hydrodynamic verification problems."""
    from jaxsph.materials.eos import IdealGas

    return Material(name=name, eos=IdealGas(gamma=gamma), rho0=1.0)


def elastic_solid(bulk_modulus: float, shear_modulus: float, rho0: float = 1.0, *, yield_stress=None,
                  melt_energy=None, weibull_k=None, weibull_m=None, name: str = "elastic") -> Material:
    """A Hookean solid with the "liquid" Murnaghan EOS P = K (rho/rho0 - 1) (n = 1),
    the material of the ring, rod and rotating-sphere tests (miluphcuda's test_cases colliding_rings,
    tensile_rod and rotating_sphere).
    Optional von Mises ``yield_stress`` and Weibull ``weibull_k`` [m^-3], ``weibull_m``."""
    from jaxsph.materials.eos import Murnaghan

    st = {"shear_modulus": shear_modulus, "bulk_modulus": bulk_modulus}
    if yield_stress is not None:
        st["yield_stress"] = yield_stress
    if melt_energy is not None:
        st["melt_energy"] = melt_energy
    fr = {}
    if (weibull_k is None) != (weibull_m is None):
        raise ValueError("elastic_solid: give both weibull_k and weibull_m, or neither")
    if weibull_k is not None:
        fr = {"weibull_k": weibull_k, "weibull_m": weibull_m}
    try:
        if not float(bulk_modulus) > 0:
            raise ValueError(f"materials.{name}.strength.bulk_modulus = {bulk_modulus!r}: must be > 0")
    except (TypeError, jax.errors.ConcretizationTypeError):
        pass
    mat = Material(name=name, eos=Murnaghan(rho0=rho0, bulk_modulus=bulk_modulus, n=1.0), rho0=rho0,
                   strength=st, fracture=fr)
    check_parameters(mat)
    return mat
