"""Run configurations in TOML: schema, validation, presets (SI units).

One schema (:data:`SCHEMA`) lists every key with its default, unit and
meaning; validation walks a parsed file against it, so an unknown key or a
bad value is an error that names the key (``bodies[1].radius = -3.0: must be
positive (m)``).  :func:`preset_text` prints a preset as a complete,
commented config from the same schema, and :func:`load` reads it back to
exactly the preset's values.

Sections: ``[run]`` (times, outputs, integrator, precision, seed),
``[run.settle]`` (the automatic end criterion), ``[run.stabilisation]``
(a damped settling run of the target before the impact), ``[physics]`` (model
switches), ``[materials.NAME]`` (overrides of library materials),
``[[bodies]]`` (one table per body), ``[impact]`` (projectile geometry) and
``[reaccumulation]`` (the N-body phase of ``jaxsph impact``).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib

from jaxsph.materials import library as _materials
from jaxsph.schema import (AUTO, NUM, ConfigError, Key, auto_or_positive, check_table, choice, freeze, int_at_least,
                           is_number, nonneg, positive, record, unit_interval, vec3)

RUN = {
    "name": Key("run", "", "file-name stem of the snapshots (NAME.NNNN.h5)"),
    "end_time": Key(AUTO, "s", "end of the fragmentation phase, or \"auto\": stop once damage has settled "
                    "(see [run.settle]), at the latest at t_max", auto_or_positive, (str, int, float)),
    "t_max": Key(AUTO, "s", "latest end for end_time = \"auto\"; \"auto\" = 3600 s x R_target/50 km (OpenSPH's "
                 "default SPH phase)", auto_or_positive, (str, int, float)),
    "output_interval": Key(0.25, "s", "time between outputs (snapshot + diagnostics row)", positive, NUM),
    "output_times": Key([], "s", "extra output times (must lie within the run)", None, (list,)),
    "integrator": Key("predictor_corrector", "", "time stepper",
                      choice("predictor_corrector", "euler", "leapfrog", "heun", "bosh3", "tsit5", "dopri5")),
    "precision": Key("float64", "", "floating-point precision of the state", choice("float64", "float32")),
    "seed": Key(0, "", "jax.random seed for lattice jitter and Weibull flaws", None, (int,)),
    "max_flaws": Key(40, "", "capacity of each particle's flaw list (Benz-Asphaug N ln N deal)",
                     lambda v: None if isinstance(v, int) and v >= 1 else "must be an integer >= 1", (int,)),
    "skin": Key(0.2, "cutoff", "Verlet-list skin as a fraction of the kernel support (larger: fewer list "
                "rebuilds, more candidate pairs)", positive, NUM),
    "steps_per_report": Key(200, "", "time steps between progress lines",
                            lambda v: None if isinstance(v, int) and v >= 1 else "must be an integer >= 1", (int,)),
}

SETTLE = {
    "min_crossings": Key(5.0, "sound-crossing times 2R/c_L of the target", "earliest automatic end", positive, NUM),
    "window_crossings": Key(2.0, "sound-crossing times", "window over which damage must not change", positive, NUM),
    "tolerance": Key(1e-3, "", "largest change of the mass-weighted mean damage and of the fully damaged mass "
                     "fraction over the window", positive, NUM),
    "flow_tolerance": Key(1e-2, "", "largest relative change of the kinetic energy over the window (the ejecta "
                          "flow field is established)", positive, NUM),
}

STABILISATION = {
    "crossings": Key(0.0, "sound-crossing times 2R/c_L of the target", "length of a damped settling run of the "
                     "target alone before the impact (jaxsph.impact.hydrostatic.stabilise); 0 = none", nonneg, NUM),
    "damping": Key(4.0, "per crossing time", "velocity damping rate delta x 2R/c_L (dv/dt gains -delta v)",
                   positive, NUM),
}

PHYSICS = {
    "conventions": Key("benz_asphaug", "", "solid-body conventions (jaxsph.solids.solid.Solid.compatible); "
                       "with \"opensph\"/\"miluphcuda\" the keys courant, *_limit, damage_floor, smoothing and "
                       "av_* below are ignored: that code's preset (or the model default) applies",
                       choice("benz_asphaug", "opensph", "miluphcuda")),
    "gravity": Key("off", "", "self-gravity: \"off\" (negligible for km bodies in this phase), \"direct\" "
                   "(exact softened sum) or \"mesh\" (particle-mesh FFT, for large N)",
                   choice("off", "direct", "mesh")),
    "softening": Key(1.0, "h", "direct gravity: softening radius in smoothing lengths", positive, NUM),
    "gravity_cells": Key(64, "", "mesh gravity: grid cells per axis over the bodies' extent",
                         lambda v: None if isinstance(v, int) and v >= 8 else "must be an integer >= 8", (int,)),
    "artificial_stress": Key(False, "", "Monaghan (2000) tensile-instability correction", None, (bool,)),
    "correction": Key(False, "", "linear-consistency kernel-gradient correction of the velocity gradient",
                      None, (bool,)),
    "courant": Key(0.3, "", "Courant number (on h and the longitudinal sound speed + viscosity)", positive, NUM),
    "acceleration_limit": Key(0.25, "", "dt <= f sqrt(h/|a|); 0 = off", nonneg, NUM),
    "damage_limit": Key(0.35, "", "dt <= f (d + damage_floor)/(dd/dt) (miluphcuda's damage step, whose f is "
                        "0.7 and floor 0.01: the seed's settled M_LR is 8-17 % low with f = 0.7 or "
                        "floor 0.01, within 0.3 % of a 4x tighter rule at (0.35, 0.005), BENCHMARKS.md); "
                        "0 = off",
                        nonneg, NUM),
    "damage_floor": Key(0.005, "", "d_min of the damage step, in d = D^(1/3): the step of a particle whose "
                        "cracks start to grow is f d_min/(dd/dt) (miluphcuda's damagemin 0.01)", positive, NUM),
    "stress_limit": Key(0.0, "", "dt <= f |S|/|dS/dt| (OpenSPH's stress criterion); 0 = off", nonneg, NUM),
    "smoothing": Key("divergence", "", "h evolution: dh/dt = h/3 div v (\"divergence\"), \"density\" or \"fixed\"",
                     choice("divergence", "density", "fixed")),
    "eta": Key(1.3, "", "h = eta (m/rho)^(1/3) at the start", positive, NUM),
    "h_max_factor": Key(10.0, "", "largest h in units of the largest initial h (bounds the cell list)",
                        positive, NUM),
    "av_alpha": Key(1.0, "", "Monaghan viscosity alpha", nonneg, NUM),
    "av_beta": Key(2.0, "", "Monaghan viscosity beta", nonneg, NUM),
    "conductivity": Key(0.0, "", "alpha_u of Price (2008)'s artificial conductivity; 0 = off (the default: "
                        "on Sod it takes 3 % off L1, BENCHMARKS.md)", nonneg, NUM),
    "conductivity_signal": Key("pressure", "", "conductivity signal speed: \"pressure\" sqrt(|dP|/rho) (Price "
                               "2008) or \"velocity\" |v_ij . r_ij| (Wadsley et al. 2008, for self-gravity)",
                               choice("pressure", "velocity")),
    "damage_rate": Key("flaws", "", "crack growth of d = D^(1/3): \"flaws\" (Benz & Asphaug 1995, dd/dt = n_act^p "
                       "c_g / R_s with n_act the particle's active flaws) or \"continuum\" (the seed's Grady-Kipp "
                       "rate from the Weibull density, once the weakest flaw is active); every conventions",
                       choice("flaws", "continuum")),
    "flaw_count_exponent": Key(AUTO, "", "p of the \"flaws\" rate: 1 (Benz & Asphaug, miluphcuda), 1/3 (OpenSPH); "
                               "\"auto\" = the conventions' own (1/3 for \"opensph\", else 1)", auto_or_positive,
                               (str, int, float)),
    "damage_integration": Key("trapezoid", "", "how a predictor-corrector step integrates d = D^(1/3): "
                              "\"trapezoid\" (the mean of the two ends' rates) or \"activation\" (the flaw "
                              "count followed through the step on a strain linear in time, exact for the "
                              "\"flaws\" rate; jaxsph.solids.fracture); every conventions",
                              choice("trapezoid", "activation")),
    "strain_average_passes": Key(0, "", "flaws activate on the local strain (0, Benz & Asphaug) or on its kernel "
                                 "average applied K times (a nonlocal strain over a radius ~sqrt(K) h; "
                                 "jaxsph.solids.solid, issue 17)",
                                 lambda v: None if isinstance(v, int) and not isinstance(v, bool) and v >= 0
                                 else "must be an integer >= 0", (int,)),
    "strain_average": Key("equivalent", "", "what the nonlocal strain (strain_average_passes > 0) averages: "
                          "\"equivalent\" (the tensile part max(eps, 0), each neighbour weighted by its intact "
                          "fraction 1 - D, a weighting of this code's own, not Pijaudier-Cabot & Bazant 1987's), "
                          "\"positive\" (max(eps, 0), no weights) or \"signed\" (eps itself, the variant of the "
                          "2026-12-21 measurement)",
                          choice("equivalent", "positive", "signed")),
    "viscosity_switch": Key("none", "", "\"balsara\": Balsara (1995)'s factor |div v|/(|div v| + |curl v|) on the "
                            "viscosity (one extra pair pass per RHS); \"none\"", choice("none", "balsara")),
}

BODY = {
    "name": Key("", "", "unique body name", lambda v: None if v else "must be a non-empty string"),
    "material": Key("", "", "a library material (jaxsph materials) or one defined in [materials.NAME]",
                    lambda v: None if v else "must be a non-empty material name"),
    "shape": Key("sphere", "", "\"sphere\" (radius) or \"ellipsoid\" (semi_axes)", choice("sphere", "ellipsoid")),
    "radius": Key(None, "m", "sphere radius", positive, NUM),
    "semi_axes": Key(None, "m", "ellipsoid semi-axes [a, b, c]",
                     lambda v: vec3(v) or (None if min(v) > 0 else "must be positive"), (list,)),
    "particles": Key(None, "", "wanted particle count (the lattice gives about this many); or give spacing",
                     lambda v: None if isinstance(v, int) and v >= 1 else "must be an integer >= 1", (int,)),
    "spacing": Key(None, "m", "lattice nearest-neighbour distance; default for a projectile: the target's",
                   positive, NUM),
    "lattice": Key("hcp", "", "\"hcp\" (hexagonal close packing) or \"cubic\"", choice("hcp", "cubic")),
    "jitter": Key(0.0, "spacing", "random displacement amplitude (uniform), fraction of the spacing",
                  lambda v: None if isinstance(v, NUM) and 0 <= v < 0.5 else "must be in [0, 0.5)", NUM),
    "position": Key([0.0, 0.0, 0.0], "m", "centre (ignored for the projectile of [impact])", vec3, (list,)),
    "velocity": Key([0.0, 0.0, 0.0], "m/s", "velocity (ignored for the projectile of [impact])", vec3, (list,)),
    "spin": Key([0.0, 0.0, 0.0], "rad/s", "angular-velocity vector of a rigid rotation", vec3, (list,)),
    "hydrostatic": Key(False, "", "start in hydrostatic equilibrium under self-gravity (a sphere's overburden "
                       "pressure, densities from the EOS; needs physics.gravity)", None, (bool,)),
    "source": Key(None, "", "an HDF5 initial condition with miluphcuda's dataset names (x, v, m, rho, sml, e, "
                  "material_type; sml is miluphcuda's support, h = sml/2) or a jaxsph snapshot: the body's particles "
                  "as they are, instead of shape/radius/particles; path relative to the working directory",
                  lambda v: None if v else "must be a non-empty path", (str,)),
    "source_materials": Key(None, "", "with source: the material of each material_type of the file, in order "
                            "(default: material for every particle)",
                            lambda v: None if v and all(isinstance(n, str) and n for n in v)
                            else "must be a non-empty list of material names", (list,)),
}
SOURCE_EXCLUDES = ("radius", "semi_axes", "particles", "spacing", "jitter", "hydrostatic")

IMPACT = {
    "target": Key("target", "", "name of the target body"),
    "projectile": Key("projectile", "", "name of the projectile body"),
    "speed": Key(None, "m/s", "impact speed", positive, NUM),
    "angle": Key(None, "deg", "impact angle from the surface normal at contact (0 = head on)",
                 lambda v: None if isinstance(v, NUM) and not isinstance(v, bool) and 0 <= v < 90
                 else "must be in [0, 90) degrees", NUM),
    "clearance": Key(AUTO, "m", "gap along the path before contact; \"auto\" = 4 h (two kernel supports)",
                     auto_or_positive, (str, int, float)),
}

REACCUMULATION = {
    "end_time": Key(345600.0, "s", "length of the N-body phase after the handoff (Durda et al. 2007: about 4 days)",
                    positive, NUM),
    "output_times": Key(AUTO, "s", "output times after the handoff; \"auto\" = 10, 100, 1000, ... s and the end",
                        None, (str, list)),
    "dt_max": Key(10.0, "s", "largest time step (OpenSPH's N-body maximum)", positive, NUM),
    "accel_factor": Key(0.2, "", "dt <= f sqrt(r/|a|) (OpenSPH's acceleration criterion)", positive, NUM),
    "gravity": Key("tree", "", "\"tree\" (Barnes-Hut, quadrupoles) or \"direct\" (exact sum)",
                   choice("tree", "direct")),
    "theta": Key(0.4, "", "tree opening angle (smaller: more accurate, slower)", positive, NUM),
    "collisions": Key("merge", "", "\"merge\" (perfect merging, pkdgrav as in the seed) or \"merge_or_bounce\"",
                      choice("merge", "merge_or_bounce")),
    "merge_speed": Key(0.5, "v_esc", "merge_or_bounce (and overlaps): merge below this fraction of the mutual "
                       "escape speed (and below breakup spin)", nonneg, NUM),
    "restitution_normal": Key(0.5, "", "bounces: normal coefficient of restitution eps_n", unit_interval, NUM),
    "restitution_tangential": Key(1.0, "", "bounces: tangential coefficient of restitution eps_t", unit_interval, NUM),
    "passes": Key(4, "", "collision passes per step (simultaneous events resolved per pass)", int_at_least(1), (int,)),
    "capacity": Key(32, "", "collision candidates per body and step (doubled automatically on overflow)",
                    int_at_least(1), (int,)),
    "aside_distance": Key(AUTO, "m", "escaping bodies (outside the largest remnant's bound clump, unbound from it, "
                          "receding) farther than this from the clump's centre are set aside: they leave gravity but "
                          "keep colliding among themselves; \"auto\" = 2 x the target radius", auto_or_positive, (str, int, float)),
    "energy_tolerance": Key(1e-2, "", "warn when |E - E0| exceeds this fraction of the energy budget "
                            "(K0 + |W0| + dissipated + |absorbed|)", positive, NUM),
    "keep_intact": Key(False, "", "handoff: turn each intact fragment (friends-of-friends over particles with "
                       "damage below intact_damage) into one sphere", None, (bool,)),
    "intact_damage": Key(0.5, "", "handoff: damage D below which particles count as intact", unit_interval, NUM),
    "remove_vapour": Key(True, "", "handoff: leave out particles above the vaporisation energy (as OpenSPH); their "
                         "mass stays in M_tot", None, (bool,)),
    "vapour_energy": Key(AUTO, "J/kg", "handoff: vaporisation energy; \"auto\" = each material's Tillotson E_cv "
                         "(no removal for other EOS)", auto_or_positive, (str, int, float)),
}

MATERIAL_KEYS = _materials.MATERIAL_KEYS

# The validated config: frozen records generated from the tables above.
Settle = record("Settle", SETTLE, "[run.settle]: the end criterion of end_time = \"auto\".", module=__name__)
Stabilisation = record("Stabilisation", STABILISATION, "[run.stabilisation]: a damped settling run of the target "
                       "before the impact.", module=__name__)
Run = record("Run", RUN, "[run]: times, outputs, integrator, precision, seed.",
             tables={"settle": Settle, "stabilisation": Stabilisation}, module=__name__)
Physics = record("Physics", PHYSICS, "[physics]: the model's switches and constants.", module=__name__)
BodyConfig = record("BodyConfig", BODY, "One [[bodies]] table.", module=__name__)
ImpactConfig = record("ImpactConfig", IMPACT, "[impact]: which body hits which, how fast, at what angle.",
                      module=__name__)
Reaccumulation = record("Reaccumulation", REACCUMULATION, "[reaccumulation]: the N-body phase of "
                        "``jaxsph impact``.", module=__name__)


@dataclasses.dataclass(frozen=True)
class Config:
    """A validated run config (:func:`validate`): every key present, defaults filled in, SI units.

    ``materials`` maps a material name to its override tables (``[materials.NAME]``, the keyword
    arguments of :func:`jaxsph.materials.library.material`); ``impact`` is None without an
    ``[impact]`` section.  Change a value with :func:`dataclasses.replace` (or edit the raw dict and
    validate again)."""

    run: Run
    physics: Physics
    materials: dict
    bodies: tuple
    impact: ImpactConfig | None
    reaccumulation: Reaccumulation

    def body(self, name: str):
        """The [[bodies]] table called ``name``."""
        for b in self.bodies:
            if b.name == name:
                return b
        raise KeyError(f"no body {name!r}; bodies: {[b.name for b in self.bodies]}")

    @property
    def target(self) -> str:
        """The target's name: [impact].target, or the first body without an impact."""
        return self.impact.target if self.impact is not None else self.bodies[0].name


