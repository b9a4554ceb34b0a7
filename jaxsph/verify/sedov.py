"""Sedov-Taylor blast wave, 3-D, gamma = 5/3.

Energy E = 1 is deposited, kernel-weighted, in the particles around the
origin of a periodic unit cube [-0.5, 0.5)^3 of uniform gas (rho = 1, P = 1e-5,
cubic lattice of n^3 particles).  At ``T_END`` the exact shock radius is
R_s = xi0 (E t^2/rho)^(1/5) = 0.30 (xi0 from ``sedov_solution``).

Measured shock radius: the particle densities are averaged in radial shells
of width dx/2; the shock is the outermost shell whose mean density exceeds
the midpoint between the ambient density and the profile's peak (the front
of the density jump).  The radius of the peak itself is reported too.
"""

from __future__ import annotations

import numpy as np

from jaxsph import lattice
from jaxsph.sph.equations import Hydro, MonaghanViscosity, TimeStepCriteria
from jaxsph.kernels import CubicSpline
from jaxsph.materials.library import MaterialSet, gas
from jaxsph.space import periodic_box
from jaxsph.state import make_state
from jaxsph.verify import sedov_solution

GAMMA = 5.0 / 3.0
E_BLAST = 1.0
RHO0 = 1.0
P0 = 1e-5
T_END = 0.035
ETA = 1.3


def setup(n: int = 32):
    dx = 1.0 / n
    x = lattice.cubic_box((-0.5,) * 3, (0.5,) * 3, dx)
    m = RHO0 * dx**3
    h = np.full(len(x), ETA * dx)
    u = np.full(len(x), P0 / ((GAMMA - 1) * RHO0))
    r = np.linalg.norm(x, axis=1)
    w = np.asarray(CubicSpline().w(r, h))
    u = u + E_BLAST * w / (m * w.sum())
    state = make_state(x, np.zeros_like(x), m, RHO0, u, h)
    model = Hydro(MaterialSet((gas(GAMMA),)), space=periodic_box((-0.5,) * 3, (1.0,) * 3),
                  viscosity=MonaghanViscosity(alpha=1.0, beta=2.0), smoothing="density", eta=ETA,
                  h_max=0.12, timestep=TimeStepCriteria(courant=0.3, acceleration=0.25))
    return model, state


def exact_radius(t: float = T_END) -> float:
    return sedov_solution.shock_radius(E_BLAST, RHO0, t, GAMMA)


def radial_profile(state, n: int):
    dx = 1.0 / n
    r = np.linalg.norm(np.asarray(state.x), axis=1)
    rho = np.asarray(state.rho)
    edges = np.arange(0.0, 0.5 + 1e-12, 0.5 * dx)
    k = np.digitize(r, edges) - 1
    cnt = np.bincount(k, minlength=len(edges))[: len(edges) - 1]
    tot = np.bincount(k, weights=rho, minlength=len(edges))[: len(edges) - 1]
    mid = 0.5 * (edges[1:] + edges[:-1])
    with np.errstate(invalid="ignore"):
        mean = tot / cnt
    ok = cnt > 0
    return mid[ok], mean[ok]


def measured_radius(state, n: int) -> tuple[float, float, float]:
    """(front radius, peak radius, peak density) of the shell-averaged profile."""
    r, rho = radial_profile(state, n)
    ipk = int(np.argmax(rho))
    half = 0.5 * (RHO0 + rho[ipk])
    above = np.nonzero(rho[ipk:] > half)[0]
    front = r[ipk + above[-1]] if len(above) else r[ipk]
    return float(front), float(r[ipk]), float(rho[ipk])
