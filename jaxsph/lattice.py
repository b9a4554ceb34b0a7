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


def hcp_box(half_extent, a: float) -> np.ndarray:
    """Hexagonal close packing with nearest-neighbour distance ``a`` [m] covering
    the box [-half_extent, half_extent]^3 (one point at the origin).

    Layers A/B alternate along z (spacing a sqrt(2/3)); the volume per point is
    a^3 / sqrt(2).
    """
    e = np.broadcast_to(np.asarray(half_extent, np.float64), (3,))
    dy, dz = a * np.sqrt(3.0) / 2.0, a * np.sqrt(2.0 / 3.0)
    ni, nj, nk = (int(np.ceil(e[0] / a)) + 1, int(np.ceil(e[1] / dy)) + 1, int(np.ceil(e[2] / dz)) + 1)
    i, j, k = np.meshgrid(np.arange(-ni, ni + 1), np.arange(-nj, nj + 1), np.arange(-nk, nk + 1), indexing="ij")
    i, j, k = i.ravel(), j.ravel(), k.ravel()
    kb = np.mod(k, 2)
    x = a * (i + 0.5 * np.mod(j, 2) + 0.5 * kb)
    y = dy * (j + kb / 3.0)
    z = dz * k
    return np.stack([x, y, z], axis=1)


def cubic_centered(half_extent, a: float) -> np.ndarray:
    """Simple-cubic points with spacing ``a`` covering [-half_extent, half_extent]^3
    (one point at the origin; volume per point a^3)."""
    e = np.broadcast_to(np.asarray(half_extent, np.float64), (3,))
    axes = [a * np.arange(-int(np.ceil(e[d] / a)) - 1, int(np.ceil(e[d] / a)) + 2) for d in range(3)]
    g = np.meshgrid(*axes, indexing="ij")
    return np.stack([c.ravel() for c in g], axis=1)


VOLUME_PER_POINT = {"hcp": 1.0 / np.sqrt(2.0), "cubic": 1.0}  # in units of a^3


def fill_ellipsoid(semi_axes, a: float, kind: str = "hcp") -> np.ndarray:
    """Lattice points inside the ellipsoid with ``semi_axes`` (m), centred at the origin."""
    ax = np.broadcast_to(np.asarray(semi_axes, np.float64), (3,))
    if kind == "hcp":
        pts = hcp_box(ax, a)
    elif kind == "cubic":
        pts = cubic_centered(ax, a)
    else:
        raise ValueError(f"lattice = {kind!r}: choose 'hcp' or 'cubic'")
    inside = np.sum((pts / ax) ** 2, axis=1) <= 1.0
    return pts[inside]


def spacing_for_count(volume: float, count: int, kind: str = "hcp") -> float:
    """Lattice spacing a [m] that puts about ``count`` points in ``volume`` [m^3]."""
    return float((volume / (count * VOLUME_PER_POINT[kind])) ** (1.0 / 3.0))
