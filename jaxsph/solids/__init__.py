"""Solid bodies: 3x3 tensor algebra (:mod:`~jaxsph.solids.tensor`), yield models
(:mod:`~jaxsph.solids.rheology`: elastic, von Mises, Collins), fracture (:mod:`~jaxsph.solids.fracture`:
Weibull flaws, Grady-Kipp damage growth) and the solid-body model that combines them with the SPH terms
(:mod:`~jaxsph.solids.solid`: Hooke's law, stress forces, damage-reduced stress).  A new yield model goes
into ``rheology`` (and its name into ``jaxsph.materials.YIELD_MODELS``)."""

from jaxsph.solids.rheology import Rheology
from jaxsph.solids.fracture import GradyKipp, weibull_flaws, assign_flaws
from jaxsph.solids.solid import Solid

__all__ = ["Rheology", "GradyKipp", "weibull_flaws", "assign_flaws", "Solid"]
