"""Durda et al. (2007)'s 100 km basalt impacts against jaxsph (issue 14).

    python benchmarks/durda_series.py RUN_DIR [RUN_DIR ...] --out DIR

Each RUN_DIR is the output of ``jaxsph impact CONFIG --out RUN_DIR`` (or of ``jaxsph
reaccumulate RUN_DIR/NAME.handoff.h5 --out DIR``, a longer N-body phase) for one of Durda et
al.'s runs, named after it in ``[run] name`` (``Basalt_5_45_1.8``, optionally with a suffix
after the last digit, e.g. ``Basalt_5_45_1.8_nodl``): the seed-100km preset with the
projectile diameter d_p = 100 km x 10^(-x/3) of run ``Basalt_<v>_<angle>_<x>``.  Unfinished
runs (no outcome.json) are skipped with a line on stderr.

Compared per run, against the digitized SFD shipped in ``jaxsph/data``
(``collision-sfd-digitized.json``):

* M_LR/M_pb (largest remnant over the *target* mass, Durda's normalisation; ours after the
  N-body phase, and the Benz-Asphaug bound mass at the handoff over M_pb for context);
* N(>D) at D = 10 km and 5 km, and at 2 handoff-sphere diameters d_h = 1.105 x spacing (the
  smallest size the run resolves: one particle is one sphere);
* the cumulative-SFD slope q = d log N / d log D, least squares over the bodies other than
  the largest remnant with 2 d_h <= D <= D_2nd (the same range for Durda's curve), one point
  per distinct size.

Durda's N(>D) is read as the digitized curve's step value (the largest N among its points at
D' >= D, the convention of reference-data.md §3); interpolating the curve in log-log would
give larger counts between its points.

Goal (the issue): M_LR within a factor of 2, slope within +-1, at >= 2e4 particles, with a
trend over three particle counts.  Writes ``DIR/durda_series.json``, ``DIR/durda_sfd.png``
and a markdown table on stdout.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import sys

import numpy as np

from seed_dependence import SPHERE_PER_SPACING  # handoff sphere diameter / lattice spacing (one definition)

NAME_RE = re.compile(r"(Basalt_\d+_\d+_\d+\.\d)(?!\d)")


def reference_runs() -> dict:
    from jaxsph.impact.pipeline import REFERENCE

    with open(os.path.join(REFERENCE, "collision-sfd-digitized.json"), encoding="utf-8") as f:
        runs = json.load(f)["durda2007_sfd"]["runs"]
    return {r["file"].removesuffix(".sfd"): r for r in runs}


def slope(D: np.ndarray, N: np.ndarray, lo: float, hi: float) -> float | None:
    """Least-squares d log10 N / d log10 D over lo <= D <= hi, one point per distinct size (bodies of
    equal size share N(>=D), the largest of their ranks); None with fewer than 3 distinct sizes."""
    s = (D >= lo) & (D <= hi) & (N > 0)
    sizes = np.unique(D[s])
    if len(sizes) < 3:
        return None
    counts = np.array([N[s][D[s] == d].max() for d in sizes])
    return float(np.polyfit(np.log10(sizes), np.log10(counts), 1)[0])


def count_above(D: np.ndarray, N: np.ndarray, d: float) -> float:
    """N(>d) of a cumulative curve given as (D decreasing, N(>=D)); 0 above its largest D."""
    above = D >= d
    return float(N[above].max()) if above.any() else 0.0


def read_run(run_dir: str) -> dict | None:
    path = os.path.join(run_dir, "outcome.json")
    if not os.path.exists(path):
        print(f"{run_dir}: no outcome.json (unfinished), skipped", file=sys.stderr)
        return None
    with open(path, encoding="utf-8") as f:
        out = json.load(f)
    bodies_dir = run_dir
    if "source" in out:  # a `jaxsph reaccumulate` rerun: the fragmentation run is where its handoff lies
        # the source path is as given to `reaccumulate`: relative to where that ran, usually the parent
        src = out["source"]
        if not os.path.isabs(src) and not os.path.exists(src):
            src = os.path.join(os.path.dirname(os.path.abspath(run_dir)), src)
        run_dir = os.path.dirname(src) or "."
        with open(os.path.join(run_dir, "outcome.json"), encoding="utf-8") as f:
            first = json.load(f)
        out = {**{k: first.get(k) for k in ("fragmentation_phase", "handoff_time_s", "sph_wall_s")}, **out}
    with open(os.path.join(run_dir, "run.json"), encoding="utf-8") as f:
        info = json.load(f)
    with open(os.path.join(bodies_dir, "bodies.csv"), encoding="utf-8") as f:
        D = np.array([float(r["diameter_m"]) for r in csv.DictReader(f)]) / 1e3
    with open(os.path.join(run_dir, "config.toml"), encoding="utf-8") as f:
        name = re.search(r'^name = "([^"]+)"', f.read(), re.M).group(1)
    match = NAME_RE.match(name)
    if match is None:
        raise SystemExit(f"{run_dir}: run name {name!r} does not name a Durda et al. run (Basalt_V_ANGLE_X)")
    D = np.sort(D)[::-1]
    m_t = float(info["energetics"]["m_target"])
    M_lr = out["M_LR_over_M_tot"] * out["total_mass_kg"]
    bound = (out.get("fragmentation_phase") or {}).get("bound_mass_fraction")  # of M_tot
    return {"dir": bodies_dir, "name": name, "durda": match.group(1), "particles": int(info["particles"]),
            "spacing_km": info["spacing_m"]["target"] / 1e3, "D_km": D, "M_LR_over_M_pb": M_lr / m_t,
            "bound_at_handoff": None if bound is None else bound * out["total_mass_kg"] / m_t,
            "Q_over_QstarD": out.get("Q_over_QstarD"), "handoff_s": out.get("handoff_time_s"),
            "nbody_end_s": out.get("time_s"), "sph_wall_s": out.get("sph_wall_s"),
            "nbody_wall_s": out.get("nbody_wall_s")}


def compare(run: dict, ref: dict) -> dict:
    d_h = SPHERE_PER_SPACING * run["spacing_km"]
    D = run["D_km"]
    N = np.arange(1, len(D) + 1, dtype=float)
    ref_sfd = np.asarray(ref["sfd"], float)
    Dr, Nr = ref_sfd[:, 0], ref_sfd[:, 1]
    lo = 2 * d_h
    ours_hi = D[1] if len(D) > 1 else 0.0
    row = {"run": run["name"], "particles": run["particles"], "d_h_km": d_h,
           "Q_over_QstarD": run["Q_over_QstarD"],
           "M_LR_over_M_pb": run["M_LR_over_M_pb"], "M_LR_durda": ref["M_LR_over_Mpb"],
           "M_LR_ratio": run["M_LR_over_M_pb"] / ref["M_LR_over_Mpb"],
           "bound_at_handoff": run["bound_at_handoff"],
           "N_gt_10km": count_above(D, N, 10.0), "N_gt_10km_durda": count_above(Dr, Nr, 10.0),
           "N_gt_5km": count_above(D, N, 5.0), "N_gt_5km_durda": count_above(Dr, Nr, 5.0),
           "N_gt_2dh": count_above(D, N, lo), "N_gt_2dh_durda": count_above(Dr, Nr, lo),
           # slopes over the bodies beyond the largest remnant, each curve up to its own second body
           "slope": slope(D[1:], N[1:], lo, ours_hi), "slope_durda": slope(Dr[1:], Nr[1:], lo, Dr[1]),
           "handoff_s": run["handoff_s"], "nbody_end_s": run["nbody_end_s"],
           "sph_wall_s": run["sph_wall_s"], "nbody_wall_s": run["nbody_wall_s"]}
    return row


def plot(runs: list[dict], refs: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted({r["durda"] for r in runs})
    fig, axes = plt.subplots(1, len(names), figsize=(4.5 * len(names), 4.2), squeeze=False)
    for ax, name in zip(axes[0], names):
        ref = np.asarray(refs[name]["sfd"], float)
        ax.loglog(ref[:, 0], ref[:, 1], "k-", lw=2, label="Durda et al. 2007 (digitized)")
        for r in (r for r in runs if r["durda"] == name):
            D = r["D_km"]
            ax.loglog(D, np.arange(1, len(D) + 1), drawstyle="steps-post",
                      label=f"jaxsph {r['name']}, N = {r['particles']}, to {r['nbody_end_s'] / 86400:.2g} d")
            ax.axvline(2 * SPHERE_PER_SPACING * r["spacing_km"], ls=":", lw=0.8, color=ax.lines[-1].get_color())
        ax.set_xlabel("D [km]")
        ax.set_ylabel("N(>D)")
        ax.set_title(f"{name} (dotted: 2 sphere diameters)")
        ax.set_xlim(1, 120)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _fmt(x, f="{:.3g}"):
    return "–" if x is None else f.format(x)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="run directories of `jaxsph impact`")
    ap.add_argument("--out", required=True, help="directory for durda_series.json and durda_sfd.png")
    a = ap.parse_args(argv)
    refs = reference_runs()
    runs = [r for r in (read_run(d) for d in a.runs) if r is not None]
    if not runs:
        print("no finished run", file=sys.stderr)
        return 1
    unknown = sorted({r["durda"] for r in runs} - set(refs))
    if unknown:
        raise SystemExit(f"runs {unknown} are not in the digitized Durda et al. set")
    rows = [compare(r, refs[r["durda"]]) for r in runs]
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "durda_series.json"), "w", encoding="utf-8") as f:
        json.dump(rows, f, indent=2)
    plot(runs, refs, os.path.join(a.out, "durda_sfd.png"))
    print("| run | N | Q/Q*_D | M_LR/M_pb (Durda) | ratio | bound at handoff | N(>10 km) (Durda) | "
          "N(>5 km) (Durda) | N(>2 d_h) (Durda) | slope (Durda) | handoff, N-body end | wall SPH + N-body |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['run']} | {r['particles']} | {_fmt(r['Q_over_QstarD'])} | {r['M_LR_over_M_pb']:.3f} "
              f"({r['M_LR_durda']:.3f}) | {r['M_LR_ratio']:.2f} | {_fmt(r['bound_at_handoff'])} | "
              f"{r['N_gt_10km']:g} ({r['N_gt_10km_durda']:.3g}) | {r['N_gt_5km']:g} ({r['N_gt_5km_durda']:.3g}) | "
              f"{r['N_gt_2dh']:g} ({r['N_gt_2dh_durda']:.3g}), 2 d_h = {2 * r['d_h_km']:.1f} km | "
              f"{_fmt(r['slope'], '{:.2f}')} ({_fmt(r['slope_durda'], '{:.2f}')}) | "
              f"{_fmt(r['handoff_s'], '{:.0f}')} s, {_fmt(r['nbody_end_s'], '{:.0f}')} s | "
              f"{_fmt(r['sph_wall_s'], '{:.0f}')} + {_fmt(r['nbody_wall_s'], '{:.0f}')} s |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
