"""A brittle bar pulled apart: Grady-Kipp fracture with Weibull flaws.

Bar 24 x 6 x 6 (dx = 1, 864 particles), rho0 = 1, K = 1, mu = 0.5 (Hookean,
P = K (rho/rho0 - 1)), free surfaces, initial velocity v_x = edot x with
edot = 1e-3: the bar stretches at a constant rate in its middle until the
release waves from the free ends arrive (t ~ 12/c).  Flaws: N ln N from
``fracture.assign_flaws`` with m = 6 and k V = 1e18, i.e. the weakest flaw
activates at strain 1e-3, reached at t ~ 1.

What the model itself states, and the run checks (``tests/test_fracture.py``):
no particle damages before the local strain has passed its weakest threshold;
every damaged particle has an active flaw; D never decreases; a fully
damaged particle carries no tension (largest principal stress <= 0).
"""

from __future__ import annotations

import jax
import numpy as np

from jaxsph.solids import fracture, solid
from jaxsph import lattice
from jaxsph.materials.library import MaterialSet, elastic_solid
from jaxsph.solids.solid import Solid
from jaxsph.state import make_state

K, MU, RHO0 = 1.0, 0.5, 1.0
WEIBULL_M = 6.0
K_TIMES_V = 1e18  # weakest flaw at strain (1 / (k V))^(1/m) = 1e-3


def setup(edot: float = 1e-3, width: float | None = None, nx: int = 24, ny: int = 6, seed: int = 0):
    dx = 1.0
    x = lattice.cubic_box((-nx / 2, -ny / 2, -ny / 2), (nx / 2, ny / 2, ny / 2), dx)
    v = np.zeros_like(x)
    v[:, 0] = edot * x[:, 0]
    n = len(x)
    mat = elastic_solid(K, MU, RHO0, weibull_k=K_TIMES_V / (n * dx**3), weibull_m=WEIBULL_M, name="brittle")
    mats = MaterialSet((mat,))
    state = solid.prepare(make_state(x, v, RHO0 * dx**3, RHO0, 0.0, 1.3 * dx))
    state = fracture.assign_flaws(state, jax.random.PRNGKey(seed), mats)
    model = Solid(mats, fracture=fracture.GradyKipp(width=width), smoothing="fixed")
    return model, state, mat
