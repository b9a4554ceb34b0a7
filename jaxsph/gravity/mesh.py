"""Self-gravity by particle-mesh FFT (isolated boundaries), the fast method for large N."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from jaxsph.constants import G_SI


class MeshGravity(eqx.Module):
    """Particle-mesh gravity with isolated boundaries (Hockney & Eastwood): masses
    deposited on a ``cells``^3 grid spanning the particles (cloud-in-cell), the
    potential as the convolution with the Green's function -G/r on a zero-padded
    (2 cells)^3 grid by FFT, the field by central differences, interpolated back
    with the same cloud-in-cell weights (so there is no self-force and pairwise
    forces are equal and opposite on the mesh).

    O(N + cells^3 log cells) per call, static shapes, differentiable.  Accurate
    beyond a few cells; closer pairs feel a force softened over about a cell
    (the Green's function is -G/sqrt(r^2 + (cell/2)^2)).  The grid follows the
    particles' bounding box, so a few far ejecta coarsen it: choose ``cells`` for
    the extent, and the direct sum for small N (the crossover is in BENCHMARKS.md).
    """

    G: float = G_SI
    cells: int = eqx.field(static=True, default=64)

    def field(self, x, m, h, active):
        n = x.shape[0]
        ng = self.cells
        mj = jnp.where(active, m, 0.0)
        big = jnp.finfo(x.dtype).max
        lo = jnp.min(jnp.where(active[:, None], x, big), axis=0)
        hi = jnp.max(jnp.where(active[:, None], x, -big), axis=0)
        # two spare cells on each side so every stencil (CIC + central difference) stays inside
        size = jnp.max(hi - lo) * (1.0 + 1e-6) + jnp.finfo(x.dtype).tiny
        dx = size / (ng - 4)
        origin = lo - 2.0 * dx
        s = (x - origin) / dx - 0.5  # cell-centred coordinates
        i0 = jnp.clip(jnp.floor(s).astype(jnp.int32), 0, ng - 2)
        f = s - i0
        corners = [(a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1)]

        def weight(a, b, c):
            return ((f[:, 0] if a else 1 - f[:, 0]) * (f[:, 1] if b else 1 - f[:, 1])
                    * (f[:, 2] if c else 1 - f[:, 2]))

        grid = jnp.zeros((ng, ng, ng), x.dtype)
        for a, b, c in corners:
            grid = grid.at[i0[:, 0] + a, i0[:, 1] + b, i0[:, 2] + c].add(mj * weight(a, b, c))
        m2 = 2 * ng
        k = jnp.arange(m2)
        d1 = jnp.minimum(k, m2 - k).astype(x.dtype) * dx
        r2 = d1[:, None, None] ** 2 + d1[None, :, None] ** 2 + d1[None, None, :] ** 2
        green = -1.0 / jnp.sqrt(r2 + (0.5 * dx) ** 2)
        padded = jnp.zeros((m2, m2, m2), x.dtype).at[:ng, :ng, :ng].set(grid)
        phi = jnp.fft.irfftn(jnp.fft.rfftn(padded) * jnp.fft.rfftn(green), s=(m2, m2, m2))[:ng, :ng, :ng]
        gx = -(jnp.roll(phi, -1, 0) - jnp.roll(phi, 1, 0)) / (2 * dx)
        gy = -(jnp.roll(phi, -1, 1) - jnp.roll(phi, 1, 1)) / (2 * dx)
        gz = -(jnp.roll(phi, -1, 2) - jnp.roll(phi, 1, 2)) / (2 * dx)
        acc = jnp.zeros((n, 3), x.dtype)
        pot = jnp.zeros(n, x.dtype)
        for a, b, c in corners:
            w = weight(a, b, c)
            ix, iy, iz = i0[:, 0] + a, i0[:, 1] + b, i0[:, 2] + c
            acc = acc + w[:, None] * jnp.stack([gx[ix, iy, iz], gy[ix, iy, iz], gz[ix, iy, iz]], axis=1)
            pot = pot + w * phi[ix, iy, iz]
        return acc * self.G, pot * self.G

    def acceleration(self, x, m, h, active):
        return self.field(x, m, h, active)[0]
