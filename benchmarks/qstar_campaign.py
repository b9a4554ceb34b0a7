"""Q*_D against Benz & Asphaug (1999) over target radii, speeds and particle counts (issue 14).

    python benchmarks/qstar_campaign.py --radii 0.01 0.1 1 10 --speeds 3000 5000 --particles 500 --out DIR
    python benchmarks/qstar_campaign.py --reuse DIR_A DIR_B ... --out DIR     # `jaxsph qstar` runs made before

Each (radius, speed, particle count) is one ``jaxsph qstar`` point (``qstar.sweep`` in its own
directory, so a bracket that misses costs only that point).  The gravity-regime radii (BA99's
gravity term above 10 % of Q*_D, ``qstar.regime``) get ``--gravity-bracket`` and
``--gravity-iterations``: there the model's Q*_D may sit several times above BA99's.  Writes
``campaign.json`` (every point, with its trials), ``qstar.png`` (Q*_D over BA99's curves, the
factor-1.5 band) and ``resolution.png`` (Q*_D / Q*_D,BA99 against the target's particle count at
the radii measured at more than one count), and prints the table BENCHMARKS.md records.
"""

from __future__ import annotations

import argparse
import csv
import glob
import json
import os


def _points(run_dir):
    """The points of one ``jaxsph qstar`` output directory, each with its trials."""
    with open(os.path.join(run_dir, "qstar.json"), encoding="utf-8") as f:
        res = json.load(f)
    with open(os.path.join(run_dir, "qstar.csv"), encoding="utf-8") as f:
        trials = list(csv.DictReader(f))
    for r in res:
        r["trials"] = [{"q": float(t["q_over_ba99"]), "M_LR": float(t["M_LR_over_M_tot"])} for t in trials
                       if float(t["radius_m"]) == r["radius_m"] and float(t["speed_m_s"]) == r["speed_m_s"]]
        r["source"] = run_dir
    return res


def table(points) -> str:
    rows = ["| R | v | regime | N target | trials: Q/Q*_D,BA99 → M_LR/M_tot | Q*_D | BA99 | ratio |",
            "|---|---|---|---|---|---|---|---|"]
    for p in sorted(points, key=lambda p: (p["speed_m_s"], p["radius_m"], p.get("particles", 0))):
        tr = ", ".join(f"{t['q']:.3g} → {t['M_LR']:.3f}" for t in p["trials"])
        if "error" in p:
            rows.append(f"| {p['radius_m']:g} m | {p['speed_m_s'] / 1e3:g} km/s | – | – | {tr} | bracket missed "
                        "| | |")
            continue
        rows.append(f"| {p['radius_m']:g} m | {p['speed_m_s'] / 1e3:g} km/s | {p['regime']} | {p['particles']} | {tr} "
                    f"| {p['QstarD_J_per_kg']:.4g} J/kg | {p['QstarD_ba99_J_per_kg']:.4g} | "
                    f"**{p['ratio_to_ba99']:.2f}** |")
    return "\n".join(rows)


def _resolution_plot(out, points):
    from jaxsph.plotting import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    keys = sorted({(p["radius_m"], p["speed_m_s"]) for p in points if "error" not in p})
    for R, v in keys:
        pts = sorted((p["particles"], p["ratio_to_ba99"]) for p in points
                     if "error" not in p and p["radius_m"] == R and p["speed_m_s"] == v)
        if len(pts) > 1:
            ax.semilogx(*zip(*pts), "o-", label=f"R = {R:g} m, {v / 1e3:g} km/s")
    ax.axhspan(1 / 1.5, 1.5, color="0.85", lw=0)
    ax.axhline(1.0, color="0.4", lw=0.8)
    ax.set(xlabel="target particles", ylabel="Q*_D / Q*_D,BA99", title="resolution dependence of Q*_D")
    if ax.get_lines()[:-1]:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "resolution.png"), dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--material", default="basalt")
    ap.add_argument("--radii", type=float, nargs="*", default=[])
    ap.add_argument("--speeds", type=float, nargs="*", default=[5000.0])
    ap.add_argument("--particles", type=int, nargs="*", default=[500])
    ap.add_argument("--bracket", default="0.3,3")
    ap.add_argument("--iterations", type=int, default=1)
    ap.add_argument("--gravity-bracket", default="0.5,10", dest="gravity_bracket")
    ap.add_argument("--gravity-iterations", type=int, default=2, dest="gravity_iterations")
    ap.add_argument("--reuse", nargs="*", default=[], help="existing `jaxsph qstar` output directories")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    dirs = [d for pattern in args.reuse for d in sorted(glob.glob(pattern)) if os.path.isdir(d)]
    for d in [d for d in dirs if not os.path.exists(os.path.join(d, "qstar.json"))]:
        print(f"{d}: no qstar.json (a point still running or never finished): skipped")
        dirs.remove(d)
    if args.radii:
        import jax

        from jaxsph.impact import config
        from jaxsph.fit import qstar

        jax.config.update("jax_enable_x64", True)
        for v in args.speeds:
            for n in args.particles:
                for R in args.radii:
                    grav = qstar.regime(args.material, R, v)[0] == "gravity"
                    d = os.path.join(args.out, f"v{v:g}_R{R:g}_N{n}")
                    bracket = [float(b) for b in (args.gravity_bracket if grav else args.bracket).split(",")]
                    try:
                        qstar.sweep(args.material, [R], [v], d, particles=n, bracket=bracket,
                                    iterations=args.gravity_iterations if grav else args.iterations)
                    except config.ConfigError as e:
                        print(f"R = {R:g} m, v = {v:g} m/s, N = {n}: {e}")
                    dirs.append(d)
    points = [p for d in dirs for p in _points(d)]
    with open(os.path.join(args.out, "campaign.json"), "w", encoding="utf-8") as f:
        json.dump(points, f, indent=2)
    from jaxsph.fit import qstar

    qstar.plot(args.out, args.material, [p for p in points if "error" not in p])
    _resolution_plot(args.out, points)
    print(table(points))


if __name__ == "__main__":
    main()
