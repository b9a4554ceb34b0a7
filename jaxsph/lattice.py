"""Particle lattices for initial conditions (positions only, in m)."""

from __future__ import annotations

import numpy as np


def cubic_box(lo, hi, dx: float) -> np.ndarray:
    """Simple-cubic points at cell centres of the box [lo, hi) with spacing ``dx``.

    The number of points per axis is round((hi - lo)/dx); the box lengths must
    be multiples of ``dx`` (to 1e-6) so periodic images tile exactly.
    """
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    counts = (hi - lo) / dx
    n = np.rint(counts).astype(int)
    if np.any(np.abs(counts - n) > 1e-6 * np.maximum(n, 1)) or np.any(n < 1):
        raise ValueError(f"box {lo}..{hi} is not a whole number of spacings dx = {dx}")
    axes = [lo[a] + (np.arange(n[a]) + 0.5) * dx for a in range(3)]
    g = np.meshgrid(*axes, indexing="ij")
    return np.stack([c.ravel() for c in g], axis=1)