def validate(raw: dict) -> Config:
    """Check a parsed config against the schema; returns it typed, with every default filled in."""
    known = {"run", "physics", "materials", "bodies", "impact", "reaccumulation"}
    for k in raw:
        if k not in known:
            raise ConfigError(f"{k}: unknown section; known: {sorted(known)}")
    run_raw = dict(raw.get("run", {}))
    settle_raw = run_raw.pop("settle", {})
    stab_raw = run_raw.pop("stabilisation", {})
    cfg = {"run": check_table(run_raw, RUN, "run"), "physics": check_table(raw.get("physics", {}), PHYSICS, "physics")}
    cfg["run"]["settle"] = check_table(settle_raw, SETTLE, "run.settle")
    cfg["run"]["stabilisation"] = check_table(stab_raw, STABILISATION, "run.stabilisation")
    cfg["reaccumulation"] = check_table(raw.get("reaccumulation", {}), REACCUMULATION, "reaccumulation")
    ot = cfg["reaccumulation"]["output_times"]
    if ot != AUTO and not (isinstance(ot, list) and all(isinstance(t, NUM) and not isinstance(t, bool) and t > 0
                                                        for t in ot)):
        raise ConfigError(f"reaccumulation.output_times = {ot!r}: \"auto\" or a list of times > 0 (s)")
    for t in cfg["run"]["output_times"]:
        if not is_number(t) or t < 0:
            raise ConfigError(f"run.output_times: {t!r} is not a time >= 0 (s)")
    mats = raw.get("materials", {})
    if not isinstance(mats, dict):
        raise ConfigError("materials: must be a table of [materials.NAME] tables (overrides of a library "
                          "material, or new materials)")
    cfg["materials"] = {}
    for name, ov in mats.items():
        if not isinstance(ov, dict):
            raise ConfigError(f"materials.{name}: must be a table")
        for k in ov:
            if k not in MATERIAL_KEYS:
                raise ConfigError(f"materials.{name}.{k}: unknown key; known: {list(MATERIAL_KEYS)}")
        for k in ("eos", "strength", "fracture"):
            if k in ov and not isinstance(ov[k], dict):
                raise ConfigError(f"materials.{name}.{k} = {ov[k]!r}: must be a table")
        try:
            _materials.material(name, **ov)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        cfg["materials"][name] = ov
    bodies = raw.get("bodies", [])
    if not isinstance(bodies, list) or not bodies:
        raise ConfigError("bodies: give at least one [[bodies]] table")
    cfg["bodies"] = []
    for i, b in enumerate(bodies):
        where = f"bodies[{i}]"
        body = check_table(b, BODY, where, required=("name", "material"))
        if body["source"] is not None:
            given = [k for k in SOURCE_EXCLUDES + ("shape", "lattice") if k in b]
            if given:
                raise ConfigError(f"{where}: source = {body['source']!r} gives the particles; {given} do not apply")
            names_ = body["source_materials"] or [body["material"]]
            for n in names_:
                if n not in _materials.available() and n not in cfg["materials"]:
                    raise ConfigError(f"{where}.source_materials: unknown material {n!r}; available: "
                                      f"{_materials.available()} and {sorted(cfg['materials'])}")
            cfg["bodies"].append(body)
            continue
        if body["source_materials"] is not None:
            raise ConfigError(f"{where}.source_materials applies to a body with source = \"file.h5\"")
        if body["shape"] == "sphere" and (body["radius"] is None or body["semi_axes"] is not None):
            raise ConfigError(f"{where}: a sphere needs radius (m) and no semi_axes")
        if body["shape"] == "ellipsoid" and (body["semi_axes"] is None or body["radius"] is not None):
            raise ConfigError(f"{where}: an ellipsoid needs semi_axes (m) and no radius")
        if body["particles"] is not None and body["spacing"] is not None:
            raise ConfigError(f"{where}: give particles or spacing, not both")
        if body["hydrostatic"] and body["shape"] != "sphere":
            raise ConfigError(f"{where}.hydrostatic = true: the overburden profile is a sphere's (shape = "
                              f"{body['shape']!r})")
        if body["hydrostatic"] and cfg["physics"]["gravity"] == "off":
            raise ConfigError(f"{where}.hydrostatic = true needs self-gravity: physics.gravity = \"off\" would "
                              f"let the overburden pressure blow the body apart")
        if body["material"] not in _materials.available() and body["material"] not in cfg["materials"]:
            raise ConfigError(f"{where}.material = {body['material']!r}: unknown material; available: "
                              f"{_materials.available()} and the config's [materials.NAME] tables "
                              f"{sorted(cfg['materials'])}")
        cfg["bodies"].append(body)
    names = [b["name"] for b in cfg["bodies"]]
    if len(set(names)) != len(names):
        raise ConfigError(f"bodies: names must be unique, got {names}")
    cfg["impact"] = None
    if "impact" in raw:
        imp = check_table(raw["impact"], IMPACT, "impact", required=("speed", "angle"))
        for role in ("target", "projectile"):
            if imp[role] not in names:
                raise ConfigError(f"impact.{role} = {imp[role]!r}: no body of that name; bodies: {names}")
            if cfg["bodies"][names.index(imp[role])]["source"] is not None:
                raise ConfigError(f"impact.{role} = {imp[role]!r}: a body read from a source file keeps its "
                                  f"own positions and velocities; [impact] places generated bodies only")
        if imp["target"] == imp["projectile"]:
            raise ConfigError("impact: target and projectile must be different bodies")
        cfg["impact"] = imp
    for i, b in enumerate(cfg["bodies"]):
        is_proj = cfg["impact"] is not None and b["name"] == cfg["impact"]["projectile"]
        if b["particles"] is None and b["spacing"] is None and not is_proj and b["source"] is None:
            raise ConfigError(f"bodies[{i}]: give particles or spacing")
    target = cfg["impact"]["target"] if cfg["impact"] is not None else names[0]
    spin = cfg["bodies"][names.index(target)]["spin"]
    if cfg["run"]["stabilisation"]["crossings"] > 0 and any(w != 0 for w in spin):
        raise ConfigError(f"run.stabilisation.crossings = {cfg['run']['stabilisation']['crossings']!r}: the damping "
                          f"would stop the spin {spin} rad/s of {target!r}; settle a spinning body without it")
    ph = cfg["physics"]
    if ph["damage_integration"] == "activation" and ph["damage_rate"] != "flaws":
        raise ConfigError(f"physics.damage_integration = \"activation\" follows the flaw count of damage_rate = "
                          f"\"flaws\"; with physics.damage_rate = {ph['damage_rate']!r} use \"trapezoid\"")
    if ph["damage_integration"] == "activation" and cfg["run"]["integrator"] != "predictor_corrector":
        raise ConfigError(f"physics.damage_integration = \"activation\" refines the predictor-corrector's "
                          f"corrector; run.integrator = {cfg['run']['integrator']!r} has none (use \"trapezoid\")")
    run = cfg["run"]
    return Config(run=freeze(Run, {k: run[k] for k in RUN}, settle=freeze(Settle, run["settle"]),
                             stabilisation=freeze(Stabilisation, run["stabilisation"])),
                  physics=freeze(Physics, cfg["physics"]), materials=cfg["materials"],
                  bodies=tuple(freeze(BodyConfig, b) for b in cfg["bodies"]),
                  impact=None if cfg["impact"] is None else freeze(ImpactConfig, cfg["impact"]),
                  reaccumulation=freeze(Reaccumulation, cfg["reaccumulation"]))


