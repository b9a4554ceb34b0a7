"""An impact as a pure, differentiable function of its parameters.

``Experiment`` freezes everything about an impact that is discrete -- the
particles and their lattice, the Weibull flaws dealt to them, the neighbour
capacities, the fixed time step and the step count -- and leaves as inputs
the numbers a user fits or sweeps:

    material  shear_modulus [Pa], bulk_modulus [Pa], yield_stress [Pa],
              weibull_k [m^-3], weibull_m [-], tillotson_A [Pa], tillotson_B [Pa]
    impact    speed [m/s], angle [deg from the surface normal]

``Experiment.run(params)`` maps a dict of those (any subset; the rest keep
the config's values) to the state at ``end_time``.  It is jittable, vmappable
over the values and reverse-differentiable: the engine's fixed-capacity
policy (:class:`jaxsph.sph.engine.FixedSteps`: a ``lax.scan`` with two-level
checkpointing), the Weibull flaw count relaxed by ``fracture.width``.  The
model and the stepper are the ones ``jaxsph run`` builds from the same config
(:mod:`jaxsph.impact.model`), so every physics and integrator option of a run
reaches an experiment, and a config with ``[run.stabilisation]`` starts from the
target the run settles (``impact.model.stabilised_target``).

Steps.  The time step is the model's own (Courant, acceleration and damage
criteria), further capped so that no particle moves more than half of its
neighbour-list skin per step (``FixedSteps.list_limit``: a scan cannot reject
a step and redo it with a fresh list, as the adaptive policy does).  The
number of steps therefore depends on the parameters; the scan has
a fixed *capacity* (``n_steps``, sized by ``make_experiment`` with a margin),
later steps are no-ops once ``end_time`` is reached, and ``run`` reports
``shortened`` when the capacity did not suffice.  The step sizes are
differentiated as the functions of the state they are (min over particles:
kinks where the limiting particle changes).

The impact geometry is placed in JAX (``place``), as ``scenario.place_impact``
does in numpy: at first contact the centres are R_t + R_p apart, the line of
centres at ``angle`` to the velocity, the projectile backed off along its path
by the same clearance, everything in the centre-of-mass frame; so one set of
particles serves every angle and speed of an ensemble.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from jaxsph.capacity import grow_until_fits
from jaxsph.impact import config as _config
from jaxsph.impact.config import Config
from jaxsph.impact.model import model_of, plan, scene_of, stabilised_target, stepper_of
from jaxsph.sph import neighbors
from jaxsph.sph.engine import OK, NONFINITE, FixedSteps
from jaxsph.sph.simulate import simulate
from jaxsph.state import ParticleState

# name -> (group of Material, key there, unit, positive)
PARAMETERS = {
    "shear_modulus": ("strength", "shear_modulus", "Pa", True),
    "bulk_modulus": ("strength", "bulk_modulus", "Pa", True),
    "yield_stress": ("strength", "yield_stress", "Pa", True),
    "weibull_k": ("fracture", "weibull_k", "m^-3", True),
    "weibull_m": ("fracture", "weibull_m", "", True),
    "tillotson_A": ("eos", "A", "Pa", True),
    "tillotson_B": ("eos", "B", "Pa", True),
    "speed": ("impact", "speed", "m/s", True),
    "angle": ("impact", "angle", "deg", False),
}


LIST_LIMIT = 0.5  # steps move a particle by at most this fraction of its neighbour-list skin
SKIN_MIN = 0.3  # the scan's skin (fraction of the support); with LIST_LIMIT it bounds the step at 0.15 h / |v|


def check_names(names) -> None:
    bad = [n for n in names if n not in PARAMETERS]
    if bad:
        raise ValueError(f"unknown parameter name(s) {bad}; known: {sorted(PARAMETERS)}")


class Geometry(eqx.Module):
    """What ``place`` needs: particles relative to their own body's centre.

    ``rel`` [m] and ``v_spin`` [m/s] (rigid spin) per particle; ``is_projectile``;
    the target's centre and velocity; ``reach`` = R_t + R_p and ``gap`` [m] (the
    clearance along the path)."""

    rel: Float[Array, "n 3"]
    v_spin: Float[Array, "n 3"]
    m: Float[Array, " n"]
    is_projectile: Array
    target_position: Float[Array, " 3"]
    target_velocity: Float[Array, " 3"]
    reach: float
    gap: float


def place(geom: Geometry, speed, angle) -> tuple[Float[Array, "n 3"], Float[Array, "n 3"]]:
    """(x, v) of every particle for ``speed`` [m/s] and ``angle`` [deg], centre-of-mass frame."""
    phi = jnp.deg2rad(angle)
    c_t, u_t = geom.target_position, geom.target_velocity
    c_p = c_t + jnp.stack([geom.reach * jnp.cos(phi) + geom.gap, geom.reach * jnp.sin(phi), jnp.zeros_like(phi)])
    u_p = u_t + jnp.stack([-speed, jnp.zeros_like(speed), jnp.zeros_like(speed)])
    proj = geom.is_projectile[:, None]
    x = geom.rel + jnp.where(proj, c_p, c_t)
    v = geom.v_spin + jnp.where(proj, u_p, u_t)
    M = jnp.sum(geom.m)
    x = x - jnp.sum(geom.m[:, None] * x, axis=0) / M
    v = v - jnp.sum(geom.m[:, None] * v, axis=0) / M
    return x, v


def with_material(materials, index: int, values: dict):
    """``materials`` with the named material parameters of material ``index`` replaced."""
    mats = list(materials.materials)
    mat = mats[index]
    strength, fracture, eos = dict(mat.strength), dict(mat.fracture), mat.eos
    for name, val in values.items():
        group, key, _, _ = PARAMETERS[name]
        if group == "strength":
            strength[key] = val
        elif group == "fracture":
            if not fracture:
                raise ValueError(f"parameter {name!r}: material {mat.name!r} has no fracture model")
            fracture[key] = val
        elif group == "eos":
            if not hasattr(eos, key):
                raise ValueError(f"parameter {name!r}: material {mat.name!r} has a {type(eos).__name__} EOS, "
                                 f"not Tillotson")
            eos = eqx.tree_at(lambda e: getattr(e, key), eos, val)
    mats[index] = dataclasses.replace(mat, strength=strength, fracture=fracture, eos=eos)
    return dataclasses.replace(materials, materials=tuple(mats))


class Experiment(eqx.Module):
    """A frozen impact (module docstring); build it with :func:`make_experiment`."""

    model: eqx.Module
    stepper: eqx.Module
    spec: neighbors.CellListSpec = eqx.field(static=True)
    state: ParticleState
    geometry: Geometry
    material_index: int = eqx.field(static=True)
    defaults: dict  # config values of every parameter (float)
    policy: FixedSteps  # step capacity, checkpoint chunks, list limit
    end_time: float
    target_radius: float
    body: Int[Array, " n"]

    def initial_state(self, params: dict) -> tuple[eqx.Module, ParticleState]:
        """(model, state at t = 0) for ``params`` (missing names: the config's values)."""
        check_names(params)
        mat_vals = {k: v for k, v in params.items() if PARAMETERS[k][0] != "impact"}
        model = self.model
        if mat_vals:
            model = dataclasses.replace(model, materials=with_material(model.materials, self.material_index,
                                                                       mat_vals))
        dtype = self.state.x.dtype
        speed = jnp.asarray(params.get("speed", self.defaults["speed"]), dtype)
        angle = jnp.asarray(params.get("angle", self.defaults["angle"]), dtype)
        x, v = place(self.geometry, speed, angle)
        return model, dataclasses.replace(self.state, x=x, v=v)

    @property
    def n_steps(self) -> int:
        """The step capacity of the scan."""
        return self.policy.n_steps

    @property
    def chunk(self) -> int:
        """Steps per checkpointed chunk."""
        return self.policy.chunk

    def with_steps(self, n_steps: int, chunk: int | None = None) -> "Experiment":
        """The experiment with a step capacity of ``n_steps`` in chunks of ``chunk`` (default ~sqrt)."""
        return dataclasses.replace(self, policy=dataclasses.replace(self.policy, n_steps=n_steps,
                                                                    chunk=chunk or _chunk(n_steps)))

    def run(self, params: dict) -> tuple[ParticleState, dict]:
        """State at ``end_time`` and diagnostics: ``t`` (the time reached; less than
        ``end_time`` when the step capacity ran out or the run stopped: ``shortened``),
        ``bad`` (a neighbour capacity overflowed or the list went stale: results
        unusable), ``nonfinite`` (a field turned non-finite; the state is the last
        good one) and ``steps`` (accepted steps)."""
        model, s0 = self.initial_state(params)
        nl = neighbors.build(self.spec, model.space, s0.x, s0.h, s0.active)
        carry = self.stepper.init(model, s0, nl)
        dtype = s0.x.dtype
        s, _, _, st = self.policy.advance(model, self.stepper, self.spec, s0, nl, carry, jnp.zeros((), dtype),
                                          jnp.asarray(self.end_time, dtype), jnp.int32(0))
        bad = nl.overflow | ((st.code != OK) & (st.code != NONFINITE))
        return s, {"t": st.t, "bad": bad, "nonfinite": st.code == NONFINITE,
                   "shortened": st.t < self.end_time * (1 - 1e-9), "steps": st.step}


    def observe(self, state: ParticleState, obs) -> dict:
        """``objectives.observe`` of a state of this experiment, fragments linked over the
        initial smoothing lengths (the neighbour list is rebuilt for them; ``overflow``
        added: the list's capacity did not hold the final state)."""
        from jaxsph.fit.objectives import observe
        from jaxsph.constants import G_SI

        h0 = self.state.h
        nl = neighbors.build(self.spec, self.model.space, state.x, h0, state.active)
        rho0 = self.model.materials.materials[self.material_index].rho0
        scale = G_SI * jnp.sum(jnp.where(state.active, state.m, 0.0)) / self.target_radius
        out = observe(state, nl.idx, obs, rho0=rho0, energy_scale=scale, link_h=h0)
        out["overflow"] = nl.overflow
        return out


def _geometry(cfg: Config, dtype):
    p = plan(cfg, "")
    scene = scene_of(cfg, p, dtype=dtype, com_frame=False)
    if cfg.run.stabilisation.crossings > 0:
        # the same settled target the production run starts from ([run.stabilisation])
        scene = dataclasses.replace(scene, state=stabilised_target(cfg, p, scene, lambda msg: None)[0])
    names = [b.name for b in scene.bodies]
    t = scene.bodies[names.index(p.impact.target)]
    pr = scene.bodies[names.index(p.impact.projectile)]
    centres = np.stack([np.asarray(b.position, np.float64) for b in scene.bodies])[scene.body]
    vels = np.stack([np.asarray(b.velocity, np.float64) for b in scene.bodies])[scene.body]
    x, v = np.asarray(scene.state.x, np.float64), np.asarray(scene.state.v, np.float64)
    if len(scene.bodies) != 2:
        raise ValueError(f"an experiment needs exactly a target and a projectile, got bodies {names}")
    reach = t.bounding_radius + pr.bounding_radius
    phi = math.radians(p.impact.angle)
    gap = float(pr.position[0] - t.position[0] - reach * math.cos(phi))
    geom = Geometry(rel=jnp.asarray(x - centres, dtype), v_spin=jnp.asarray(v - vels, dtype),
                    m=scene.state.m, is_projectile=jnp.asarray(scene.body == names.index(pr.name)),
                    target_position=jnp.asarray(t.position, dtype), target_velocity=jnp.asarray(t.velocity, dtype),
                    reach=reach, gap=gap)
    return geom, scene, p


def make_experiment(cfg: Config, *, end_time: float, width: float = 0.1, margin: float = 1.2,
                    chunk: int | None = None, check=(), log=None) -> Experiment:
    """Freeze the impact of the validated run config ``cfg`` (see the module docstring).

    ``width`` is the relative strain width of the smoothed flaw count
    (``fracture.GradyKipp.width``); ``chunk`` the steps per checkpoint (default
    about sqrt(steps)).  An adaptive run at the config's values (``simulate``)
    sizes the neighbour capacities and counts the steps; the scan gets
    ``margin`` x that many, so parameters that need somewhat more steps still
    reach ``end_time`` (``run`` reports ``shortened`` when they do not).
    ``check``: further parameter dicts (e.g. a fit's start and a twin's truth) at
    which the capacities must also suffice; they are grown until they do.
    """
    if cfg.impact is None:
        raise ValueError("an experiment needs an [impact] section")
    if not end_time > 0:
        raise ValueError(f"end_time = {end_time!r}: must be > 0 (s)")
    if not margin >= 1:
        raise ValueError(f"margin = {margin!r}: must be >= 1")
    dtype = jnp.float64 if cfg.run.precision == "float64" else jnp.float32
    geom, scene, p = _geometry(cfg, dtype)
    mats = p.materials
    names = [m.name for m in mats.materials]
    target = [b for b in scene.bodies if b.name == p.impact.target][0]
    index = names.index(target.material)
    h0 = float(np.max(np.asarray(scene.state.h)))
    model = model_of(cfg, mats, h0)
    if model.fracture is not None:
        model = dataclasses.replace(model, fracture=dataclasses.replace(model.fracture, width=width))
    stepper = stepper_of(cfg)
    mat = mats.materials[index]
    defaults = {"speed": float(p.impact.speed), "angle": float(p.impact.angle)}
    for name, (group, key, _, _) in PARAMETERS.items():
        if group == "strength" and key in mat.strength:
            defaults[name] = float(mat.strength[key])
        elif group == "fracture" and key in mat.fracture:
            defaults[name] = float(mat.fracture[key])
        elif group == "eos" and hasattr(mat.eos, key):
            defaults[name] = float(getattr(mat.eos, key))
    x, v = place(geom, jnp.asarray(defaults["speed"], dtype), jnp.asarray(defaults["angle"], dtype))
    state = dataclasses.replace(scene.state, x=x, v=v)
    skin = max(cfg.run.skin, SKIN_MIN)
    _, info = simulate(model, stepper, state, end_time, progress=False, skin=skin)
    n_steps = int(math.ceil(margin * info["steps"])) + 2
    exp = Experiment(model=model, stepper=stepper, spec=info["spec"], state=state, geometry=geom,
                     material_index=index, defaults=defaults,
                     policy=FixedSteps(n_steps=n_steps, chunk=chunk or _chunk(n_steps), list_limit=LIST_LIMIT),
                     end_time=float(end_time), target_radius=float(target.equivalent_radius),
                     body=jnp.asarray(scene.body))
    if log:
        log(f"experiment: {state.n} particles, {info['steps']} adaptive steps to {end_time:g} s, "
            f"capacity {n_steps} steps in chunks of {exp.chunk}")
    run = eqx.filter_jit(Experiment.run)
    points = [{}] + [{k: jnp.asarray(float(v), dtype) for k, v in p.items()} for p in check]
    grown = {"lists": 0}

    def run_all(exp):
        results = [run(exp, p) for p in points]
        for p, (s, d) in zip(points, results):
            if bool(d["nonfinite"]) or not bool(jnp.all(jnp.isfinite(s.x))):
                raise ValueError(f"experiment: the forward run at {p or 'the config values'} produced non-finite "
                                 f"fields (t = {float(d['t']):.4g} s)")
        return results

    def complete(results):
        return not any(bool(d["bad"]) or bool(d["shortened"]) for _, d in results)

    def grow(exp, results):
        bad = [i for i, (_, d) in enumerate(results) if bool(d["bad"])]
        if bad:
            # a list that overflowed or went stale within a step: more room for neighbours
            if grown["lists"] == 2:
                spec = exp.spec
                raise ValueError(f"experiment: at {points[bad[0]] or 'the config values'} the neighbour list still "
                                 f"overflows or goes stale within a step after the capacities were grown twice "
                                 f"({spec.range_capacity} / {spec.max_neighbors}): a particle crosses its skin in "
                                 f"one step; raise run.skin (now {skin}) or leave that point out")
            grown["lists"] += 1
            spec = dataclasses.replace(exp.spec, range_capacity=int(exp.spec.range_capacity * 1.5) + 1,
                                       max_neighbors=int(exp.spec.max_neighbors * 1.5) + 1)
            if log:
                log(f"experiment: neighbour list overflowed or went stale; capacities now {spec.range_capacity} "
                    f"/ {spec.max_neighbors}")
            return dataclasses.replace(exp, spec=spec)
        # the step capacity ran out before end_time: scale it by the time still missing
        t = next(float(d["t"]) for _, d in results if bool(d["shortened"]))
        n_steps = int(math.ceil(exp.n_steps * 1.25 * exp.end_time / t))
        if log:
            log(f"experiment: reached only t = {t:.4g} s; {n_steps} steps now")
        return exp.with_steps(n_steps, chunk)

    def failed(results, exp, grows):
        return ValueError(f"experiment: no usable step capacity / neighbour capacity after {grows + 1} attempts")

    _, exp, _ = grow_until_fits(run_all, exp, fits=complete, grow=grow, limit=5, fail=failed)
    return exp


def _chunk(n_steps: int) -> int:
    return max(1, int(round(math.sqrt(n_steps))))


def experiment_from_text(text: str, **kw) -> Experiment:
    return make_experiment(_config.loads(text), **kw)


__all__ = ["PARAMETERS", "Experiment", "Geometry", "make_experiment", "place", "with_material", "check_names"]
