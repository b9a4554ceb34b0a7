"""Fitting and sweeps: the differentiable experiment (:mod:`~jaxsph.fit.experiment`), smooth observables and
misfits (:mod:`~jaxsph.fit.objectives`), zero-order gradient estimators (:mod:`~jaxsph.fit.estimators`),
published-law references (:mod:`~jaxsph.fit.law_reference`), calibration with optax
(:mod:`~jaxsph.fit.calibrate`), ensembles of impacts (:mod:`~jaxsph.fit.ensemble`) and Q*_D by bisection
(:mod:`~jaxsph.fit.qstar`)."""

from jaxsph.fit.experiment import Experiment, make_experiment, PARAMETERS
from jaxsph.fit.objectives import Observation, default_observation, observe, loss_terms
from jaxsph.fit.calibrate import CalibrationError
from jaxsph.fit.qstar import find_qstar

__all__ = ["Experiment", "make_experiment", "PARAMETERS", "Observation", "default_observation", "observe",
           "loss_terms", "CalibrationError", "find_qstar"]