def with_nbody_end_time(cfg: Config, end_time: float | None) -> Config:
    """``cfg`` with [reaccumulation] end_time set (the command line's --nbody-end-time); None leaves it."""
    if end_time is None:
        return cfg
    if not (is_number(end_time) and math.isfinite(end_time) and end_time > 0):
        raise ConfigError(f"--nbody-end-time = {end_time!r}: must be > 0 (s)")
    return dataclasses.replace(cfg, reaccumulation=dataclasses.replace(cfg.reaccumulation, end_time=float(end_time)))


def nbody_defaults() -> Config:
    """A config of the N-body phase alone, every [run] and [reaccumulation] key at its default and no
    bodies (for an N-body start from a file that records no config: a pkdgrav .ss file)."""
    run = check_table({}, RUN, "run")
    return Config(run=freeze(Run, run, settle=freeze(Settle, check_table({}, SETTLE, "run.settle")),
                             stabilisation=freeze(Stabilisation, check_table({}, STABILISATION, "run.stabilisation"))),
                  physics=freeze(Physics, check_table({}, PHYSICS, "physics")), materials={}, bodies=(),
                  impact=None, reaccumulation=freeze(Reaccumulation, check_table({}, REACCUMULATION, "reaccumulation")))


def loads(text: str) -> Config:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config is not valid TOML: {e}") from None
    return validate(raw)


