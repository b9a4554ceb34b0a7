"""How fast XLA:CPU gathers neighbour fields in the pair loop's layout, by layout and precision (issue 16).

    python benchmarks/gather_layouts.py [--particles 10000] [--slots 168] [--fields 16] [--precision float64]

The solid pair pass of the seed case gathers 16 per-particle fields for each of 168 slots of
every particle and is bound by those gathers, not by arithmetic (``profile_step.py``).  This
times the same gathers with a trivial reduction in place of the physics, inside the same
``lax.map`` over blocks of particles, for:

    separate        one gather per field from its own 1-D array (the layout of ``sph.pairs``)
    rows            one gather of rows from an (n, fields) matrix
    sorted hint     separate, with ``indices_are_sorted`` and ``promise_in_bounds``
    block 256/4096  separate, other block sizes than the default 1 024

The list is a synthetic one with the locality of a cell-sorted lattice (neighbour indices within
+-600 of the particle, sorted per row).  Prints the best of five warm calls and gathered elements
per second.
"""

from __future__ import annotations

import argparse
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--particles", type=int, default=10000)
    ap.add_argument("--slots", type=int, default=168)
    ap.add_argument("--fields", type=int, default=16)
    ap.add_argument("--precision", choices=["float64", "float32"], default="float64")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", args.precision == "float64")
    import jax.numpy as jnp
    import numpy as np

    n, k, nf = args.particles, args.slots, args.fields
    rng = np.random.default_rng(0)
    idx = np.clip(np.arange(n)[:, None] + rng.integers(-600, 600, (n, k)), 0, n - 1).astype(np.int32)
    idx = jnp.asarray(np.sort(idx, axis=1))
    dtype = jnp.float64 if args.precision == "float64" else jnp.float32
    fields = [jnp.asarray(rng.random(n), dtype) for _ in range(nf)]

    def loop(gather_all, block=1024):
        def run(idx, fields):
            def per_block(row):
                g = gather_all(fields, row)
                return jnp.sum(sum(v * (c + 1) for c, v in enumerate(g)), -1)

            return jax.lax.map(per_block, idx, batch_size=block)

        return jax.jit(run)

    def separate(fields, row):
        return [v[row] for v in fields]

    def hinted(fields, row):
        return [v.at[row].get(mode="promise_in_bounds", indices_are_sorted=True) for v in fields]

    def rows(fields, row):
        g = jnp.stack(fields, axis=1)[row]
        return [g[..., c] for c in range(len(fields))]

    variants = {"separate": loop(separate), "rows": loop(rows), "sorted hint": loop(hinted),
                "block 256": loop(separate, 256), "block 4096": loop(separate, 4096)}
    print(f"{n} particles x {k} slots x {nf} fields, {args.precision}, {jax.devices()[0].platform}")
    for name, f in variants.items():
        jax.block_until_ready(f(idx, fields))
        best = float("inf")
        for _ in range(5):
            t0 = time.perf_counter()
            jax.block_until_ready(f(idx, fields))
            best = min(best, time.perf_counter() - t0)
        print(f"  {name:12s} {1e3 * best:7.1f} ms   {n * k * nf / best / 1e6:6.0f} M gathered elements/s")


if __name__ == "__main__":
    main()
