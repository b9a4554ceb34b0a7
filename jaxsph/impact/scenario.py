"""Initial conditions for impacts: bodies filled from a lattice, placed on an
impact trajectory, in the centre-of-mass frame (SI units).

A :class:`Body` is a sphere or ellipsoid of one library material at its
reference density, filled from a hexagonal-close-packed or simple-cubic
lattice (optionally jittered by a ``jax.random`` key).  Every particle of a
body has the same mass M/N with M = rho0 V the body's exact mass, so Q is the
analytic one; h = eta (m/rho0)^(1/3).

:func:`impact` places a projectile against a target for an impact angle phi
measured from the surface normal at the contact point (0 = head on, the
literature's convention): at first contact the centres are R_t + R_p apart
and the line of centres makes the angle phi with the relative velocity, so
the impact parameter is b = (R_t + R_p) sin phi.  The projectile is then
backed off along its path by ``clearance`` (default: two kernel supports of
the larger h) so that no kernel overlaps the other body at t = 0, and both
bodies are moved to the centre-of-mass frame.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxsph.formats.miluphcuda import read_initial_conditions
from jaxsph.solids import fracture, solid
from jaxsph.impact import hydrostatic
from jaxsph import lattice
from jaxsph.materials.library import MaterialSet
from jaxsph.state import ParticleState, make_state


def _centre_of_mass(arr: dict) -> np.ndarray:
    return (arr["m"][:, None] * arr["x"]).sum(0) / arr["m"].sum()


@dataclasses.dataclass(frozen=True)
class Body:
    """One body.  ``radius`` [m] for a sphere, or ``semi_axes`` [m] for an ellipsoid;
    ``particles`` is the wanted count (the lattice gives about that many) or
    ``spacing`` [m] the lattice's nearest-neighbour distance (one of the two);
    ``spin`` [rad/s] is the angular-velocity vector of a rigid rotation;
    ``hydrostatic`` starts a sphere in equilibrium under its own gravity (densities
    from the overburden pressure, :mod:`jaxsph.impact.hydrostatic`)."""

    name: str
    material: str
    radius: float | None = None
    semi_axes: tuple | None = None
    particles: int | None = None
    spacing: float | None = None
    lattice: str = "hcp"
    jitter: float = 0.0
    position: tuple = (0.0, 0.0, 0.0)
    velocity: tuple = (0.0, 0.0, 0.0)
    spin: tuple = (0.0, 0.0, 0.0)
    hydrostatic: bool = False
    source: str | None = None  # an initial-condition file (jaxsph.formats.miluphcuda): the particles as given
    source_materials: tuple | None = None  # material name per material_type of the source file
    source_extent: tuple | None = None  # (volume [m^3], bounding radius [m], particles) of the source's particles

    @classmethod
    def from_source(cls, name: str, material: str, path: str, source_materials=None, *, offset=(0.0, 0.0, 0.0),
                    velocity=(0.0, 0.0, 0.0), spin=(0.0, 0.0, 0.0)) -> "Body":
        """A body whose particles are those of the initial-condition file ``path``; its ``position`` is the
        file's centre of mass plus ``offset`` [m], ``velocity`` [m/s] and ``spin`` [rad/s] are added to the
        file's velocities."""
        arr = read_initial_conditions(path)
        com = _centre_of_mass(arr)
        extent = (float(np.sum(arr["m"] / arr["rho"])), float(np.max(np.linalg.norm(arr["x"] - com, axis=1))),
                  int(len(arr["m"])))
        return cls(name=name, material=material, position=tuple(com + np.asarray(offset, np.float64)),
                   velocity=tuple(velocity), spin=tuple(spin), source=path,
                   source_materials=None if source_materials is None else tuple(source_materials),
                   source_extent=extent)

    @property
    def axes(self) -> np.ndarray:
        if self.source is not None:
            return np.full(3, self.equivalent_radius)
        return np.asarray(self.semi_axes if self.semi_axes is not None else (self.radius,) * 3, np.float64)

    @property
    def volume(self) -> float:
        """[m^3]; of a source body, the sum of its particles' m/rho."""
        if self.source is not None:
            return self.source_extent[0]
        return float(4.0 / 3.0 * math.pi * np.prod(self.axes))

    @property
    def bounding_radius(self) -> float:
        if self.source is not None:
            return self.source_extent[1]
        return float(np.max(self.axes))

    @property
    def equivalent_radius(self) -> float:
        if self.source is not None:
            return float((3.0 * self.volume / (4.0 * math.pi)) ** (1.0 / 3.0))
        return float(np.prod(self.axes) ** (1.0 / 3.0))

    def check(self, where: str = "body") -> None:
        if self.source is not None:
            return  # read and checked by from_source
        if (self.radius is None) == (self.semi_axes is None):
            raise ValueError(f"{where}: give exactly one of radius or semi_axes")
        if np.any(~np.isfinite(self.axes)) or np.any(self.axes <= 0):
            raise ValueError(f"{where}.radius/semi_axes = {self.axes.tolist()}: must be positive (m)")
        if (self.particles is None) == (self.spacing is None):
            raise ValueError(f"{where}: give exactly one of particles or spacing")
        if self.particles is not None and self.particles < 1:
            raise ValueError(f"{where}.particles = {self.particles}: must be >= 1")
        if self.spacing is not None and not self.spacing > 0:
            raise ValueError(f"{where}.spacing = {self.spacing}: must be positive (m)")
        if self.lattice not in lattice.VOLUME_PER_POINT:
            raise ValueError(f"{where}.lattice = {self.lattice!r}: choose one of {sorted(lattice.VOLUME_PER_POINT)}")
        if not 0.0 <= self.jitter < 0.5:
            raise ValueError(f"{where}.jitter = {self.jitter}: must be in [0, 0.5) (fraction of the spacing)")
        if self.hydrostatic and self.radius is None:
            raise ValueError(f"{where}.hydrostatic = true: the overburden profile is a sphere's; give radius, "
                             f"not semi_axes")

    def lattice_spacing(self) -> float:
        if self.source is not None:  # the mean interparticle distance
            return float((self.volume / self.source_extent[2]) ** (1.0 / 3.0))
        if self.spacing is not None:
            return float(self.spacing)
        return lattice.spacing_for_count(self.volume, int(self.particles), self.lattice)