def load(path: str) -> tuple[Config, str]:
    """(validated config, its text)."""
    with open(path, encoding="utf-8") as f:
        text = f.read()
    try:
        return loads(text), text
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


# -- presets --------------------------------------------------------------------------------

PRESETS = {
    "seed-1km": {
        "doc": "The seed's case: D = 1 km basalt target, d = 74 m basalt projectile, 5 km/s, 45 deg "
               "(Q/Q*_D = 9.837 with the Benz & Asphaug 1999 basalt law)",
        "run": {"name": "seed-1km"},
        "bodies": [{"name": "target", "material": "basalt", "radius": 500.0, "particles": 20000},
                   {"name": "projectile", "material": "basalt", "radius": 37.0}],
        "impact": {"target": "target", "projectile": "projectile", "speed": 5000.0, "angle": 45.0},
        "reaccumulation": {"end_time": 86400.0},
    },
    "qstar-1km": {
        "doc": "The seed's target and geometry with a d = 34.6 m projectile of 30 particles (at the target's "
               "spacing it would be one): Q/Q*_D = 1.01 with the Benz & Asphaug 1999 basalt law (where the model "
               "stands against the catastrophic threshold); the fragmentation phase ends by 2.5 s",
        "run": {"name": "qstar-1km", "t_max": 2.5},
        "bodies": [{"name": "target", "material": "basalt", "radius": 500.0, "particles": 20000},
                   {"name": "projectile", "material": "basalt", "radius": 17.3, "particles": 30}],
        "impact": {"target": "target", "projectile": "projectile", "speed": 5000.0, "angle": 45.0},
        "reaccumulation": {"end_time": 86400.0},
    },
    "lab-nakamura": {
        "doc": "Nakamura & Fujiwara (1991)'s laboratory shot: a D = 6 cm basalt sphere hit by a 0.2 g polymer "
               "sphere (r = 3.43 mm; Lucite/PMMA, the stand-in Spheral and miluphcuda use for the nylon projectile) "
               "at 3.2 km/s, 30 deg from the normal; basalt with Benz & Asphaug (1994)'s Weibull fit to this "
               "experiment (k = 5e34 m^-3, m = 8.5, fitted at 0.5 mm spacing: here ~2 mm, so not converged); "
               "60 us of fragmentation, no gravity",
        "run": {"name": "lab-nakamura", "end_time": 6.0e-5, "output_interval": 1.0e-5},
        "materials": {"basalt": {"fracture": {"set": "ba94_nakamura"}}},
        "bodies": [{"name": "target", "material": "basalt", "radius": 0.03, "particles": 20000},
                   {"name": "projectile", "material": "pmma", "radius": 0.00343}],
        "impact": {"target": "target", "projectile": "projectile", "speed": 3200.0, "angle": 30.0},
    },
    "seed-100km": {
        "doc": "The seed's D = 100 km comparison: Durda et al. (2007) run Basalt_5_45_1.0 (D = 100 km basalt "
               "target, d = 46.4 km projectile, 5 km/s, 45 deg; Q/Q*_D = 7.2), self-gravity on (mesh); both "
               "bodies start in hydrostatic equilibrium (overburden 2.5 MPa at the target's centre) and the "
               "target is settled for two sound-crossing times before the impact",
        "run": {"name": "seed-100km", "stabilisation": {"crossings": 2.0}},
        "physics": {"gravity": "mesh"},
        "bodies": [{"name": "target", "material": "basalt", "radius": 50000.0, "particles": 20000,
                    "hydrostatic": True},
                   {"name": "projectile", "material": "basalt", "radius": 23210.0, "hydrostatic": True}],
        "impact": {"target": "target", "projectile": "projectile", "speed": 5000.0, "angle": 45.0},
    },
}


