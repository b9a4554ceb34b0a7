"""Self-gravity of the SPH particles (exact softened sum, particle-mesh FFT) and the Barnes-Hut tree of the
N-body phase.  ``physics.gravity`` selects one by name through :func:`make_gravity`."""

from jaxsph.constants import G_SI
from jaxsph.gravity.direct import DirectGravity, potential_energy, uniform_sphere_energy
from jaxsph.gravity.mesh import MeshGravity
from jaxsph.gravity.tree import TreeGravity

GRAVITY = {"direct": DirectGravity, "mesh": MeshGravity}


def make_gravity(kind: str, **kw):
    """'off' -> None, 'direct' (softening = ...) or 'mesh' (cells = ...)."""
    if kind == "off":
        return None
    if kind not in GRAVITY:
        raise ValueError(f"physics.gravity = {kind!r}: choose 'off', 'direct' or 'mesh'")
    return GRAVITY[kind](**kw)


__all__ = ["G_SI", "GRAVITY", "DirectGravity", "MeshGravity", "TreeGravity", "make_gravity", "potential_energy",
           "uniform_sphere_energy"]
