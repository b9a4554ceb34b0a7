"""Colliding rubber rings (Monaghan 2000; Gray, Monaghan & Swift 2001; the
miluphcuda test_cases/colliding_rings setup).

Two rings, inner radius 3, outer radius 4, centres at x = -+5 (gap 2), moving
towards each other at v_x = +-0.059 (about 0.05 of the longitudinal speed).
Material: rho0 = 1, P = K (rho/rho0 - 1) with K = 1, mu = 0.22; Monaghan
viscosity alpha = 1, beta = 2; artificial stress eps = 0.3, n = 4 (Monaghan
2000, the reference setup); kernel-gradient correction on (as miluphcuda's test).

The problem is 2-D and runs as one (``dim=2``, the default): particles in the
plane z = 0, the plane normalisation of the same kernel, plane strain (the
stress stays 3x3), h = 1.5 dx as PySPH's rings.py.  ``dim=3`` runs the same
problem as a slab of ``nz`` layers periodic in z (again plane strain, 7x the
particles; the slab must be at least twice the neighbour cut-off).

Resolution matters: at dx = 0.2 (5 particles across the ring wall) the
rings are far too soft in bending, flatten to a third of their width and
crack where the bending tension is largest; dx = 0.1 (10 across) is the
default, miluphcuda uses 0.075 and PySPH 20 across.

Checks (the published behaviour): the rings touch (t ~ 16), flatten, rebound
and separate again: at the end each ring's main friends-of-friends body (link
= kernel support) is farther than the support from the other's and they
recede; each main body holds >= 99 % of its ring (a few particles stick to
the other ring at the contact: 3 of 2 216 at dx = 0.1).  Total energy
(kinetic + internal, the stress work is in u) is conserved to the
time-integration error; the bounds are in ``jaxsph.cli`` and
``tests/test_verification_solid.py``.
"""

from __future__ import annotations

import numpy as np

from jaxsph.solids import solid
from jaxsph.sph.equations import ArtificialStress, MonaghanViscosity, TimeStepCriteria
from jaxsph.kernels import CubicSpline
from jaxsph.materials.library import MaterialSet, elastic_solid
from jaxsph.solids.solid import Solid
from jaxsph.space import Space
from jaxsph.state import make_state

R_IN, R_OUT, CENTRE, SPEED = 3.0, 4.0, 5.0, 0.059
K, MU, RHO0 = 1.0, 0.22, 1.0
ETA = 1.3


def setup(dx: float = 0.1, dim: int = 2, nz: int = 7, artificial_stress: bool = True):
    n = int(np.ceil(R_OUT / dx)) + 1
    g = (np.arange(-n, n + 1)) * dx
    X, Y = np.meshgrid(g, g, indexing="ij")
    r = np.hypot(X, Y)
    ring = (r >= R_IN) & (r <= R_OUT)
    xy = np.stack([X[ring], Y[ring]], axis=1)
    eta = 1.5 if dim == 2 else ETA
    zs = (np.arange(nz) + 0.5) * dx if dim == 3 else np.zeros(1)
    parts, vel, body = [], [], []
    for k, (cx, vx) in enumerate(((-CENTRE, SPEED), (CENTRE, -SPEED))):
        for z in zs:
            p = np.column_stack([xy[:, 0] + cx, xy[:, 1], np.full(len(xy), z)])
            parts.append(p)
            vel.append(np.tile([vx, 0.0, 0.0], (len(xy), 1)))
            body.append(np.full(len(xy), k))
    x, v, body = np.concatenate(parts), np.concatenate(vel), np.concatenate(body)
    state = solid.prepare(make_state(x, v, RHO0 * dx**dim, RHO0, 0.0, eta * dx))
    if dim == 3:
        space = Space(periodic=(False, False, True), lo=(0.0, 0.0, 0.0), length=(0.0, 0.0, nz * dx))
    else:
        space = Space()
    model = Solid(MaterialSet((elastic_solid(K, MU, RHO0),)), space=space, kernel=CubicSpline(dim=dim),
                  correction=True, viscosity=MonaghanViscosity(alpha=1.0, beta=2.0), smoothing="fixed", eta=eta,
                  artificial_stress=ArtificialStress(kernel=CubicSpline(dim=dim), epsilon=0.3, n=4.0, eta=eta)
                  if artificial_stress else None,
                  timestep=TimeStepCriteria(courant=0.3, acceleration=0.25))
    return model, state, body


def energy(state) -> float:
    m = np.asarray(state.m)
    return float(np.sum(m * (0.5 * np.sum(np.asarray(state.v) ** 2, axis=1) + np.asarray(state.u))))


def ring_separation(state, body) -> float:
    """Gap between the rings along x: min x of ring 1 minus max x of ring 0."""
    x = np.asarray(state.x[:, 0])
    return float(x[body == 1].min() - x[body == 0].max())
