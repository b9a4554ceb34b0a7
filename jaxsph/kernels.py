"""Smoothing kernels.

The cubic spline is written exactly as the seed writes it::

    W(R, h) = 3 / (2 pi h^3) * { 2/3 - 4 R^2 + 4 R^3            0   <= R < 1/2
                                 4/3 - 4 R + 4 R^2 - 4/3 R^3     1/2 <= R < 1
                                 0                               R >= 1 }
    R = r / (2 h)

This is the M4 B-spline of Monaghan with the *textbook* smoothing length ``h``
(``h_M``): its support radius is ``2 h``.  miluphcuda calls the support radius
itself ``sml`` (= 2 h here), so every constant that multiplies ``h`` in that
code (artificial viscosity, Courant factor, crack-growth radius, softening)
is twice ours; see README.md, "Conventions" (smoothing length).
Throughout jaxsph ``h`` is the textbook smoothing length, in metres, and the
kernel reaches zero at ``r = support * h`` with ``support = 2``.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class CubicSpline(eqx.Module):
    """The seed's cubic spline (M4), support radius ``2 h``.

    Units: ``r`` and ``h`` in m, ``W`` in m^-dim, ``dW/dr`` in m^-(dim+1).
    ``dim`` = 3 is the seed's normalisation 3/(2 pi h^3); ``dim`` = 2 (plane
    problems, particles in z = 0) uses 15/(7 pi h^2), the same M4 spline
    normalised over the plane, and ``dim`` = 1 uses 1/h.
    """

    support: float = eqx.field(static=True, default=2.0)
    dim: int = eqx.field(static=True, default=3)

    def __check_init__(self):
        if self.dim not in (1, 2, 3):
            raise ValueError(f"kernel dim = {self.dim!r}: choose 1, 2 or 3")

    def _sigma(self, h):
        if self.dim == 3:
            return 3.0 / (2.0 * math.pi * h**3)
        if self.dim == 2:
            return 15.0 / (7.0 * math.pi * h**2)
        return 1.0 / h

    def w(self, r: Float[Array, "..."], h: Float[Array, "..."]) -> Float[Array, "..."]:
        R = r / (2.0 * h)
        sigma = self._sigma(h)
        inner = 2.0 / 3.0 - 4.0 * R**2 + 4.0 * R**3
        outer = 4.0 / 3.0 - 4.0 * R + 4.0 * R**2 - (4.0 / 3.0) * R**3
        return sigma * jnp.where(R < 0.5, inner, jnp.where(R < 1.0, outer, 0.0))

    def dwdr(self, r: Float[Array, "..."], h: Float[Array, "..."]) -> Float[Array, "..."]:
        """Radial derivative dW/dr (<= 0); dW/dr = dW/dR / (2h)."""
        R = r / (2.0 * h)
        sigma = self._sigma(h)
        inner = -8.0 * R + 12.0 * R**2
        outer = -4.0 * (1.0 - R) ** 2
        dR = jnp.where(R < 0.5, inner, jnp.where(R < 1.0, outer, 0.0))
        return sigma * dR / (2.0 * h)
