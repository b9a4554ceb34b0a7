"""Self-gravity: evaluations per second of the direct sum, the Barnes-Hut tree
(issue 5) and the particle-mesh method (issue 4), and the force errors of the
tree and the mesh against the direct sum.

    python benchmarks/bench_gravity.py --n 10000 100000 [--theta 0.5] [--cells 64] [--x64]

Particles fill a uniform sphere (an HCP lattice, as the impact scenarios).
The errors are over all particles: RMS of |a - a_direct| divided by the RMS of
|a_direct|, and the largest per-particle |a - a_direct| / RMS |a_direct| (a
per-particle relative error is meaningless at the centre of a uniform sphere,
where a -> 0).
Timings are after compilation, best of 3 (one call for the direct sum at
N >= 1e5).  Peak memory is the process's maximum RSS so far.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import jax


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[10000, 100000])
    ap.add_argument("--cells", type=int, nargs="+", default=[64])
    ap.add_argument("--theta", type=float, nargs="*", default=[0.5], help="tree opening angles (none: no tree)")
    ap.add_argument("--x64", action="store_true")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", args.x64)
    import numpy as np

    from jaxsph import gravity
    from jaxsph.gravity import tree
    from jaxsph.impact import scenario
    from jaxsph.materials.library import MaterialSet, material

    mats = MaterialSet((material("basalt"),))
    for n in args.n:
        st = scenario.build([scenario.Body("t", "basalt", radius=500.0, particles=n)], mats,
                            jax.random.key(0)).state

        def timed(g, reps):
            f = jax.jit(lambda x, m, h, a: g.field(x, m, h, a))
            t0 = time.perf_counter()
            out = jax.block_until_ready(f(st.x, st.m, st.h, st.active))
            compile_s = time.perf_counter() - t0
            best = float("inf")
            for _ in range(reps):
                t0 = time.perf_counter()
                jax.block_until_ready(f(st.x, st.m, st.h, st.active))
                best = min(best, time.perf_counter() - t0)
            return out, best, compile_s

        (a_d, _), t_d, c_d = timed(gravity.DirectGravity(), 1 if st.n >= 100000 else 3)
        a_d = np.asarray(a_d, np.float64)
        rms = np.sqrt(np.mean(np.sum(a_d**2, axis=1)))
        row = {"n": st.n, "dtype": str(st.x.dtype), "direct_s": t_d, "direct_evals_per_s": 1 / t_d,
               "direct_compile_s": c_d, "direct_particle_updates_per_s": st.n / t_d}
        for theta in args.theta:
            (a_t, _), t_t, c_t = timed(tree.TreeGravity(theta=theta), 1 if st.n >= 100000 else 3)
            err = np.linalg.norm(np.asarray(a_t, np.float64) - a_d, axis=1)
            key = f"tree{theta:g}"
            row.update({f"{key}_s": t_t, f"{key}_evals_per_s": 1 / t_t, f"{key}_compile_s": c_t,
                        f"{key}_rms_rel_error": float(np.sqrt(np.mean(err**2)) / rms),
                        f"{key}_max_rel_error": float(err.max() / rms), f"{key}_particle_updates_per_s": st.n / t_t})
        for cells in args.cells:
            (a_m, _), t_m, c_m = timed(gravity.MeshGravity(cells=cells), 3)
            err = np.linalg.norm(np.asarray(a_m, np.float64) - a_d, axis=1)
            row[f"mesh{cells}_s"] = t_m
            row[f"mesh{cells}_evals_per_s"] = 1 / t_m
            row[f"mesh{cells}_rms_rel_error"] = float(np.sqrt(np.mean(err**2)) / rms)
            row[f"mesh{cells}_max_rel_error"] = float(err.max() / rms)
        row["peak_rss_MiB"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
