"""The SPH engine: neighbour search over a fixed-capacity cell list (:mod:`~jaxsph.sph.neighbors`), the
pair loop (:mod:`~jaxsph.sph.pairs`), the equation terms that each add their derivatives
(:mod:`~jaxsph.sph.equations`), the time steppers (:mod:`~jaxsph.sph.integrate`), the one step loop with
its two policies -- adaptive for production, fixed-capacity for gradients (:mod:`~jaxsph.sph.engine`) --
and the driver over output times (:mod:`~jaxsph.sph.simulate`).  A new equation term is a ``Term`` in ``equations``; a new stepper a
``Stepper`` in ``integrate``, selected by name in ``make_stepper``."""

from jaxsph.sph.neighbors import CellListSpec, NeighborList, allocate
from jaxsph.sph.equations import (ArtificialConductivity, ArtificialStress, BalsaraSwitch, Hydro, MonaghanViscosity,
                                  Term, TimeStepCriteria)
from jaxsph.sph.integrate import Stepper, Euler, PredictorCorrector, Leapfrog, Diffrax, make_stepper
from jaxsph.sph.model import Model
from jaxsph.sph.engine import Adaptive, FixedSteps, Policy, Status
from jaxsph.sph.simulate import SimulationError

__all__ = ["CellListSpec", "NeighborList", "allocate", "Hydro", "Term", "MonaghanViscosity", "ArtificialConductivity",
           "ArtificialStress", "BalsaraSwitch", "TimeStepCriteria", "Stepper", "Euler", "PredictorCorrector",
           "Leapfrog", "Diffrax", "make_stepper", "Policy", "Adaptive", "FixedSteps", "Status", "SimulationError",
           "Model"]
