"""Geometry of the domain: open (unbounded) or periodic along each axis.

Kept apart from the neighbour search (as jax-md splits ``space`` and
``partition``): the pair loop asks this module for displacements, the cell
list asks it how to bin positions.
"""

from __future__ import annotations

from typing import Sequence

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class Space(eqx.Module):
    """A 3-D domain.  ``periodic[a]`` makes axis ``a`` periodic on
    ``[lo[a], lo[a] + length[a])``; other axes are unbounded (``lo``/``length``
    are ignored there).  Lengths in m.
    """

    periodic: tuple[bool, bool, bool] = eqx.field(static=True, default=(False, False, False))
    lo: tuple[float, float, float] = eqx.field(static=True, default=(0.0, 0.0, 0.0))
    length: tuple[float, float, float] = eqx.field(static=True, default=(0.0, 0.0, 0.0))

    def __check_init__(self):
        for a in range(3):
            if self.periodic[a] and not self.length[a] > 0:
                raise ValueError(f"Space: periodic axis {a} needs a positive length, got {self.length[a]!r}")

    @property
    def any_periodic(self) -> bool:
        return any(self.periodic)

    def wrap_component(self, d: Float[Array, "..."], axis: int) -> Float[Array, "..."]:
        """Minimum-image convention for one displacement component."""
        if not self.periodic[axis]:
            return d
        L = self.length[axis]
        return d - L * jnp.round(d / L)

    def displacement(self, xi: Float[Array, "... 3"], xj: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
        d = xi - xj
        return jnp.stack([self.wrap_component(d[..., a], a) for a in range(3)], axis=-1)

    def wrap_positions(self, x: Float[Array, "n 3"]) -> Float[Array, "n 3"]:
        """Map positions back into the periodic box (open axes unchanged)."""
        cols = []
        for a in range(3):
            c = x[:, a]
            if self.periodic[a]:
                c = self.lo[a] + jnp.mod(c - self.lo[a], self.length[a])
            cols.append(c)
        return jnp.stack(cols, axis=1)


def open_space() -> Space:
    return Space()


def periodic_box(lo: Sequence[float], length: Sequence[float], periodic: Sequence[bool] = (True, True, True)) -> Space:
    return Space(periodic=tuple(bool(p) for p in periodic), lo=tuple(float(v) for v in lo),
                 length=tuple(float(v) for v in length))
