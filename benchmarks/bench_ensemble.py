"""An ensemble of whole impacts against the same members run as separate ``jaxsph impact`` processes
(issue 18): wall time, SPH particle-steps per second and peak memory of each.

    python benchmarks/bench_ensemble.py --particles 1000 --members 8 [--nbody-end-time T] [--out DIR]
        [--skip-sequential] [--batch N]

The members are the seed-1km preset at ``--members`` angles spread over [0, 75] deg, one flaw seed.
Ensemble: ``jaxsph ensemble --preset seed-1km --particles N --angles ...`` in one process.  Sequential:
for each member, its own config (the ensemble's ``members/NNN/config.toml``) run by ``jaxsph impact`` in
a new process, one after the other -- what a user does today.  Each mode starts from its own empty
compile cache (``JAXSPH_CACHE_DIR``); the sequential runs share theirs, so from the second run on they
load compiled programs from disk as a user's repeated runs do.  Peak memory is each process's maximum
resident set size (``os.wait4``).  Throughput ratio = sequential wall / ensemble wall (> 1: the
ensemble is faster).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

CLI = [sys.executable, "-c", "import sys; from jaxsph.cli import main; sys.exit(main())"]


def _run(cmd: list[str], cache: str) -> tuple[float, float, int]:
    """(wall s, peak RSS MiB, exit code) of one child process."""
    env = dict(os.environ, JAXSPH_CACHE_DIR=cache)
    t = time.perf_counter()
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t
    err = p.stderr.read()
    code = os.waitstatus_to_exitcode(status)
    if code:
        sys.stderr.write(err[-3000:])
    return wall, usage.ru_maxrss / 1024.0, code


def _particle_steps(run_dir: str) -> float:
    import csv

    with open(os.path.join(run_dir, "diagnostics.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    with open(os.path.join(run_dir, "run.json")) as f:
        n = json.load(f)["particles"]
    return float(n) * float(rows[-1]["step"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--particles", type=int, default=1000)
    ap.add_argument("--members", type=int, default=8)
    ap.add_argument("--nbody-end-time", type=float, dest="nbody_end_time",
                    help="[reaccumulation] end_time [s] (default: the preset's, 1 day)")
    ap.add_argument("--out", help="directory for both modes' outputs (default: a temporary one)")
    ap.add_argument("--skip-sequential", action="store_true", dest="skip_sequential")
    ap.add_argument("--batch", help="the ensemble's --batch (members whose fragmentation phases step together; "
                                    "default auto: one after the other on a CPU)")
    args = ap.parse_args(argv)
    out = args.out or tempfile.mkdtemp(prefix="bench-ensemble-")
    os.makedirs(out, exist_ok=True)
    k = args.members
    angles = [round(75.0 * i / max(1, k - 1), 3) for i in range(k)]
    extra = ["--nbody-end-time", str(args.nbody_end_time)] if args.nbody_end_time else []
    ens = os.path.join(out, "ensemble")
    cmd = CLI + ["ensemble", "--preset", "seed-1km", "--particles", str(args.particles), "--angles",
                 ",".join(f"{a:g}" for a in angles), "--out", ens, "--quiet"] + extra
    if args.batch:
        cmd += ["--batch", args.batch]
    print(f"# {platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
          f"seed-1km at {args.particles} target particles, {k} members, angles {angles}", flush=True)
    wall_e, rss_e, code = _run(cmd, tempfile.mkdtemp(prefix="cache-ens-", dir=out))
    if code:
        print(f"ensemble failed with exit code {code}")
        return 1
    members = sorted(os.listdir(os.path.join(ens, "members")))
    steps = sum(_particle_steps(os.path.join(ens, "members", m)) for m in members)
    sph_wall = 0.0
    for m in members:
        with open(os.path.join(ens, "members", m, "outcome.json")) as f:
            sph_wall += json.load(f)["sph_wall_s"]
    rows = [{"mode": f"ensemble (one process, --batch {args.batch or 'auto'})", "members": k, "wall_s": wall_e, "peak_rss_MiB": rss_e,
             "sph_particle_steps_per_s": steps / sph_wall}]
    print(f"ensemble: {wall_e:.1f} s wall, peak RSS {rss_e:.0f} MiB, SPH phase {sph_wall:.1f} s "
          f"({steps / sph_wall:.3g} particle-steps/s)", flush=True)
    if not args.skip_sequential:
        cache = tempfile.mkdtemp(prefix="cache-seq-", dir=out)
        wall_s, rss_s, sph_s, steps_s, each = 0.0, 0.0, 0.0, 0.0, []
        for m in members:
            run_dir = os.path.join(out, "sequential", m)
            w, r, code = _run(CLI + ["impact", os.path.join(ens, "members", m, "config.toml"), "--out", run_dir,
                                     "--quiet"], cache)
            if code:
                print(f"sequential member {m} failed with exit code {code}")
                return 1
            with open(os.path.join(run_dir, "outcome.json")) as f:
                o = json.load(f)
            with open(os.path.join(ens, "members", m, "outcome.json")) as f:
                same = json.load(f)["M_LR_over_M_tot"] == o["M_LR_over_M_tot"]
            wall_s += w
            rss_s = max(rss_s, r)
            sph_s += o["sph_wall_s"]
            steps_s += _particle_steps(run_dir)
            each.append(w)
            print(f"  sequential {m}: {w:.1f} s, peak RSS {r:.0f} MiB, M_LR/M_tot equal to the member's: {same}",
                  flush=True)
        rows.append({"mode": "sequential `jaxsph impact` processes", "members": k, "wall_s": wall_s,
                     "peak_rss_MiB": rss_s, "sph_particle_steps_per_s": steps_s / sph_s})
        print(f"sequential: {wall_s:.1f} s wall (runs {', '.join(f'{w:.0f}' for w in each)} s), peak RSS "
              f"{rss_s:.0f} MiB, SPH {steps_s / sph_s:.3g} particle-steps/s")
        print(f"throughput ratio (sequential / ensemble wall): {wall_s / wall_e:.2f}")
    print("\n| mode | members | wall [s] | peak RSS [MiB] | SPH particle-steps/s |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['mode']} | {r['members']} | {r['wall_s']:.1f} | {r['peak_rss_MiB']:.0f} | "
              f"{r['sph_particle_steps_per_s']:.3g} |")
    with open(os.path.join(out, "bench_ensemble.json"), "w") as f:
        json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
