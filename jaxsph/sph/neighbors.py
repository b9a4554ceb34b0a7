"""Fixed-radius neighbour search: a cell list that builds a padded Verlet list.

Design (measured on the 2-core CPU machine; BENCHMARKS.md, "Against the targets of issue 2"):

* Particles are binned into cells no smaller than the largest cutoff and
  sorted by their linear cell index (x fastest).  "Largest" leaves out the
  ``wide_capacity`` particles of largest h: in the seed case one particle of
  1.55x the common h made every cell 3.7x larger by volume (a build of 1.5 s
  instead of 0.32 s at 1e4 particles).  Those *wide* particles stay out of
  the cells; each gets its row from a brute-force scan and every other
  particle tests them directly, so the list is the same set of pairs.  The 3 cells of a row along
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
from jaxsph.sph.blocks import map_in_blocks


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
    wide_capacity: int = 128  # particles of the largest h kept out of the cells (``build``)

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


def _r2(space: Space, dx: list):
    """|dx|^2 from the three components of a separation (minimum image on periodic axes)."""
    r2 = 0.0
    for a in range(3):
        d = space.wrap_component(dx[a], a)
        r2 = r2 + d * d
    return r2


def first_true(mask: Bool[Array, " c"], size: int, word_bits: int | None = None) -> Int[Array, " size"]:
    """Positions of the first ``size`` True entries of ``mask``, in order, padded with -1:
    ``jnp.nonzero(mask, size=size, fill_value=-1)[0]``, computed on the mask packed into words.

    ``jnp.nonzero`` with a size is a cumulative sum over the whole mask plus a scatter; over a
    list build's ~2 000 candidates per particle it was 3/4 of the build (BENCHMARKS.md, issue 16).
    Here the mask is packed into 64-bit words (32-bit without ``jax_enable_x64``), each output
    slot finds its word by comparing against the words' cumulative popcounts, and the bit within
    the word by a binary search on popcounts of its halves: work per slot ~ log2(word_bits) plus
    a compare per word, nothing proportional to the mask's length but the packing.
    """
    if word_bits is None:
        word_bits = 64 if jax.config.jax_enable_x64 else 32
    udt = {64: jnp.uint64, 32: jnp.uint32}[word_bits]
    c = mask.shape[-1]
    n_words = -(-c // word_bits)
    bits = jnp.pad(mask, (0, n_words * word_bits - c)).reshape(n_words, word_bits).astype(udt)
    words = jnp.sum(bits << jnp.arange(word_bits, dtype=udt), axis=1, dtype=udt)  # distinct bits: sum = or
    per_word = jax.lax.population_count(words).astype(jnp.int32)
    through = jnp.cumsum(per_word)  # set bits in words 0..q
    j = jnp.arange(size, dtype=jnp.int32)
    q = jnp.sum(through[None, :] <= j[:, None], axis=1, dtype=jnp.int32)  # word of the j-th set bit
    qc = jnp.minimum(q, n_words - 1)
    r = j - (through[qc] - per_word[qc])  # rank of that bit within its word
    w = words[qc]
    pos = jnp.zeros(size, jnp.int32)
    half = word_bits // 2
    while half:
        low = jax.lax.population_count(w & udt((1 << half) - 1)).astype(jnp.int32)
        up = r >= low
        r = jnp.where(up, r - low, r)
        w = jnp.where(up, w >> udt(half), w)
        pos = pos + jnp.where(up, half, 0)
        half //= 2
    return jnp.where(q < n_words, qc * word_bits + pos, -1)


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


def _cell_h(h, active, wide_capacity: int, xp=jnp):
    """The smoothing length the cells are sized for: the largest ``h`` once the
    ``wide_capacity`` largest are set aside (at least the smallest active ``h``), so a few
    particles of large ``h`` do not coarsen every cell.  Works on numpy and jax arrays."""
    n = h.shape[0]
    hs = xp.sort(xp.where(active, h, -xp.inf))[::-1]
    lowest = xp.min(xp.where(active, h, xp.inf))
    return xp.where(xp.any(active), xp.maximum(hs[min(wide_capacity, n - 1)], lowest), 1.0)


class _Binning(eqx.Module):
    """Particles sorted by cell: what :func:`build` and :func:`longest_range` share."""

    h_cell: Float[Array, ""]
    wide: Bool[Array, " n"]
    narrow: Bool[Array, " n"]
    too_fine: Bool[Array, ""]
    cell: tuple  # (cx, cy, cz) of every particle, clipped into the grid
    order: Int[Array, " n"]  # particle at each sorted position
    rank: Int[Array, " n"]  # sorted position of each particle
    start: Int[Array, " ncell+1"]  # first sorted position of each cell (wide and inactive last)


def _bin(spec: CellListSpec, space: Space, x, h, active) -> _Binning:
    n = x.shape[0]
    nx, ny, nz = spec.grid
    ncell = nx * ny * nz
    h_cell = _cell_h(h, active, min(spec.wide_capacity, n))
    wide = active & (h > h_cell)
    narrow = active & ~wide
    rc = 2.0 * h_cell * (1.0 + spec.skin_fraction)
    origins, sizes, too_fine = _cell_geometry(space, spec.grid, x, active, rc / spec.cells_per_cutoff)
    cx, cy, cz = _cell_coords(space, spec.grid, x, origins, sizes)
    # only narrow particles are binned: every candidate range holds narrow particles only, so
    # no per-candidate activity test (and its gather) is needed
    cid = jnp.where(narrow, cx + nx * (cy + ny * cz), ncell)
    order = jnp.argsort(cid, stable=True).astype(jnp.int32)
    rank = jnp.zeros(n, jnp.int32).at[order].set(jnp.arange(n, dtype=jnp.int32))
    start = jnp.searchsorted(cid[order], jnp.arange(ncell + 1), side="left").astype(jnp.int32)
    return _Binning(h_cell, wide, narrow, too_fine, (cx, cy, cz), order, rank, start)


def _ranges(spec: CellListSpec, space: Space, start, ci, cj, ck) -> list:
    """(first, end) sorted positions of the candidate ranges of a particle in cell (ci, cj, ck):
    the 3 (2c+1 with ``cells_per_cutoff`` c) cells of a row along x are one contiguous range.
    Broadcasts over arrays of cells."""
    nx, ny, nz = spec.grid
    cpc = spec.cells_per_cutoff
    if space.periodic[0]:
        xgroups = [(d, d) for d in _axis_offsets(True, nx, cpc)]
    else:
        xgroups = [(-cpc, cpc)]
    out = []
    for (xl, xh) in xgroups:
        for dy in _axis_offsets(space.periodic[1], ny, cpc):
            for dz in _axis_offsets(space.periodic[2], nz, cpc):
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
                base = nx * (jnp.clip(cjj, 0, ny - 1) + ny * jnp.clip(ckk, 0, nz - 1))
                s = start[base + c_lo]
                out.append((s, jnp.where(ok, start[base + c_hi + 1], s)))
    return out


@eqx.filter_jit
def longest_range(spec: CellListSpec, space: Space, x: Float[Array, "n 3"], h: Float[Array, " n"],
                  active: Bool[Array, " n"]) -> Int[Array, ""]:
    """The longest candidate range of any narrow particle: the ``range_capacity`` that
    :func:`build` needs with ``spec.grid`` (cheap: no distance test)."""
    b = _bin(spec, space, x, h, active)
    longest = jnp.zeros(x.shape[0], jnp.int32)
    for s, e in _ranges(spec, space, b.start, *b.cell):
        longest = jnp.maximum(longest, e - s)
    return jnp.max(jnp.where(b.narrow, longest, 0))


@eqx.filter_jit
def build(spec: CellListSpec, space: Space, x: Float[Array, "n 3"], h: Float[Array, " n"],
          active: Bool[Array, " n"]) -> NeighborList:
    """Build the padded neighbour list (jittable; capacities from ``spec``).

    Cells are sized for :func:`_cell_h`; the (at most ``spec.wide_capacity``) active
    particles of larger ``h`` are *wide*: they are left out of the cells, their rows are
    found by a brute-force scan over all particles, and every other particle tests them
    directly, so the list is the same set of pairs as with cells sized for the largest ``h``.
    """
    return _cell_list(spec, space, x, h, active, rows=True)


@eqx.filter_jit
def max_count(spec: CellListSpec, space: Space, x: Float[Array, "n 3"], h: Float[Array, " n"],
              active: Bool[Array, " n"]) -> Int[Array, ""]:
    """The largest neighbour count of :func:`build`'s list, exact whatever ``spec.max_neighbors``
    is: the same search without the rows, budgets or compaction, a smaller program to compile for
    :func:`allocate`'s sizing (it compiled a whole trial build before)."""
    return _cell_list(spec, space, x, h, active, rows=False)


