"""What the engine asks of a model: the :class:`Model` protocol.

The step loop (:mod:`jaxsph.sph.engine`, both its policies) and the steppers of :mod:`jaxsph.sph.integrate` call nothing else (but the optional
``refine_corrector`` below), so any pytree with these
members runs through both: :class:`jaxsph.sph.equations.Hydro` (fluids) and
:class:`jaxsph.solids.solid.Solid` (elastic-plastic solids with fracture) are the two the package has.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from jaxtyping import Array, Float

from jaxsph.space import Space
from jaxsph.sph.neighbors import NeighborList
from jaxsph.state import Fields, ParticleState


@runtime_checkable
class Model(Protocol):
    """An SPH model of n particles (SI units)."""

    space: Space  # open or periodic geometry of the neighbour search
    batch_size: int  # particles per block of the pair loop (memory, not physics)
    gravity: Any  # a self-gravity method (``jaxsph.gravity``) or None

    def rhs(self, state: ParticleState, nlist: NeighborList) -> tuple[Fields, dict]:
        """The time derivatives of the evolved fields (dx/dt [m/s], dv/dt [m/s^2], drho/dt [kg m^-3 s^-1],
        du/dt [W/kg], dh/dt [m/s], dS/dt [Pa/s], dd/dt [1/s]) and the auxiliary fields the time step needs
        (sound speed, accelerations, ...)."""

    def time_step(self, state: ParticleState, deriv: Fields, aux: dict) -> Float[Array, ""]:
        """The largest stable step [s] (Courant and the model's other criteria) for the derivatives."""

    def constrain(self, state: ParticleState, nlist: NeighborList,
                  previous: ParticleState | None = None) -> ParticleState:
        """The state after a stage: what the equations of motion do not evolve themselves (yielding, damage
        bounds, h limits, a summed density), given the state the stage started from."""

    def snapshot_fields(self, state: ParticleState, nlist: NeighborList) -> dict:
        """Extra per-particle arrays for a snapshot (pressure, sound speed, ...), by HDF5 dataset name."""

    # Optional, not part of the protocol's check: ``refine_corrector(corrected, start, dt, aux, aux*)``,
    # the predictor-corrector's corrected fields where the model integrates a field better than the
    # trapezoid (integrate.PredictorCorrector; the solids' damage).


__all__ = ["Model"]
