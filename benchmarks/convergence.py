"""Resolution study of an impact preset through the whole chain (issue 5): M_LR/M_tot,
M_LF/M_tot, the number of bodies and the SFD at several particle counts.

    python benchmarks/convergence.py --preset seed-1km --particles 2000 5000 20000 --out DIR
    python benchmarks/convergence.py --reuse DIR_2000 DIR_5000 ... --out DIR   # runs made before

Each count is ``jaxsph impact --preset P --particles N``; the script writes
``convergence.json`` and ``convergence.png`` (the cumulative SFDs over each
other, with D in units of the target's diameter, and M_LR/M_tot against N
beside the Leinhardt & Stewart 2012 value) to ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import csv
import json
import os

import numpy as np


def _load(run_dir):
    with open(os.path.join(run_dir, "outcome.json"), encoding="utf-8") as f:
        out = json.load(f)
    with open(os.path.join(run_dir, "run.json"), encoding="utf-8") as f:
        info = json.load(f)
    with open(os.path.join(run_dir, "bodies.csv"), encoding="utf-8") as f:
        D = np.array([float(r["diameter_m"]) for r in csv.DictReader(f)])
    return out, info, D


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="seed-1km")
    ap.add_argument("--particles", type=int, nargs="*", default=[])
    ap.add_argument("--reuse", nargs="*", default=[], help="existing `jaxsph impact` run directories")
    ap.add_argument("--nbody-end-time", type=float, dest="end_time")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    dirs = list(args.reuse)
    if args.particles:
        from jaxsph.impact import config, pipeline

        for n in args.particles:
            d = os.path.join(args.out, f"{args.preset}-{n}")
            text = config.preset_text(args.preset, n)
            cfg = config.loads(text)
            if args.end_time:
                cfg = dataclasses.replace(cfg, reaccumulation=dataclasses.replace(cfg.reaccumulation,
                                                                                  end_time=args.end_time))
            pipeline.impact(cfg, text, d, progress=False)
            dirs.append(d)
    rows = []
    from jaxsph.plotting import pyplot

    plt = pyplot()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4.2))
    for d in dirs:
        out, info, D = _load(d)
        n = info["particles"]
        D_t = 2 * (info["bodies"][0]["radius"] or 0.0)
        dx = info["spacing_m"]["target"] if isinstance(info["spacing_m"], dict) else info["spacing_m"]
        rows.append({"dir": d, "particles": n, "spacing_m": dx, "M_LR_over_M_tot": out["M_LR_over_M_tot"],
                     "M_LF_over_M_tot": out["M_LF_over_M_tot"], "bodies": out["bodies"], "D_LR_m": out["D_LR_m"],
                     "handoff_time_s": out.get("handoff_time_s"), "M_LR_ls2012": out.get("M_LR_ls2012"),
                     "sph_wall_s": out.get("sph_wall_s"), "nbody_wall_s": out.get("nbody_wall_s"),
                     "N_gt_2_spacings": int(np.sum(D > 2 * dx))})
        d_sorted = np.sort(D)[::-1]
        a1.loglog(d_sorted / D_t, np.arange(1, len(D) + 1), drawstyle="steps-post", label=f"N = {n}")
    a1.set(xlabel="D / D_target", ylabel="N(>D)", title="cumulative SFD after reaccumulation")
    a1.legend(fontsize=8)
    ns = [r["particles"] for r in rows]
    a2.semilogx(ns, [r["M_LR_over_M_tot"] for r in rows], "ko-", label="jaxsph M_LR/M_tot")
    a2.semilogx(ns, [r["M_LF_over_M_tot"] for r in rows], "s--", color="tab:blue", label="M_LF/M_tot")
    if rows and rows[0]["M_LR_ls2012"] is not None:
        a2.axhline(rows[0]["M_LR_ls2012"], color="tab:red", ls=":", label="Leinhardt & Stewart 2012")
    a2.set(xlabel="particles", ylabel="mass fraction", title="largest remnant against resolution")
    a2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "convergence.png"), dpi=120)
    with open(os.path.join(args.out, "convergence.json"), "w", encoding="utf-8") as f:
        json.dump(rows, f, indent=2)
    for r in rows:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
