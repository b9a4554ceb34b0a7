"""jaxsph: differentiable SPH for solid-body collisions, in JAX.

Modules, one concept each: ``state`` (particle pytree), ``kernels``,
``space`` (geometry), ``neighbors`` (cell list), ``pairs`` (the pair loop),
``eos``, ``materials``, ``equations`` (SPH terms and the RHS), ``integrate``
(steppers), ``simulate`` (the compiled run loop), ``io`` (HDF5 snapshots),
``verify`` (verification problems), ``cli``.
"""

__version__ = "0.1.0"
