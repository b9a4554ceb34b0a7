"""Reverse mode through >= 50 steps agrees with central finite differences (float64).

The time step is capped (dt_max) so that it is the same constant in every
evaluation: the Courant minimum over particles and the viscosity switch
(v_ij . r_ij < 0) are kinks, and a finite-difference secant that straddles one
disagrees with the (exact, one-sided) autodiff derivative by O(eps).  Without
viscosity the custom-VJP gradient matched FD to 1e-10; with it, to 2e-8 at
eps = 1e-7 (measured while writing this test).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import lattice
from jaxsph.sph import neighbors
from jaxsph.materials.eos import IdealGas
from jaxsph.sph.equations import Hydro, TimeStepCriteria
from jaxsph.sph.integrate import PredictorCorrector
from jaxsph.materials.library import Material, MaterialSet
from jaxsph.sph.engine import OK, FixedSteps
from jaxsph.space import periodic_box
from jaxsph.state import make_state

N_STEPS = 50


def fixed_steps(model, spec, state, nlist, n_steps):
    """``n_steps`` predictor-corrector steps of the engine's differentiable policy: (state, t, bad)."""
    pc = PredictorCorrector()
    s, _, _, st = FixedSteps(n_steps=n_steps).advance(model, pc, spec, state, nlist, pc.init(model, state, nlist),
                                                       0.0, jnp.inf, 0)
    return s, st.t, st.code != OK


@pytest.fixture(scope="module")
def setup():
    n = 8
    dx = 1.0 / n
    x = lattice.cubic_box((0, 0, 0), (1, 1, 1), dx)
    rng = np.random.default_rng(7)
    x = x + rng.uniform(-0.05 * dx, 0.05 * dx, x.shape)
    v = 0.05 * rng.normal(size=x.shape)
    st = make_state(x, v, dx**3, 1.0, 1.5, 1.3 * dx)
    space = periodic_box((0, 0, 0), (1, 1, 1))
    spec, nl = neighbors.allocate(space, st.x, st.h, st.active, skin_fraction=0.3)

    @jax.jit
    def kinetic_energy(gamma, v0):
        model = Hydro(MaterialSet((Material("gas", IdealGas(gamma=gamma), 1.0),)), space=space,
                      timestep=TimeStepCriteria(dt_max=1e-3))
        s0 = dataclasses.replace(st, v=v0)
        s, t, bad = fixed_steps(model, spec, s0, nl, N_STEPS)
        return 0.5 * jnp.sum(s.m * jnp.sum(s.v**2, axis=1)), bad

    return st, kinetic_energy


def test_gradient_wrt_eos_parameter_and_initial_velocity(setup):
    st, ke = setup
    gamma = jnp.asarray(1.4)
    (val, bad), grads = jax.value_and_grad(ke, argnums=(0, 1), has_aux=True)(gamma, st.v)
    assert not bool(bad)
    g_gamma, g_v = grads
    eps = 1e-6
    fd_gamma = (ke(gamma + eps, st.v)[0] - ke(gamma - eps, st.v)[0]) / (2 * eps)
    assert float(g_gamma) == pytest.approx(float(fd_gamma), rel=1e-4)
    direction = jnp.asarray(np.random.default_rng(3).normal(size=st.v.shape))
    epsv = 1e-7
    fd_v = (ke(gamma, st.v + epsv * direction)[0] - ke(gamma, st.v - epsv * direction)[0]) / (2 * epsv)
    assert float(jnp.sum(g_v * direction)) == pytest.approx(float(fd_v), rel=1e-4)


def _gas_energy(st, policy, t_end):
    """(gamma, v0) -> (kinetic energy after ``policy``'s steps of a periodic gas box, the end time):
    the small model behind the tangent-cut tests."""
    space = periodic_box((0, 0, 0), (1, 1, 1))
    spec, nl = neighbors.allocate(space, st.x, st.h, st.active, skin_fraction=0.3)
    pc = PredictorCorrector()

    def energy(gamma, v0):
        model = Hydro(MaterialSet((Material("gas", IdealGas(gamma=gamma), 1.0),)), space=space,
                      timestep=TimeStepCriteria(dt_max=1e-3))
        s0 = dataclasses.replace(st, v=v0)
        s, _, _, status = policy.advance(model, pc, spec, s0, nl, pc.init(model, s0, nl), 0.0, t_end, 0)
        return 0.5 * jnp.sum(s.m * jnp.sum(s.v**2, axis=1)), status.t

    return energy


@pytest.mark.slow  # two reverse-mode compilations (~45 s): the default run stays under 15 minutes
def test_truncated_tangent_cuts_the_dependence_on_earlier_steps_and_keeps_the_values(setup):
    """FixedSteps.truncate = K (issue 17): the forward run is unchanged; the gradient with respect
    to the initial velocities is exactly zero once a cut lies between them and the end; a
    parameter acting at every step keeps a finite, different gradient (its influence over the
    last window)."""
    st, _ = setup
    n = 12
    grads = {}
    for K in (None, 5):
        f = jax.jit(jax.value_and_grad(_gas_energy(st, FixedSteps(n_steps=n, truncate=K), jnp.inf), argnums=(0, 1),
                                       has_aux=True))
        (e, _), g = f(1.5, st.v)
        grads[K] = e, g
    (e0, (dg0, dv0)), (e5, (dg5, dv5)) = grads[None], grads[5]
    assert float(e5) == float(e0)
    assert float(jnp.max(jnp.abs(dv5))) == 0.0
    assert float(jnp.max(jnp.abs(dv0))) > 0.0
    assert np.isfinite(float(dg5)) and float(dg5) != 0.0 and float(dg5) != float(dg0)
    with pytest.raises(ValueError, match="truncate"):
        FixedSteps(n_steps=n, truncate=0)


@pytest.mark.slow  # three reverse-mode compilations (~60 s)
def test_windowed_tangent_sees_only_the_last_window(setup):
    """FixedSteps.window = W (issue 17): values unchanged; no gradient reaches the initial velocities
    through a cut; a window longer than the run is no cut at all (bit-identical gradients)."""
    st, _ = setup
    n, t_end = 12, 0.01
    out = {W: jax.jit(jax.value_and_grad(_gas_energy(st, FixedSteps(n_steps=n, window=W), t_end), argnums=(0, 1),
                                         has_aux=True))(1.5, st.v)
           for W in (None, 0.004, 1.0)}
    (e0, t0), (dg0, dv0) = out[None]
    (e4, t4), (dg4, dv4) = out[0.004]
    (e1, _), (dg1, dv1) = out[1.0]
    assert float(t0) == pytest.approx(t_end, rel=1e-12)  # the run reaches the end, so the window lies inside
    assert float(e4) == float(e0) == float(e1) and float(t4) == float(t0)
    assert float(jnp.max(jnp.abs(dv4))) == 0.0 and float(jnp.max(jnp.abs(dv0))) > 0.0
    assert np.isfinite(float(dg4)) and float(dg4) != 0.0 and float(dg4) != float(dg0)
    assert float(dg1) == float(dg0) and bool(jnp.all(dv1 == dv0))
    for bad in (0.0, -1.0, "0.1"):
        with pytest.raises(ValueError, match="window"):
            FixedSteps(n_steps=n, window=bad)
