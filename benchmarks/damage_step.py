"""The damage-limited time step against the fracture history (issue 16): the seed-1km case with
the damage step's factor f and floor d_min varied, and d integrated over a step by the
trapezoid or by the flaw count followed through the step (``physics.damage_integration``).

    python benchmarks/damage_step.py [--particles 10000] [--end-time 0.25] [--interval 0.02]
        [--variants trapezoid:0.35:0.005 trapezoid:0.7:0.01 activation:0.7:0.03 ...]
        [--reference trapezoid:0.35:0.005] [--out DIR]

Each variant is INTEGRATION:F:D_MIN (F = 0: no damage step).  The variants run one after the
other in this process (the first compiles; later ones with the same integration reuse its
programs).  Printed per variant: steps to the end, the SPH phase's wall time, the mass-weighted
mean D at every output, and the per-particle mean |D - D_ref| against the reference variant at
every output (the fragment pattern's norm; the reference is the first variant unless given).
A JSON summary goes to DIR/damage_step.json.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from jaxsph import io
from jaxsph.impact import config, runner


def variant_config(spec: str, particles: int, end_time: float, interval: float, seed: int) -> tuple[str, dict]:
    integration, f, d_min = spec.split(":")
    raw = config.preset("seed-1km", particles)
    raw["run"].update(end_time=end_time, output_interval=interval, seed=seed)
    raw.setdefault("physics", {}).update(damage_integration=integration, damage_limit=float(f),
                                         damage_floor=float(d_min))
    return config.to_text(raw, f"damage_step {spec}"), raw


def damage_history(out: str) -> dict[float, np.ndarray]:
    """D of every particle at each snapshot time."""
    return {round(io.read_snapshot_time(p), 9): io.damage_of(io.read_arrays(p)[0]) for p in io.snapshots(out)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--particles", type=int, default=10000)
    ap.add_argument("--end-time", type=float, default=0.25, dest="end_time")
    ap.add_argument("--interval", type=float, default=0.02)
    ap.add_argument("--seed", type=int, default=0, help="run.seed (the Weibull flaws)")
    ap.add_argument("--variants", nargs="+",
                    default=["trapezoid:0.35:0.005", "trapezoid:0.7:0.01", "activation:0.7:0.01",
                             "activation:0.7:0.03", "activation:0.7:0.1"])
    ap.add_argument("--reference", help="the variant the others are compared with (default: the first)")
    ap.add_argument("--out", help="directory for the runs (default: a temporary one)")
    args = ap.parse_args(argv)
    ref_spec = args.reference or args.variants[0]
    specs = [ref_spec] + [v for v in args.variants if v != ref_spec]
    root = args.out or tempfile.mkdtemp(prefix="damage-step-")
    results = {}
    for spec in specs:
        text, _ = variant_config(spec, args.particles, args.end_time, args.interval, args.seed)
        out = os.path.join(root, spec.replace(":", "_"))
        t0 = time.perf_counter()
        res = runner.run(config.loads(text), text, out, progress=False)
        wall = time.perf_counter() - t0
        rows = res["history"]
        results[spec] = {"steps": res["steps"], "wall_s": round(wall, 1), "particles": res["info"]["particles"],
                         "mean_damage": {round(r["time"], 9): r["mean_damage"] for r in rows},
                         "damage": damage_history(out)}
        print(f"{spec}: {res['steps']} steps, {wall:.1f} s", flush=True)
    ref = results[ref_spec]
    times = sorted(ref["damage"])
    print(f"\nseed-1km, {ref['particles']} particles, flaw seed {args.seed}; reference {ref_spec}")
    print("variant | steps | wall [s] | mean D at " + " / ".join(f"{t:g}" for t in times[1:]))
    summary = {"particles": ref["particles"], "seed": args.seed, "reference": ref_spec, "times": times,
               "variants": {}}
    for spec, r in results.items():
        md = [r["mean_damage"].get(t, float("nan")) for t in times]
        dd = [float(np.mean(np.abs(r["damage"][t] - ref["damage"][t]))) if t in r["damage"] else float("nan")
              for t in times]
        print(f"{spec} | {r['steps']} | {r['wall_s']} | " + " / ".join(f"{x:.4f}" for x in md[1:]))
        if spec != ref_spec:
            print("    <|D - D_ref|> " + " / ".join(f"{x:.4f}" for x in dd[1:]))
        summary["variants"][spec] = {"steps": r["steps"], "wall_s": r["wall_s"], "mean_damage": md,
                                     "mean_abs_dD": dd}
    io.write_json(os.path.join(root, "damage_step.json"), summary)
    print(f"\n{os.path.join(root, 'damage_step.json')}")


if __name__ == "__main__":
    main()
