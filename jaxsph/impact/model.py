"""From a validated config to the pieces of a run: the material set, the bodies and the impact geometry,
the solid-body model with every physics option of ``[physics]``, the time stepper of ``run.integrator``,
and the run's plan (end time, output times, the target's sound-crossing time, the impact energetics).
Both uses of the engine build from here: the production run (:mod:`jaxsph.impact.runner`) and the
differentiable experiment (:mod:`jaxsph.fit.experiment`)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxsph import gravity as _gravity
from jaxsph import io
from jaxsph.impact import config as _config
from jaxsph.impact.config import Config
from jaxsph.impact.hydrostatic import stabilise
from jaxsph.impact.scenario import Body, Impact, Scene, build
from jaxsph.kernels import CubicSpline
from jaxsph.materials.library import MaterialSet, material
from jaxsph.post import energetics
from jaxsph.schema import AUTO
from jaxsph.solids.solid import Solid
from jaxsph.state import ParticleState
from jaxsph.sph.integrate import Stepper, make_stepper
from jaxsph.sph.equations import (ArtificialConductivity, ArtificialStress, BalsaraSwitch, MonaghanViscosity,
                                  TimeStepCriteria)


def materials_of(cfg: Config) -> MaterialSet:
    names = []
    for b in cfg.bodies:
        for n in (b.material, *(b.source_materials or ())):
            if n not in names:
                names.append(n)
    return MaterialSet(tuple(material(n, **cfg.materials.get(n, {})) for n in names))


def bodies_of(cfg: Config) -> tuple[list[Body], Impact | None]:
    imp = cfg.impact
    bodies = []
    for b in cfg.bodies:
        if b.source is not None:
            bodies.append(Body.from_source(b.name, b.material, b.source, b.source_materials,
                                           offset=tuple(b.position), velocity=tuple(b.velocity), spin=tuple(b.spin)))
            continue
        radius = b.radius if b.shape == "sphere" else None
        axes = tuple(b.semi_axes) if b.shape == "ellipsoid" else None
        bodies.append(Body(name=b.name, material=b.material, radius=radius, semi_axes=axes,
                           particles=b.particles, spacing=b.spacing, lattice=b.lattice, jitter=b.jitter,
                           position=tuple(b.position), velocity=tuple(b.velocity), spin=tuple(b.spin),
                           hydrostatic=b.hydrostatic))
    impact = None
    if imp is not None:
        names = [b.name for b in bodies]
        t = bodies[names.index(imp.target)]
        k = names.index(imp.projectile)
        if bodies[k].particles is None and bodies[k].spacing is None:
            bodies[k] = dataclasses.replace(bodies[k], spacing=t.lattice_spacing())
        impact = Impact(imp.target, imp.projectile, float(imp.speed), float(imp.angle),
                        None if imp.clearance == _config.AUTO else float(imp.clearance))
    return bodies, impact


def model_of(cfg: Config, materials: MaterialSet, h0_max: float) -> Solid:
    ph = cfg.physics
    lim = lambda v: None if v == 0 else float(v)
    grav_kw = {"direct": {"softening": ph.softening}, "mesh": {"cells": ph.gravity_cells}}
    kw = dict(gravity=_gravity.make_gravity(ph.gravity, **grav_kw.get(ph.gravity, {})),
              correction=ph.correction, eta=ph.eta, h_max=ph.h_max_factor * h0_max)
    if ph.conductivity > 0:
        kw["conductivity"] = ArtificialConductivity(alpha=float(ph.conductivity), signal=ph.conductivity_signal)
    if ph.viscosity_switch == "balsara":
        kw["viscosity_switch"] = BalsaraSwitch()
    if ph.artificial_stress:
        kw["artificial_stress"] = ArtificialStress(kernel=CubicSpline(), epsilon=0.3, n=4.0, eta=ph.eta)
    if ph.conventions == "benz_asphaug":
        # the other conventions bring their own viscosity, smoothing and time-step constants
        kw.update(viscosity=MonaghanViscosity(alpha=ph.av_alpha, beta=ph.av_beta), smoothing=ph.smoothing,
                  timestep=TimeStepCriteria(courant=ph.courant, acceleration=lim(ph.acceleration_limit),
                                            damage=lim(ph.damage_limit),
                                            damage_min=float(ph.damage_floor), stress=lim(ph.stress_limit)))
    model = Solid.compatible(ph.conventions, materials, **kw)
    if model.fracture is not None:
        growth = {"rate": ph.damage_rate, "integration": ph.damage_integration}
        if ph.flaw_count_exponent != AUTO:
            growth["count_exponent"] = float(ph.flaw_count_exponent)
        model = dataclasses.replace(model, fracture=dataclasses.replace(model.fracture, **growth),
                                    strain_average_passes=int(ph.strain_average_passes),
                                    strain_average=ph.strain_average)
    return model


def stepper_of(cfg: Config) -> Stepper:
    """The time stepper of ``run.integrator``."""
    return make_stepper(cfg.run.integrator)


def crossing_time(body: Body, mat) -> float:
    """2R / c_L of a body [s], c_L = sqrt((K + 4 mu/3)/rho0)."""
    K = mat.strength.get("bulk_modulus", 0.0)
    mu = mat.strength.get("shear_modulus", 0.0)
    if K > 0:
        c = math.sqrt((K + 4.0 * mu / 3.0) / mat.rho0)
    else:  # no elastic moduli: the EOS's own sound speed at rest (any EOS kind)
        _, c0 = mat.eos.pressure_and_sound_speed(np.asarray(float(mat.rho0)), np.asarray(0.0))
        c = math.sqrt(float(c0) ** 2 + 4.0 * mu / (3.0 * mat.rho0))
    return 2.0 * body.equivalent_radius / c


@dataclasses.dataclass
class Plan:
    """Everything derived from the config before any compute."""

    cfg: Config
    text: str
    materials: MaterialSet
    bodies: list
    impact: Impact | None
    t_end: float          # the latest end (end_time, or t_max for "auto")
    auto: bool
    output_times: list
    crossing: float
    energetics: dict | None


def plan(cfg: Config, text: str) -> Plan:
    mats = materials_of(cfg)
    bodies, impact = bodies_of(cfg)
    for i, b in enumerate(bodies):
        b.check(f"bodies[{i}]")
    names = [b.name for b in bodies]
    main = bodies[names.index(impact.target)] if impact else bodies[0]
    main_mat = mats.materials[[m.name for m in mats.materials].index(main.material)]
    run = cfg.run
    auto = run.end_time == _config.AUTO
    t_max = 3600.0 * main.equivalent_radius / 50e3 if run.t_max == _config.AUTO else float(run.t_max)
    t_end = t_max if auto else float(run.end_time)
    bad = [t for t in run.output_times if t > t_end]
    if bad:
        raise _config.ConfigError(f"run.output_times = {bad}: outside the run [0, {t_end:g}] s")
    dt_out = float(run.output_interval)
    k = int(math.floor(t_end / dt_out * (1 + 1e-12)))
    outs = sorted({round(i * dt_out, 12) for i in range(1, k + 1)} | {float(t) for t in run.output_times if t > 0}
                  | {t_end})
    en = None
    if impact is not None:
        proj = bodies[names.index(impact.projectile)]
        rho_p = mats.materials[[m.name for m in mats.materials].index(proj.material)].rho0
        en = energetics.summary(rho_p * proj.volume, main_mat.rho0 * main.volume, impact.speed, main.equivalent_radius,
                                main_mat.rho0, main.material, impact.angle)
    return Plan(cfg, text, mats, bodies, impact, t_end, auto, outs, crossing_time(main, main_mat), en)


def scene_of(cfg: Config, p: Plan, *, dtype=None, com_frame: bool = True) -> Scene:
    """The run's initial particles, as laid out (before any stabilisation): the plan's bodies and impact
    with the run's seed, eta, flaw capacity and precision (``dtype`` overrides it)."""
    if dtype is None:
        dtype = np.float64 if cfg.run.precision == "float64" else np.float32
    return build(p.bodies, p.materials, jax.random.key(cfg.run.seed), impact=p.impact, eta=cfg.physics.eta,
                 max_flaws=cfg.run.max_flaws, dtype=dtype, com_frame=com_frame)