@dataclasses.dataclass(frozen=True)
class Impact:
    """Projectile ``projectile`` hits ``target`` at ``speed`` [m/s] and ``angle`` [deg from the normal]."""

    target: str
    projectile: str
    speed: float
    angle: float
    clearance: float | None = None  # m; default two kernel supports (4 h) of the larger h

    def check(self) -> None:
        if not (self.speed > 0 and math.isfinite(self.speed)):
            raise ValueError(f"impact.speed = {self.speed}: must be positive (m/s)")
        if not 0.0 <= self.angle < 90.0:
            raise ValueError(f"impact.angle = {self.angle}: must be in [0, 90) degrees from the normal")
        if self.clearance is not None and not self.clearance >= 0:
            raise ValueError(f"impact.clearance = {self.clearance}: must be >= 0 (m)")


def _points(body: Body, key) -> np.ndarray:
    if body.source is not None:  # relative to the body's position (the file's centre of mass)
        arr = read_initial_conditions(body.source)
        return arr["x"] - _centre_of_mass(arr)
    a = body.lattice_spacing()
    pts = lattice.fill_ellipsoid(body.axes, a, body.lattice)
    if len(pts) == 0:
        raise ValueError(f"body {body.name!r}: spacing {a:.4g} m leaves no lattice point inside it")
    if body.jitter > 0:
        pts = pts + body.jitter * a * np.asarray(jax.random.uniform(key, pts.shape, minval=-1.0, maxval=1.0))
    return pts


def place_impact(bodies: list[Body], impact: Impact, h_max: float) -> list[Body]:
    """Bodies with the projectile's position and velocity set for ``impact``
    (target at rest at the origin before the centre-of-mass shift)."""
    names = [b.name for b in bodies]
    for role, name in (("target", impact.target), ("projectile", impact.projectile)):
        if name not in names:
            raise ValueError(f"impact.{role} = {name!r}: no body of that name; bodies: {names}")
    t = bodies[names.index(impact.target)]
    p = bodies[names.index(impact.projectile)]
    rsum = t.bounding_radius + p.bounding_radius
    phi = math.radians(impact.angle)
    gap = 4.0 * h_max if impact.clearance is None else impact.clearance
    pos = np.asarray(t.position) + np.array([rsum * math.cos(phi) + gap, rsum * math.sin(phi), 0.0])
    vel = np.asarray(t.velocity) + np.array([-impact.speed, 0.0, 0.0])
    return [dataclasses.replace(b, position=tuple(pos), velocity=tuple(vel)) if b.name == p.name else b
            for b in bodies]


def check_overlaps(bodies: list[Body]) -> None:
    """Bounding spheres must not intersect (an ellipsoid is tested by its largest semi-axis)."""
    for i, a in enumerate(bodies):
        for b in bodies[i + 1:]:
            d = float(np.linalg.norm(np.subtract(a.position, b.position)))
            if d < a.bounding_radius + b.bounding_radius:
                raise ValueError(f"bodies {a.name!r} and {b.name!r} overlap: centres {d:.4g} m apart, radii "
                                 f"{a.bounding_radius:.4g} + {b.bounding_radius:.4g} m")


def _source_materials(b: Body, material_type: np.ndarray, names: list) -> np.ndarray:
    """The run's material index of every particle of a source body (its file's material_type mapped through
    ``source_materials``, or ``material`` for all)."""
    if b.source_materials is None:
        kinds = np.unique(material_type)
        if len(kinds) > 1:
            raise ValueError(f"body {b.name!r}: {b.source} holds material_type {kinds.tolist()}; give source_materials "
                             f"= [name for each] (material = {b.material!r} applies to a single-material file)")
        return np.full(len(material_type), names.index(b.material), np.int32)
    if material_type.min() < 0 or material_type.max() >= len(b.source_materials):
        raise ValueError(f"body {b.name!r}: {b.source} has material_type {int(material_type.min())} .. "
                         f"{int(material_type.max())}, source_materials names {len(b.source_materials)}")
    return np.asarray([names.index(b.source_materials[k]) for k in material_type], np.int32)