def _cell_list(spec: CellListSpec, space: Space, x, h, active, rows: bool):
    n = x.shape[0]
    skin = jnp.asarray(spec.skin_fraction, x.dtype)
    w_cap = min(spec.wide_capacity, n)
    b = _bin(spec, space, x, h, active)
    order, rank, narrow = b.order, b.rank, b.narrow
    # Candidates are read from cell-sorted copies: contiguous ranges, cache-friendly gathers.
    xs_sorted = [x[order, a] for a in range(3)]
    h_sorted = h[order]

    # the wide particles, tested by every narrow one (padding entries: -1, never within reach)
    (wid,) = jnp.nonzero(b.wide, size=w_cap, fill_value=-1)
    w_ok = wid >= 0
    xw = [jnp.where(w_ok, x[jnp.maximum(wid, 0), a], jnp.inf) for a in range(3)]
    hw = jnp.where(w_ok, h[jnp.maximum(wid, 0)], 0.0)

    lr = spec.range_capacity
    k_cap = spec.max_neighbors
    slots = jnp.arange(lr, dtype=jnp.int32)
    xs = [x[:, a] for a in range(3)]

    def per_particle(args):
        i, ci, cj, ck, hi, mine = args
        xi = [xs[a][i] for a in range(3)]
        cand, valid, longest = [], [], jnp.int32(0)
        for s, e in _ranges(spec, space, b.start, ci, cj, ck):
            longest = jnp.maximum(longest, e - s)
            pos = s + slots
            valid.append(pos < e)
            cand.append(jnp.minimum(pos, n - 1))
        pos = jnp.concatenate(cand)
        valid = jnp.concatenate(valid)

        def within(dx, hj):
            cut = 2.0 * jnp.maximum(hi, hj) * (1.0 + skin)
            return _r2(space, dx) < cut * cut

        near = valid & (pos != rank[i]) & within([xi[a] - xs_sorted[a][pos] for a in range(3)], h_sorted[pos])
        near_w = w_ok & within([xi[a] - xw[a] for a in range(3)], hw)
        mask = mine & jnp.concatenate([near, near_w])
        count = jnp.sum(mask, dtype=jnp.int32)
        if not rows:
            return None, count, longest
        where = first_true(mask, k_cap)
        c = pos.shape[0]
        from_cells = order[pos[jnp.clip(where, 0, c - 1)]]
        from_wide = wid[jnp.clip(where - c, 0, w_cap - 1)]
        row = jnp.where(where < 0, i, jnp.where(where < c, from_cells, from_wide))
        return row.astype(jnp.int32), count, longest

    args = (jnp.arange(n, dtype=jnp.int32), *b.cell, h, narrow)
    idx, count, longest = map_in_blocks(per_particle, args, spec.batch_size)  # idx None without rows

    def wide_row(w):
        ww = jnp.maximum(w, 0)
        cut = 2.0 * jnp.maximum(h, h[ww]) * (1.0 + skin)
        r2 = _r2(space, [x[:, a] - x[ww, a] for a in range(3)])
        mask = (w >= 0) & active & (jnp.arange(n) != ww) & (r2 < cut * cut)
        if not rows:
            return None, jnp.sum(mask, dtype=jnp.int32)
        where = first_true(mask, k_cap)
        return jnp.where(where < 0, ww, where).astype(jnp.int32), jnp.sum(mask, dtype=jnp.int32)

    rows_w, count_w = map_in_blocks(wide_row, wid, 64)
    at = jnp.where(w_ok, wid, n)  # padding entries scatter out of range (dropped)
    count = count.at[at].set(count_w, mode="drop")
    max_count = jnp.max(count)
    if not rows:
        return max_count
    idx = idx.at[at].set(rows_w, mode="drop")
    max_range = jnp.max(jnp.where(narrow, longest, 0))
    overflow = b.too_fine | (max_range > lr) | (max_count > k_cap)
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
        gap = jnp.sqrt(_r2(space, [x[:, a] - x[ii, a] for a in range(3)])) - 2.0 * jnp.maximum(h, h[ii])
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
               max_cells: int | None = None, cells_per_cutoff: int = 1,
               wide_capacity: int = CellListSpec.wide_capacity) -> tuple[int, int, int]:
    """Cells per axis for the current particle cloud (eager), sized as :func:`build` sizes them."""
    n_act = max(int(active.sum()), 1)
    hmax = float(np.max(np.where(active, h, 0.0))) if active.any() else 1.0
    rc = 2.0 * hmax * (1.0 + skin_fraction)  # a wide particle's cutoff, for the periodic check
    cell = 2.0 * float(_cell_h(h, active, wide_capacity, np)) * (1.0 + skin_fraction) / cells_per_cutoff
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

    Measures the longest candidate range (:func:`longest_range`) and the largest neighbour
    count (:func:`max_count`) exactly, then sizes both with ``headroom``.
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
    longest = int(longest_range(spec, space, x, h, active))
    spec = dataclasses.replace(spec, range_capacity=max(1, int(math.ceil(longest * headroom))))
    most = int(max_count(spec, space, x, h, active))
    spec = dataclasses.replace(spec, max_neighbors=max(1, int(math.ceil(most * headroom))))
    if minimum is not None:
        spec = dataclasses.replace(spec, range_capacity=max(spec.range_capacity, minimum.range_capacity),
                                   max_neighbors=max(spec.max_neighbors, minimum.max_neighbors))
    nl = build(spec, space, x, h, active)
    if bool(nl.overflow):  # cannot happen with exact trial counts; guard against logic errors
        raise RuntimeError(f"neighbour list overflow right after allocation: {spec}")
    return spec, nl


