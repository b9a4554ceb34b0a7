"""Fixed-radius neighbour search: a cell list that builds a padded Verlet list.

Design (measured on the 2-core CPU machine; BENCHMARKS.md, "Against the targets of issue 2"):

* Particles are binned into cells no smaller than the largest cutoff and
  sorted by their linear cell index (x fastest).  The 3 cells of a row along
  x are then one contiguous range of sorted particles, so the 27 neighbour
  cells are 9 index ranges and no dense per-cell buffer is needed.
* Open (unbounded) axes use a grid of fixed *shape* whose origin and cell
  size follow the bulk of the particles (all but the outer 1 % on each
  side, so a few fast ejecta do not stretch every cell) at every build;
  indices are clipped into the grid.  Clipping is monotone and 1-Lipschitz,
  so two particles whose true cells differ by at most one still do after
  clipping: the search stays exact however far the debris spreads, it only
  gets slower (and reports overflow when the per-range capacity no longer
  suffices).
* The list stays exact while every particle has moved less than its budget
  (skin x h, or half its measured clearance when it has no neighbour at
  all; :func:`staleness`).
* The result is a padded list ``idx[i, k]`` (padding = ``i`` itself) of all
  ``j != i`` with ``|x_i - x_j| < 2 max(h_i, h_j) (1 + skin)``.  The criterion is
  symmetric, so ``j in idx[i]`` iff ``i in idx[j]``; the reverse-mode pair
  loop (``pairs``) relies on that.
* Capacities (cells per axis, candidates per range, neighbours per particle)
  are static and chosen eagerly by :func:`allocate`; :func:`build` is pure and
  jittable.  Any capacity overflow is reported in ``NeighborList.overflow``,
  never silently truncated: the driver re-allocates and redoes the work.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from jaxsph.space import Space


@dataclasses.dataclass(frozen=True)
class CellListSpec:
    """Static capacities of one cell-list build (hashable: a jit static arg)."""

    grid: tuple[int, int, int]
    range_capacity: int
    max_neighbors: int
    skin_fraction: float = 0.1
    batch_size: int = 1024
    cells_per_cutoff: int = 1  # c: cells of size cutoff/c, searched +-c cells per axis
    isolated_capacity: int = 256  # isolated particles given their exact clearance per build

    def __post_init__(self):
        if min(self.grid) < 1 or self.range_capacity < 1 or self.max_neighbors < 1:
            raise ValueError(f"CellListSpec: capacities must be >= 1, got {self}")
        if not self.skin_fraction >= 0:
            raise ValueError(f"CellListSpec.skin_fraction must be >= 0, got {self.skin_fraction!r}")


class NeighborList(eqx.Module):
    """A padded Verlet list and what is needed to know when it goes stale.

    ``idx[i, k]`` holds neighbour indices of ``i``; unused slots hold ``i``.
    ``skin`` is the relative skin the list was built with (cutoff 2 max(h_i, h_j)(1 + skin));
    ``budget`` is how far (displacement + 2 x smoothing-length growth, m) each particle may
    move before the list can miss a pair: skin h_ref, or more for isolated particles (see
    :func:`staleness`).
    """

    idx: Int[Array, "n k"]
    x_ref: Float[Array, "n 3"]
    h_ref: Float[Array, " n"]
    skin: Float[Array, ""]
    overflow: Bool[Array, ""]
    max_count: Int[Array, ""]
    max_range: Int[Array, ""]
    count: Int[Array, " n"]
    budget: Float[Array, " n"]

    def mask(self) -> Bool[Array, "n k"]:
        return self.idx != jnp.arange(self.idx.shape[0])[:, None]


def _axis_offsets(periodic: bool, n: int, c: int) -> tuple[int, ...]:
    offs = range(-c, c + 1)
    if not periodic:
        return tuple(offs)
    return tuple(sorted({d % n for d in offs}))


BULK_QUANTILE = 0.01  # open axes: fraction of particles on each side that may lie outside the grid


def _cell_geometry(space: Space, grid, x, active, rc):
    """Per-axis origin and cell size (at least ``rc`` = cutoff / cells_per_cutoff),
    plus a flag when a periodic cell is smaller than that."""
    origins, sizes = [], []
    too_fine = jnp.array(False)
    big = jnp.asarray(jnp.finfo(x.dtype).max, x.dtype)
    for a in range(3):
        if space.periodic[a]:
            cs = jnp.asarray(space.length[a] / grid[a], x.dtype)
            too_fine = too_fine | (cs < rc)
            origins.append(jnp.asarray(space.lo[a], x.dtype))
        else:
            # the grid spans the bulk (BULK_QUANTILE .. 1 - BULK_QUANTILE of the particles) so a
            # few fast ejecta do not stretch every cell; those outside are clipped into the edge
            # cells, which keeps the search exact (see the module docstring)
            xa = jnp.sort(jnp.where(active, x[:, a], big))
            n_act = jnp.sum(active)
            k_lo = jnp.floor(BULK_QUANTILE * (n_act - 1)).astype(jnp.int32)
            k_hi = jnp.maximum(n_act - 1 - k_lo, 0).astype(jnp.int32)
            lo = jnp.where(jnp.any(active), xa[k_lo], 0.0)
            hi = jnp.where(jnp.any(active), xa[k_hi], 0.0)
            cs = jnp.maximum(rc, (hi - lo) / grid[a])
            origins.append(lo)
        sizes.append(cs)
    return origins, sizes, too_fine


def _cell_coords(space: Space, grid, x, origins, sizes):
    coords = []
    for a in range(3):
        if space.periodic[a]:
            s = jnp.mod(x[:, a] - origins[a], space.length[a])
        else:
            s = x[:, a] - origins[a]
        c = jnp.floor(s / sizes[a]).astype(jnp.int32)
        coords.append(jnp.clip(c, 0, grid[a] - 1))
    return coords


@eqx.filter_jit
def build(spec: CellListSpec, space: Space, x: Float[Array, "n 3"], h: Float[Array, " n"],
          active: Bool[Array, " n"]) -> NeighborList:
    """Build the padded neighbour list (jittable; capacities from ``spec``)."""
    n = x.shape[0]
    nx, ny, nz = spec.grid
    ncell = nx * ny * nz
    hmax = jnp.max(jnp.where(active, h, 0.0))
    skin = jnp.asarray(spec.skin_fraction, x.dtype)
    rc = 2.0 * hmax * (1.0 + skin)

    cpc = spec.cells_per_cutoff
    origins, sizes, too_fine = _cell_geometry(space, spec.grid, x, active, rc / cpc)
    cx, cy, cz = _cell_coords(space, spec.grid, x, origins, sizes)
    cid = jnp.where(active, cx + nx * (cy + ny * cz), ncell)
    order = jnp.argsort(cid, stable=True).astype(jnp.int32)
    start = jnp.searchsorted(cid[order], jnp.arange(ncell + 1), side="left").astype(jnp.int32)
    # Candidates are read from cell-sorted copies: contiguous ranges, cache-friendly gathers.
    xs_sorted = [x[order, a] for a in range(3)]
    h_sorted = h[order]
    act_sorted = active[order]

    # Static list of neighbour-cell "ranges": (x-lo offset, x-hi offset, dy, dz).
    if space.periodic[0]:
        xgroups = [(d, d) for d in _axis_offsets(True, nx, cpc)]
    else:
        xgroups = [(-cpc, cpc)]
    ranges = [(xl, xh, dy, dz) for (xl, xh) in xgroups
              for dy in _axis_offsets(space.periodic[1], ny, cpc)
              for dz in _axis_offsets(space.periodic[2], nz, cpc)]
    lr = spec.range_capacity
    k_cap = spec.max_neighbors
    slots = jnp.arange(lr, dtype=jnp.int32)
    xs = [x[:, a] for a in range(3)]

    def per_particle(args):
        i, ci, cj, ck, hi, act = args
        xi = [xs[a][i] for a in range(3)]
        cand, valid, longest = [], [], jnp.int32(0)
        for (xl, xh, dy, dz) in ranges:
            if space.periodic[0]:
                c_lo = c_hi = jnp.mod(ci + xl, nx)
            else:
                c_lo = jnp.maximum(ci + xl, 0)
                c_hi = jnp.minimum(ci + xh, nx - 1)
            ok = jnp.array(True)
            cjj, ckk = cj + dy, ck + dz
            if space.periodic[1]:
                cjj = jnp.mod(cjj, ny)
            else:
                ok = ok & (cjj >= 0) & (cjj < ny)
            if space.periodic[2]:
                ckk = jnp.mod(ckk, nz)
            else:
                ok = ok & (ckk >= 0) & (ckk < nz)
            cjj = jnp.clip(cjj, 0, ny - 1)
            ckk = jnp.clip(ckk, 0, nz - 1)
            base = nx * (cjj + ny * ckk)
            s = start[base + c_lo]
            e = jnp.where(ok, start[base + c_hi + 1], s)
            longest = jnp.maximum(longest, e - s)
            pos = s + slots
            valid.append(pos < e)
            cand.append(jnp.minimum(pos, n - 1))
        pos = jnp.concatenate(cand)
        valid = jnp.concatenate(valid)
        cand = order[pos]
        r2 = 0.0
        for a in range(3):
            d = space.wrap_component(xi[a] - xs_sorted[a][pos], a)
            r2 = r2 + d * d
        cut = 2.0 * jnp.maximum(hi, h_sorted[pos]) * (1.0 + skin)
        mask = valid & act & act_sorted[pos] & (cand != i) & (r2 < cut * cut)
        count = jnp.sum(mask, dtype=jnp.int32)
        (where,) = jnp.nonzero(mask, size=k_cap, fill_value=-1)
        row = jnp.where(where >= 0, cand[jnp.maximum(where, 0)], i)
        return row.astype(jnp.int32), count, longest

    args = (jnp.arange(n, dtype=jnp.int32), cx, cy, cz, h, active)
    idx, count, longest = jax.lax.map(per_particle, args, batch_size=min(spec.batch_size, n))
    max_count = jnp.max(count)
    max_range = jnp.max(longest)
    overflow = too_fine | (max_range > lr) | (max_count > k_cap)
    budget = _isolated_budget(space, x, h, active, count, skin, spec.isolated_capacity)
    return NeighborList(idx=idx, x_ref=x, h_ref=h, skin=skin, overflow=overflow,
                        max_count=max_count, max_range=max_range, count=count, budget=budget)


def _isolated_budget(space: Space, x, h, active, count, skin, capacity: int):
    """skin * h for every particle, and c_i / 2 for up to ``capacity`` isolated ones
    (no neighbour in the list), c_i = min_j (r_ij - 2 max(h_i, h_j)) their exact clearance
    by a brute-force scan (capacity x N distance tests)."""
    n = x.shape[0]
    base = skin * h
    k = min(capacity, n)
    if k == 0:
        return base
    (iso,) = jnp.nonzero(active & (count == 0), size=k, fill_value=-1)
    act_all = active

    def clearance(i):
        ii = jnp.maximum(i, 0)
        d2 = 0.0
        for a in range(3):
            d = space.wrap_component(x[:, a] - x[ii, a], a)
            d2 = d2 + d * d
        gap = jnp.sqrt(d2) - 2.0 * jnp.maximum(h, h[ii])
        gap = jnp.where(act_all & (jnp.arange(n) != ii), gap, jnp.inf)
        return jnp.min(gap)

    c = jax.lax.map(clearance, iso)
    wide = jnp.where(iso >= 0, jnp.maximum(0.5 * c, base[jnp.maximum(iso, 0)]), 0.0)
    # padding entries (iso = -1) must not touch particle n-1: scatter them out of range
    return base.at[jnp.where(iso >= 0, iso, n)].max(wide, mode="drop")


def staleness(nlist: NeighborList, space: Space, x: Float[Array, "n 3"], h: Float[Array, " n"]) -> Float[Array, ""]:
    """Fraction of the skin used up since the build: the list is exact while <= 1.

    A pair missing from the list had ``r0 >= 2 max(h0_i, h0_j)(1 + s)``.  If every
    particle k satisfies ``|dx_k| + 2 max(dh_k, 0) <= s h0_k``, then
    ``r >= r0 - |dx_i| - |dx_j| >= 2 max(h_i, h_j)``: the pair is still outside
    the kernel support.  An isolated particle i (no list neighbour) may instead use
    c_i / 2, c_i = min_j (r0_ij - 2 max(h0_i, h0_j)) >= 2 s max h0: a pair of two such
    particles then needs (c_i + c_j)/2 <= r0_ij - 2 max h0, and a pair with a listed
    particle c_i/2 + s h0_j <= c_i, both true.  This keeps a few fast, lonely ejecta
    (the projectile's remains after an impact) from forcing a rebuild every step.
    The returned value is ``max_k (|dx_k| + 2 dh_k+) / budget_k``.
    """
    d = space.displacement(x, nlist.x_ref)
    dist = jnp.sqrt(jnp.sum(d * d, axis=-1))
    used = (dist + 2.0 * jnp.maximum(h - nlist.h_ref, 0.0)) / nlist.budget
    return jnp.max(jnp.where(jnp.isfinite(used), used, jnp.inf))


def grid_shape(space: Space, x: np.ndarray, h: np.ndarray, active: np.ndarray, skin_fraction: float,
               max_cells: int | None = None, cells_per_cutoff: int = 1) -> tuple[int, int, int]:
    """Cells per axis for the current particle cloud (eager)."""
    n_act = max(int(active.sum()), 1)
    hmax = float(np.max(np.where(active, h, 0.0))) if active.any() else 1.0
    rc = 2.0 * hmax * (1.0 + skin_fraction)
    cell = rc / cells_per_cutoff
    if max_cells is None:
        max_cells = max(8 * n_act, 64)
    dims = []
    for a in range(3):
        if space.periodic[a]:
            na = int(math.floor(space.length[a] / cell * (1.0 - 1e-9)))
            if space.length[a] < 2.0 * rc:
                raise ValueError(
                    f"periodic axis {a}: box length {space.length[a]:g} m is shorter than twice the "
                    f"cutoff {rc:g} m (2*(2h_max)(1+skin)); enlarge the box or reduce h")
            dims.append(na)
        else:
            xa = np.sort(x[active, a]) if active.any() else np.zeros(1)
            k = int(math.floor(BULK_QUANTILE * (len(xa) - 1)))
            extent = float(xa[len(xa) - 1 - k] - xa[k])
            dims.append(max(1, int(math.floor(extent / cell))))
    # Keep the cell-start array O(N): coarsen open axes if the cloud is sparse.
    while dims[0] * dims[1] * dims[2] > max_cells:
        a = int(np.argmax([d if not space.periodic[i] else 0 for i, d in enumerate(dims)]))
        if space.periodic[a] or dims[a] == 1:
            break
        dims[a] = max(1, dims[a] // 2)
    return tuple(dims)


def allocate(space: Space, x, h, active=None, *, skin_fraction: float = 0.1, headroom: float = 1.25,
             batch_size: int = 1024, cells_per_cutoff: int = 1,
             minimum: CellListSpec | None = None) -> tuple[CellListSpec, NeighborList]:
    """Choose capacities for the current particles and build the list (eager).

    Runs cheap trial builds to measure the longest candidate range and the
    largest neighbour count exactly, then sizes both with ``headroom``.
    ``minimum`` (the spec that just overflowed) keeps capacities from shrinking,
    so a run's re-allocations converge instead of alternating (each one is a
    recompilation).
    """
    x = jnp.asarray(x)
    h = jnp.asarray(h)
    active = jnp.ones(x.shape[0], bool) if active is None else jnp.asarray(active)
    grid = grid_shape(space, np.asarray(x), np.asarray(h), np.asarray(active), skin_fraction,
                      cells_per_cutoff=cells_per_cutoff)
    spec = CellListSpec(grid, 1, 1, skin_fraction, batch_size, cells_per_cutoff)
    nl = build(spec, space, x, h, active)
    spec = dataclasses.replace(spec, range_capacity=max(1, int(math.ceil(int(nl.max_range) * headroom))))
    nl = build(spec, space, x, h, active)
    spec = dataclasses.replace(spec, max_neighbors=max(1, int(math.ceil(int(nl.max_count) * headroom))))
    if minimum is not None:
        spec = dataclasses.replace(spec, range_capacity=max(spec.range_capacity, minimum.range_capacity),
                                   max_neighbors=max(spec.max_neighbors, minimum.max_neighbors))
    nl = build(spec, space, x, h, active)
    if bool(nl.overflow):  # cannot happen with exact trial counts; guard against logic errors
        raise RuntimeError(f"neighbour list overflow right after allocation: {spec}")
    return spec, nl


__all__ = ["CellListSpec", "NeighborList", "build", "allocate", "staleness", "grid_shape"]