def stabilised_target(cfg: Config, p: Plan, scene, log) -> tuple[ParticleState, dict]:
    """The scene's state with its target settled by ``hydrostatic.stabilise`` for
    ``run.stabilisation.crossings`` sound-crossing times (alone, in its own rest frame); positions,
    densities, energies, h and stress come back, the velocities stay the scene's (its centre-of-mass
    motion), damage and flaws stay unset.  Returns its cost and residual speeds too.  The production
    run and the experiment both start from it."""
    st = cfg.run.stabilisation
    names = [b.name for b in scene.bodies]
    k = names.index(p.impact.target) if p.impact else 0
    idx = np.flatnonzero(scene.body == k)
    sub = jax.tree_util.tree_map(lambda a: a[idx] if getattr(a, "ndim", 0) and a.shape[0] == scene.state.n else a,
                                 scene.state)
    sub = dataclasses.replace(sub, v=jnp.zeros_like(sub.v))
    model = model_of(cfg, p.materials, float(np.max(np.asarray(scene.state.h))))
    duration = st.crossings * p.crossing
    log(f"stabilisation of {names[k]!r} ({len(idx)} particles): {duration:.4g} s ({st.crossings:g} crossing "
        f"times), damping {st.damping / p.crossing:.4g} /s")
    s = stabilise(model, stepper_of(cfg), sub, duration, st.damping / p.crossing,
                  radius=scene.bodies[k].equivalent_radius, skin=cfg.run.skin, progress=False)
    put = lambda full, part: jnp.asarray(full).at[idx].set(part)
    state = dataclasses.replace(scene.state, x=put(scene.state.x, s.state.x), rho=put(scene.state.rho, s.state.rho),
                                u=put(scene.state.u, s.state.u), h=put(scene.state.h, s.state.h),
                                S=None if scene.state.S is None else put(scene.state.S, s.state.S))
    info = {"duration_s": duration, "damping_per_s": st.damping / p.crossing, "steps": s.steps,
            "wall_s": s.wall, "residual_rms_speed_m_s": s.rms_speed, "residual_max_speed_m_s": s.max_speed,
            "free_fall_speed_m_s": s.free_fall_speed}
    log(f"stabilisation done: {s.steps} steps, {s.wall:.1f} s wall; residual speeds rms {s.rms_speed:.3g} m/s, "
        f"max {s.max_speed:.3g} m/s (free-fall scale sqrt(GM/R) = {s.free_fall_speed:.3g} m/s), then set to rest")
    return state, info


