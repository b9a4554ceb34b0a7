"""jaxsph: differentiable SPH for solid-body collisions, in JAX.

Modules, one concept each: ``state`` (particle pytree), ``kernels``,
``space`` (geometry), ``neighbors`` (cell list), ``pairs`` (the pair loop),
``eos``, ``materials``, ``equations`` (SPH terms and the RHS), ``solid``,
``rheology``, ``fracture``, ``tensor``, ``integrate`` (steppers), ``simulate``
(the compiled run loop), ``io`` (HDF5 snapshots), ``lattice``, ``scenario``
(bodies and impact geometry), ``energetics`` (Q, Q*_D, remnant laws),
``gravity`` (self-gravity), ``config`` (TOML schema and presets), ``runner``
(impact runs: outputs, diagnostics, resume), ``fragments`` and ``analysis``
(fragment identification, bound mass, SFD, figures); the N-body phase:
``spheres`` (hard-sphere pytree), ``tree`` (Barnes-Hut gravity and the
collision search), ``collisions`` (contacts, merging, bounces),
``reaccumulation`` (leapfrog with collisions, escapers, energy ledger),
``handoff`` (SPH particles to spheres), ``pipeline`` (the whole chain);
``verify``
(verification problems), ``cli``.
"""

__version__ = "0.1.0"
