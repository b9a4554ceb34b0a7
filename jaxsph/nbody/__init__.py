"""The N-body phase: hard spheres (:mod:`~jaxsph.nbody.spheres`, with their HDF5 snapshots), contacts,
merging and bounces (:mod:`~jaxsph.nbody.collisions`), the reaccumulation integrator
(:mod:`~jaxsph.nbody.reaccumulation`: leapfrog with tree gravity, escapers, energy ledger) and the handoff
from SPH particles to spheres (:mod:`~jaxsph.nbody.handoff`)."""

from jaxsph.nbody.spheres import Spheres, make_spheres, read_spheres, write_spheres
from jaxsph.nbody.collisions import CollisionRules
from jaxsph.nbody.reaccumulation import NBody
from jaxsph.nbody.handoff import from_snapshot, spheres_from_arrays

__all__ = ["Spheres", "make_spheres", "read_spheres", "write_spheres", "CollisionRules", "NBody", "from_snapshot",
           "spheres_from_arrays"]
