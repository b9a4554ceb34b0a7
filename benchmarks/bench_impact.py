"""The seed-1km impact through its fragmentation phase: wall time, steps,
particle-updates per second and peak memory (issue 4).

    python benchmarks/bench_impact.py --particles 20000 [--precision float32] [--end-time 1.25]
        [--stress-limit 0.5] [--out DIR] [--compile-cache DIR] [--skip-analysis]

The run is ``jaxsph run --preset seed-1km`` with the given overrides (the
default end is the preset's automatic criterion: damage settled, see
jaxsph.impact.runner).  Particle-updates per second = particles x steps / wall time
of the stepping (compilation included, as a user sees it; the first
segment's compile time is printed separately).  Peak memory is the process's
maximum resident set size.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import tempfile
import time
import tomllib

from jaxsph.impact import config, runner


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--particles", type=int, default=20000)
    ap.add_argument("--precision", choices=["float64", "float32"], default="float64")
    ap.add_argument("--end-time", type=float, dest="end_time", help="fixed end [s] instead of the auto criterion")
    ap.add_argument("--stress-limit", type=float, default=0.0, dest="stress_limit",
                    help="OpenSPH-style stress time-step criterion factor (0 = off, the default)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a config key (TOML value), e.g. --set physics.damage_limit=0")
    ap.add_argument("--out", help="run directory (default: a temporary one)")
    ap.add_argument("--progress", action="store_true")
    ap.add_argument("--skip-analysis", action="store_true", dest="skip_analysis",
                    help="no fragment analysis at the end (its bound-mass potential is a direct sum over the "
                         "largest clump: hours at 1e6 particles)")
    ap.add_argument("--compile-cache", dest="compile_cache", metavar="DIR",
                    help="keep compiled programs in DIR (jaxsph.compile_cache; run twice to see a warm start)")
    args = ap.parse_args(argv)
    if args.compile_cache:
        from jaxsph import compile_cache

        compile_cache.enable(args.compile_cache)
    raw = config.preset("seed-1km", args.particles)
    raw["run"]["precision"] = args.precision
    if args.end_time:
        raw["run"]["end_time"] = args.end_time
    raw.setdefault("physics", {})["stress_limit"] = args.stress_limit
    for item in args.set:
        key, _, value = item.partition("=")
        section, _, name = key.rpartition(".")
        table = raw
        for part in section.split("."):
            table = table.setdefault(part, {})
        table[name] = tomllib.loads(f"v = {value}")["v"]
    text = config.to_text(raw, "bench_impact")
    cfg = config.loads(text)
    out = args.out or tempfile.mkdtemp(prefix="bench-impact-")
    t0 = time.perf_counter()
    res = runner.run(cfg, text, out, progress=args.progress)
    wall = time.perf_counter() - t0
    n = res["info"]["particles"]
    rows = res["history"]
    first = rows[1]["wall_s"] if len(rows) > 1 else float("nan")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # MiB (Linux reports KiB)
    result = {"particles": n, "precision": args.precision, "t_end_s": res["t"], "stop": res["stop"],
              "steps": res["steps"], "wall_s": round(wall, 1), "first_output_wall_s": round(first, 1),
              "particle_updates_per_s": n * res["steps"] / wall, "peak_rss_MiB": round(peak),
              "mean_damage_end": rows[-1]["mean_damage"], "energy_error_end": rows[-1]["E_tot"] / rows[0]["E_tot"] - 1,
              "stress_limit": args.stress_limit, "overrides": args.set,
              "compile_cache": args.compile_cache,
              "largest_remnant_fof_fraction": None, "bound_mass_fraction": None, "machine": f"{platform.node()} {platform.processor()} "
                                                          f"{os.cpu_count()} cores", "out": out}
    if not args.skip_analysis:
        from jaxsph.impact.model import run_inputs
        from jaxsph.post import analysis

        summ = analysis.analyze_run(out, **run_inputs(out), plots=False)
        result["largest_remnant_fof_fraction"] = summ["largest_remnant_fof_fraction"]
        result["bound_mass_fraction"] = summ["bound_mass_fraction"]
        result["n_fragments"] = summ["n_fragments"]
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
