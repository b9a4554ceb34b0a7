"""Materials: equations of state (:mod:`~jaxsph.materials.eos`: Tillotson, Murnaghan, ideal gas,
Mie-Grueneisen, tables) and the material records with their library (:mod:`~jaxsph.materials.library`,
``data/materials.toml``, SI units with sources).  A new EOS is a class in ``eos`` with
``pressure_and_sound_speed(rho, u)``, registered in ``EOS_KINDS``."""

from jaxsph.materials.eos import EquationOfState, EOS_KINDS, Tillotson, Murnaghan, IdealGas, MieGruneisen, Tabulated
from jaxsph.materials.library import Material, MaterialSet, available, material, gas, elastic_solid, YIELD_MODELS

__all__ = ["EquationOfState", "EOS_KINDS", "Tillotson", "Murnaghan", "IdealGas", "MieGruneisen", "Tabulated",
           "Material", "MaterialSet", "available", "material", "gas", "elastic_solid", "YIELD_MODELS"]