def _with_given(state: ParticleState, given: dict) -> ParticleState:
    """``state`` with the deviatoric stress and damage that source files give, at their particles."""
    if not given:
        return state
    out = {}
    if "S" in given and state.S is not None:
        S = np.array(state.S)
        for start, a in given["S"]:
            S[start:start + len(a)] = a
        out["S"] = jnp.asarray(S, state.S.dtype)
    if "damage" in given and state.damage is not None:
        d = np.array(state.damage)
        for start, a in given["damage"]:
            d[start:start + len(a)] = a
        out["damage"] = jnp.asarray(d, state.damage.dtype)
    return dataclasses.replace(state, **out)


@dataclasses.dataclass
class Scene:
    """What :func:`build` returns: the state, the body id of each particle and the bodies as placed."""

    state: ParticleState
    body: np.ndarray
    bodies: list
    materials: MaterialSet
    spacing: dict


def build(bodies: list[Body], materials: MaterialSet, key: jax.Array, *, impact: Impact | None = None,
          eta: float = 1.3, max_flaws: int = 40, dtype=None, com_frame: bool = True) -> Scene:
    """Particles for ``bodies`` (flaws dealt per body when the material is brittle)."""
    names = [m.name for m in materials.materials]
    for i, b in enumerate(bodies):
        b.check(f"bodies[{i}]")
        for n in (b.material, *(b.source_materials or ())):
            if n not in names:
                raise ValueError(f"bodies[{i}].material = {n!r}: not among the run's materials {names}")
    if len({b.name for b in bodies}) != len(bodies):
        raise ValueError(f"body names must be unique, got {[b.name for b in bodies]}")
    if impact is not None:
        impact.check()
    keys = jax.random.split(key, len(bodies) + 1)
    pts = [_points(b, k) for b, k in zip(bodies, keys[:-1])]
    rho0 = [materials.materials[names.index(b.material)].rho0 for b in bodies]
    masses = [r * b.volume / len(p) for b, r, p in zip(bodies, rho0, pts)]
    hs = [eta * (m / r) ** (1.0 / 3.0) for m, r in zip(masses, rho0)]
    if impact is not None:
        bodies = place_impact(bodies, impact, max(hs))
    check_overlaps(bodies)
    x, v, m, rho, h, mat, body, u, given = [], [], [], [], [], [], [], [], {}
    for i, (b, p) in enumerate(zip(bodies, pts)):
        n = len(p)
        x.append(p + np.asarray(b.position))
        if b.source is not None:
            arr = read_initial_conditions(b.source)
            v.append(arr["v"] + np.asarray(b.velocity) + np.cross(np.asarray(b.spin, np.float64), p))
            m.append(arr["m"])
            rho.append(arr["rho"])
            h.append(arr["h"])
            u.append(arr["e"])
            mat.append(_source_materials(b, arr["material_type"], names))
            body.append(np.full(n, i, np.int32))
            for k in ("S", "damage"):
                if k in arr:
                    given.setdefault(k, []).append((sum(len(q) for q in pts[:i]), arr[k]))
            continue
        v.append(np.asarray(b.velocity) + np.cross(np.asarray(b.spin, np.float64), p))
        u.append(np.zeros(n))
        m.append(np.full(n, masses[i]))
        if b.hydrostatic:
            eos = materials.materials[names.index(b.material)].eos
            rho.append(hydrostatic.hydrostatic_density(p, np.zeros(n), (0.0, 0.0, 0.0), b.radius, eos, rho0[i]))
        else:
            rho.append(np.full(n, rho0[i]))
        h.append(np.full(n, hs[i]))
        mat.append(np.full(n, names.index(b.material), np.int32))
        body.append(np.full(n, i, np.int32))
    x, v, m = np.concatenate(x), np.concatenate(v), np.concatenate(m)
    if com_frame:
        M = m.sum()
        x = x - (m[:, None] * x).sum(0) / M
        v = v - (m[:, None] * v).sum(0) / M
    body = np.concatenate(body)
    state = solid.prepare(make_state(x, v, m, np.concatenate(rho), np.concatenate(u), np.concatenate(h),
                                     np.concatenate(mat), dtype=dtype))
    if any(mm.fracture for mm in materials.materials):
        state = fracture.assign_flaws(state, keys[-1], materials, max_flaws=max_flaws, body=body)
    state = _with_given(state, given)
    spacing = {b.name: b.lattice_spacing() for b in bodies}
    return Scene(state=state, body=body, bodies=bodies, materials=materials, spacing=spacing)