def preset(name: str, particles: int | None = None) -> dict:
    """The raw (unvalidated) preset dict; ``particles`` overrides the target's count."""
    if name not in PRESETS:
        raise ConfigError(f"preset {name!r} is unknown; available: {sorted(PRESETS)}")
    p = copy.deepcopy(PRESETS[name])
    p.pop("doc")
    if particles is not None:
        if particles < 1:
            raise ConfigError(f"--particles = {particles}: must be >= 1")
        p["bodies"][0]["particles"] = int(particles)
    return p


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(a) for a in v) + "]"
    return str(v)


def _table_lines(values: dict, schema: dict, skip_none: bool) -> list[str]:
    lines = []
    for k, spec in schema.items():
        v = values.get(k, spec.default)
        unit = f" [{spec.unit}]" if spec.unit else ""
        default = "" if spec.default is None else f" (default {_fmt(spec.default)})"
        if v is None:
            if not skip_none:
                lines.append(f"# {k} ={unit} {spec.doc}")
            continue
        lines.append(f"{k} = {_fmt(v)}  #{unit} {spec.doc}{default}")
    return lines


def to_text(raw: dict, title: str = "") -> str:
    """A complete, commented TOML text of ``raw`` (every key with unit and default)."""
    out = ["# jaxsph run configuration. SI units; every key is listed with its unit and default.",
           "# Run it with:  jaxsph run THIS_FILE.toml --out DIR"]
    if title:
        out.append(f"# {title}")
    run = dict(raw.get("run", {}))
    settle = run.pop("settle", {})
    stab = run.pop("stabilisation", {})
    out += ["", "[run]"] + _table_lines(run, RUN, False)
    out += ["", "[run.settle]  # the end criterion of end_time = \"auto\""] + _table_lines(settle, SETTLE, False)
    out += ["", "[run.stabilisation]  # settling the target before the impact (self-gravitating bodies)"]
    out += _table_lines(stab, STABILISATION, False)
    out += ["", "[physics]"] + _table_lines(raw.get("physics", {}), PHYSICS, False)
    out += ["", "# Materials: overrides of a library entry, e.g.:", "# [materials.basalt]",
            "# strength = { yield_stress = 3.5e9 }   # Pa", "# fracture = { set = \"ba99\" }  # or weibull_k [m^-3], "
            "weibull_m",
            "# or a new material, from a library entry (based_on) or from scratch (rho0 + eos with its kind):",
            "# [materials.weak_basalt]", "# based_on = \"basalt\"", "# yield_model = \"collins\"   # or \"von_mises\", "
            "\"elastic\"", "# strength = { cohesion = 1e7, friction_intact = 1.2, friction_damaged = 0.6 }",
            "# [materials.glass]", "# rho0 = 2500.0", "# eos = { kind = \"murnaghan\", rho0 = 2500.0, "
            "bulk_modulus = 4e10 }", "# strength = { shear_modulus = 3e10, bulk_modulus = 4e10, yield_stress = 5e9 }"]
    for name, ov in raw.get("materials", {}).items():
        out += ["", f"[materials.{name}]"]
        for k, v in ov.items():
            if isinstance(v, dict):
                out.append(f"{k} = {{ " + ", ".join(f"{a} = {_fmt(b)}" for a, b in v.items()) + " }")
            else:
                out.append(f"{k} = {_fmt(v)}")
    for b in raw.get("bodies", []):
        out += ["", "[[bodies]]"] + _table_lines(b, BODY, True)
    if raw.get("impact"):
        out += ["", "[impact]"] + _table_lines(raw["impact"], IMPACT, False)
    out += ["", "[reaccumulation]  # the N-body phase of `jaxsph impact` (times after the handoff)"]
    out += _table_lines(raw.get("reaccumulation", {}), REACCUMULATION, False)
    return "\n".join(out) + "\n"


def preset_text(name: str, particles: int | None = None) -> str:
    return to_text(preset(name, particles), PRESETS[name]["doc"] if name in PRESETS else "")
