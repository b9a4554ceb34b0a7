"""Steppers: every scheme runs compiled, conserves mass and momentum, and the
second-order schemes keep total energy far better than Euler."""

import numpy as np
import pytest

from jaxsph import lattice
from jaxsph.equations import Hydro, TimeStepCriteria
from jaxsph.integrate import make_stepper
from jaxsph.materials import MaterialSet, gas
from jaxsph.simulate import simulate
from jaxsph.space import periodic_box
from jaxsph.state import make_state


def sound_waves(n=8):
    dx = 1.0 / n
    x = lattice.cubic_box((0, 0, 0), (1, 1, 1), dx)
    rng = np.random.default_rng(11)
    v = 0.1 * rng.normal(size=x.shape)
    v -= v.mean(axis=0)
    return make_state(x, v, dx**3, 1.0, 1.5, 1.3 * dx), periodic_box((0, 0, 0), (1, 1, 1))


def totals(s):
    m = np.asarray(s.m)
    v = np.asarray(s.v)
    return m.sum(), (m[:, None] * v).sum(0), np.sum(m * (0.5 * (v**2).sum(1) + np.asarray(s.u)))


@pytest.mark.parametrize("name", ["euler", "predictor_corrector", "leapfrog", "heun", "bosh3", "tsit5"])
def test_stepper_conservation(name):
    st, space = sound_waves()
    model = Hydro(MaterialSet((gas(5 / 3),)), space=space, timestep=TimeStepCriteria(courant=0.2))
    kw = {"rtol": 1e-5, "atol": 1e-7} if name == "tsit5" else {}
    out, info = simulate(model, make_stepper(name, **kw), st, 0.3, progress=False)
    m0, p0, e0 = totals(st)
    m1, p1, e1 = totals(out)
    assert m1 == m0  # masses are never touched
    assert np.max(np.abs(p1 - p0)) < 1e-14  # momentum: pairwise antisymmetric forces, round-off only
    drift = abs(e1 - e0) / e0
    # Energy: the semi-discrete system conserves it exactly, so the drift is the time-integration error.
    # Measured at this dt (courant 0.2, 29 steps): Euler 5.5e-4, predictor-corrector and leapfrog 4.4e-6,
    # Heun 1.1e-6, Bosh3 4e-7, Tsit5 4e-11; the bounds leave a factor ~10 for platform differences.
    bound = 5e-3 if name == "euler" else 5e-5
    assert drift < bound, (name, drift, info["steps"])


def test_predictor_corrector_is_second_order():
    st, space = sound_waves()
    errs = []
    for c in (0.2, 0.1):
        model = Hydro(MaterialSet((gas(5 / 3),)), space=space, timestep=TimeStepCriteria(courant=c))
        out, _ = simulate(model, make_stepper("predictor_corrector"), st, 0.2, progress=False)
        errs.append(abs(totals(out)[2] - totals(st)[2]))
    assert errs[1] < errs[0] / 2.5  # second order in dt would give 4x


def test_unknown_integrator():
    with pytest.raises(ValueError, match="integrator = 'rk9'"):
        make_stepper("rk9")
