"""The SPH engine: neighbour search over a fixed-capacity cell list (:mod:`~jaxsph.sph.neighbors`), the
pair loop (:mod:`~jaxsph.sph.pairs`), the equation terms that each add their derivatives
(:mod:`~jaxsph.sph.equations`), the time steppers (:mod:`~jaxsph.sph.integrate`) and the compiled run loop
(:mod:`~jaxsph.sph.simulate`).  A new equation term is a ``Term`` in ``equations``; a new stepper a
``Stepper`` in ``integrate``, selected by name in ``make_stepper``."""

from jaxsph.sph.neighbors import CellListSpec, NeighborList, allocate
from jaxsph.sph.equations import (ArtificialConductivity, ArtificialStress, BalsaraSwitch, Hydro, MonaghanViscosity,
                                  Term, TimeStepCriteria)
from jaxsph.sph.integrate import Stepper, Euler, PredictorCorrector, Leapfrog, Diffrax, make_stepper
from jaxsph.sph.model import Model
from jaxsph.sph.simulate import integrate_steps, SimulationError

__all__ = ["CellListSpec", "NeighborList", "allocate", "Hydro", "Term", "MonaghanViscosity", "ArtificialConductivity",
           "ArtificialStress", "BalsaraSwitch", "TimeStepCriteria", "Stepper", "Euler", "PredictorCorrector",
           "Leapfrog", "Diffrax", "make_stepper", "integrate_steps", "SimulationError", "Model"]