def post_inputs(cfg: Config) -> dict:
    """What the analysis (:mod:`jaxsph.post.analysis`) and the handoff (:mod:`jaxsph.nbody.handoff`) need to
    know of a run beyond its snapshots, as keyword arguments: the ``materials`` (reference densities
    rho0 and vaporisation energies per ``material_type``), the config's ``eta`` (h0 = eta (m/rho0)^(1/3),
    the friends-of-friends linking length) and the ``target`` body's name."""
    return {"materials": materials_of(cfg), "eta": float(cfg.physics.eta), "target": cfg.target}


def run_inputs(out_dir: str) -> dict:
    """:func:`post_inputs` of the run in ``out_dir`` (from the config its last snapshot carries)."""
    snaps = io.snapshots(out_dir)
    if not snaps:
        raise FileNotFoundError(f"{out_dir!r}: no snapshots (NAME.NNNN.h5) to analyse")
    path, (_, attrs), _ = io.last_readable(snaps)
    return _inputs_of(path, attrs)


def snapshot_inputs(path: str) -> dict:
    """:func:`post_inputs` of the config that the snapshot at ``path`` carries (its ``config`` attribute)."""
    return _inputs_of(path, io.read_arrays(path)[1])


def _inputs_of(path: str, attrs: dict) -> dict:
    if not attrs.get("config"):
        raise ValueError(f"{path}: the snapshot has no config attribute; pass materials and eta explicitly")
    return post_inputs(_config.loads(attrs["config"]))