def covering(space: Space, specs) -> CellListSpec:
    """One spec for the members of a batch (``engine.Lockstep``), so that they share one compiled
    program: the largest capacities, the finest grid on open axes (cells stay at least one cutoff
    wide there, so it is exact) and the coarsest on periodic ones (a periodic cell is L / grid and
    must hold the largest member's cutoff).  The candidate-range capacity was measured on each
    member's own grid; on another grid a range can be longer, and a build that overflows says so
    (``NeighborList.overflow``: the caller re-allocates), never silently."""
    specs = list(specs)
    if not specs:
        raise ValueError("covering: no specs")
    first = specs[0]
    for s in specs[1:]:
        if (s.skin_fraction, s.batch_size, s.cells_per_cutoff) != (first.skin_fraction, first.batch_size,
                                                                     first.cells_per_cutoff):
            raise ValueError(f"covering: specs differ in skin, batch size or cells per cutoff: {first} and {s}")
    grid = tuple((min if space.periodic[a] else max)(s.grid[a] for s in specs) for a in range(3))
    return dataclasses.replace(first, grid=grid,
                               range_capacity=max(s.range_capacity for s in specs),
                               max_neighbors=max(s.max_neighbors for s in specs),
                               isolated_capacity=max(s.isolated_capacity for s in specs),
                               wide_capacity=max(s.wide_capacity for s in specs))


__all__ = ["CellListSpec", "NeighborList", "build", "allocate", "longest_range", "max_count", "staleness",
           "grid_shape", "covering"]
