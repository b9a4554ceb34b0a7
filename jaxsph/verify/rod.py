"""Elastic longitudinal (P) wave in a bar, against c_L = sqrt((K + 4 mu/3) / rho0).

A bar of length L = 1 along x, cross-section 8 dx, periodic in all three
axes: laterally periodic means laterally confined, so the exact speed of a
plane longitudinal wave is c_L (a free thin rod would carry the bar speed
sqrt(E/rho) instead).  Hookean solid with P = K (rho/rho0 - 1), K = 1,
mu = 0.5, rho0 = 1 (c_L = 1.2910).  A standing wave v_x = A sin(2 pi x / L),
A = 1e-3 c_L (linear regime), oscillates as cos(omega t) with omega = 2 pi c / L.

Measured: the mode amplitude a(t) = (2/N) sum_i v_x,i sin(2 pi x_i / L) over
two periods; its zero crossings give the period T and c = L / T.
Norm: relative error |c - c_L| / c_L; tolerance 3 % (issue 3).  At 40
particles per wavelength the M4 kernel's dispersion error is well below
1 %, so 3 % is a real test, not a loose one.
"""

from __future__ import annotations

import numpy as np

from jaxsph import lattice
from jaxsph.solids import solid
from jaxsph.sph.equations import MonaghanViscosity, TimeStepCriteria
from jaxsph.materials.library import MaterialSet, elastic_solid
from jaxsph.solids.solid import Solid
from jaxsph.space import periodic_box
from jaxsph.state import make_state

K, MU, RHO0 = 1.0, 0.5, 1.0
LENGTH = 1.0
AMPLITUDE = 1e-3
ETA = 1.3


def c_long() -> float:
    return float(np.sqrt((K + 4.0 * MU / 3.0) / RHO0))


def setup(nx: int = 40):
    dx = LENGTH / nx
    width = 8 * dx
    x = lattice.cubic_box((0, 0, 0), (LENGTH, width, width), dx)
    k = 2 * np.pi / LENGTH
    v = np.zeros_like(x)
    v[:, 0] = AMPLITUDE * c_long() * np.sin(k * x[:, 0])
    state = solid.prepare(make_state(x, v, RHO0 * dx**3, RHO0, 0.0, ETA * dx))
    model = Solid(MaterialSet((elastic_solid(K, MU, RHO0),)), space=periodic_box((0, 0, 0), (LENGTH, width, width)),
                  viscosity=MonaghanViscosity(alpha=1.0, beta=2.0), smoothing="fixed", eta=ETA,
                  timestep=TimeStepCriteria(courant=0.3, acceleration=None))
    return model, state


def mode_amplitude(state) -> float:
    x = np.asarray(state.x[:, 0])
    vx = np.asarray(state.v[:, 0])
    return float(2.0 * np.mean(vx * np.sin(2 * np.pi * x / LENGTH)))


def measured_speed(times, amps) -> float:
    """c = L / T from the zero crossings of a(t) (linear interpolation)."""
    t, a = np.asarray(times), np.asarray(amps)
    s = np.nonzero(np.sign(a[:-1]) * np.sign(a[1:]) < 0)[0]
    zeros = t[s] - a[s] * (t[s + 1] - t[s]) / (a[s + 1] - a[s])
    if zeros.size < 2:
        raise RuntimeError("fewer than two zero crossings: run longer")
    half_period = np.mean(np.diff(zeros))
    return LENGTH / (2.0 * half_period)
