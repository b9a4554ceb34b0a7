"""Rigid rotation of an elastic sphere (miluphcuda's rotating_sphere test).

Sphere R = 1 from a cubic lattice (dx = 0.2, 515 particles), rho0 = 1,
K = mu = 1 (Murnaghan n = 1), spinning about z with omega = 2 pi / 100 (one
turn per 100 time units), no initial stress, kernel-gradient correction on.

Checks, with their reasoning:

* Objectivity: a rigid rotation has no strain rate.  The only stress that may
  appear is the physical centrifugal one, of order rho omega^2 R^2 = 3.9e-3
  (the body starts unstressed and settles into it, oscillating).  A missing or
  wrong Jaumann term, or an inexact velocity gradient, grows S far beyond that
  (without the correction, S reached 0.08 and the sphere lost all its angular
  momentum within a quarter turn: notes in VERIFICATION).  Bound:
  max |S| <= rho omega^2 R^2.
* Angular momentum: the corrected forces are not exactly central, so L_z is
  conserved only to the time-integration and correction error; measured
  6.8e-7 relative over two turns (float64).  Bound: 1e-5 per turn.
"""

from __future__ import annotations

import numpy as np

from jaxsph.solids import solid
from jaxsph.sph.equations import TimeStepCriteria
from jaxsph.materials.library import MaterialSet, elastic_solid
from jaxsph.solids.solid import Solid
from jaxsph.state import make_state

OMEGA = 2 * np.pi / 100.0
RADIUS = 1.0
RHO0 = 1.0


def centrifugal_stress() -> float:
    return RHO0 * OMEGA**2 * RADIUS**2


def setup(dx: float = 0.2, correction: bool = True):
    g = np.arange(-RADIUS, RADIUS + 1e-9, dx)
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    x = x[np.linalg.norm(x, axis=1) <= RADIUS + 1e-9]
    v = np.cross(np.array([0.0, 0.0, OMEGA]), x)
    state = solid.prepare(make_state(x, v, RHO0 * dx**3, RHO0, 0.0, 1.3 * dx))
    model = Solid(MaterialSet((elastic_solid(1.0, 1.0, RHO0),)), correction=correction, smoothing="fixed",
                  timestep=TimeStepCriteria(courant=0.3, acceleration=0.25))
    return model, state


def angular_momentum(state) -> np.ndarray:
    m = np.asarray(state.m)[:, None]
    return np.sum(m * np.cross(np.asarray(state.x), np.asarray(state.v)), axis=0)
