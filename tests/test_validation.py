"""Bad input gets a clear error naming the field before any compile; a run that
goes non-finite stops, says where, and hands back the last good state."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import lattice
from jaxsph.materials.eos import IdealGas
from jaxsph.sph.equations import Hydro
from jaxsph.sph.integrate import make_stepper
from jaxsph.materials.library import Material, MaterialSet, material
from jaxsph.sph.simulate import SimulationError, simulate
from jaxsph.state import make_state

X = np.zeros((4, 3))


@pytest.mark.parametrize("field,kw,msg", [
    ("m", dict(m=[1.0, np.nan, 1.0, 1.0]), "'m' is not finite at particle 1"),
    ("rho", dict(rho=[1.0, 1.0, 0.0, 1.0]), "'rho' must be > 0: particle 2"),
    ("h", dict(h=-1.0), "'h' must be > 0"),
    ("v", dict(v=np.zeros((3, 3))), "'v': expected shape \\(4, 3\\)"),
    ("u", dict(u=[1.0, 1.0]), "'u': expected shape \\(4,\\)"),
])
def test_bad_fields(field, kw, msg):
    args = dict(x=X, v=np.zeros((4, 3)), m=1.0, rho=1.0, u=1.0, h=1.0)
    args.update(kw)
    with pytest.raises(ValueError, match=msg):
        make_state(**args)


def test_bad_model_keys():
    with pytest.raises(ValueError, match="density = 'sph'"):
        Hydro(MaterialSet((material("basalt"),)), density="sph")
    with pytest.raises(ValueError, match="'gamma'"):
        IdealGas(gamma=0.5)


class Brittle(IdealGas):
    """A gas whose pressure turns NaN once compressed 20 %: forces a non-finite run."""

    def pressure(self, rho, u):
        return jnp.where(rho > 1.2, jnp.nan, super().pressure(rho, u))


def test_nonfinite_run_stops_with_last_good_state():
    dx = 1 / 8
    x = lattice.cubic_box((-0.5,) * 3, (0.5,) * 3, dx)
    st = make_state(x, -2.0 * x, dx**3, 1.0, 1.0, 1.3 * dx)  # converging flow
    model = Hydro(MaterialSet((Material("brittle", Brittle(gamma=5 / 3), 1.0),)))
    with pytest.raises(SimulationError, match=r"non-finite field at step \d+, t = .* first particle \d+") as e:
        simulate(model, make_stepper("predictor_corrector"), st, 1.0, progress=False)
    good = e.value.state
    assert good is not None and np.all(np.isfinite(np.asarray(good.v)))
    assert e.value.step > 0 and e.value.particles[0] >= 0
