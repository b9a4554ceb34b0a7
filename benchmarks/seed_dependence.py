"""What the seed outcome depends on (issue 14): M_LR/M_tot, M_LF/M_tot, the number of
bodies and N(>D) after the N-body phase against the handoff time, the merge rule and the
set-aside rule, at one or more particle counts.

    python benchmarks/seed_dependence.py --particles 2000 5000 --out DIR

Per particle count the seed preset's fragmentation phase runs ONCE with a fixed end
(``--sph-end``, default 36 s, OpenSPH's SPH phase for a 1 km target) and snapshots at the
handoff times (default 1.25 s = where the automatic end stops, 5 s, 20 s, 36 s).  From each
handoff snapshot the N-body phase (``--nbody-end``, default one day) runs under the variants

    merge+aside     perfect merging (the seed), escapers set aside (aside_distance "auto")
    merge+noaside   perfect merging, set-aside effectively off (aside_distance = 1e12 m)
    bounce+aside    merge-or-bounce at v_esc/2 (OpenSPH), set-aside on
    bounce+noaside  merge-or-bounce, set-aside off

in priority order: every variant at the first handoff time, then merge+aside at the other
times, then the rest.  N(>D) is counted at D = 2, 4, 8 handoff-sphere diameters
d_h = 1.105 x the lattice spacing.  Rows go to ``DIR/seed_dependence.json`` after each run
(so an interrupted study keeps what finished) and a markdown table to stdout.

Layout: ``DIR/seed-1km-N/sph`` (the fragmentation run; rerunning the script reuses or resumes
it) and ``DIR/seed-1km-N/nbody-T-VARIANT`` (each N-body run: run.log, nbody.csv, bodies.csv,
outcome.json).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

VARIANTS = {
    "merge+aside": {"collisions": "merge", "aside_distance": "auto"},
    "merge+noaside": {"collisions": "merge", "aside_distance": 1e12},
    "bounce+aside": {"collisions": "merge_or_bounce", "merge_speed": 0.5, "aside_distance": "auto"},
    "bounce+noaside": {"collisions": "merge_or_bounce", "merge_speed": 0.5, "aside_distance": 1e12},
}
SPHERE_PER_SPACING = 1.105  # handoff sphere diameter / lattice spacing (equal volume, hcp)
D_MULTIPLES = (2, 4, 8)


def _err(msg):
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _snapshot_times(paths):
    import h5py

    out = {}
    for p in paths:
        with h5py.File(p, "r") as f:
            out[p] = float(f.attrs["time"])
    return out


def fragmentation(preset, n, sph_end, times, out_dir, sph_dir=None):
    """The SPH run to sph_end with snapshots at ``times``; reused (or resumed) if present.
    ``sph_dir``: take that run's snapshots as they are (it may still be running)."""
    from jaxsph import io
    from jaxsph.impact import config, runner

    if sph_dir:
        d = sph_dir
        with open(os.path.join(d, "config.toml"), encoding="utf-8") as f:
            text = f.read()
        cfg = config.loads(text)
        _err(f"using the snapshots of {d} as they are")
    else:
        raw = config.preset(preset, n)
        raw["run"].update({"end_time": float(sph_end), "output_interval": float(sph_end),
                           "output_times": [float(t) for t in times if t < sph_end]})
        text = config.to_text(raw)
        cfg = config.loads(text)
        d = os.path.join(out_dir, "sph")
    name = cfg.run.name
    wall = None
    if sph_dir:
        pass
    elif os.path.exists(os.path.join(d, "config.toml")):
        snaps = _snapshot_times(io.snapshots(d, name))
        if max(snaps.values()) >= sph_end * (1 - 1e-9):
            _err(f"N = {n}: reusing the fragmentation run {d}")
        else:
            _err(f"N = {n}: resuming the fragmentation run {d} from t = {max(snaps.values()):.4g} s")
            t0 = time.perf_counter()
            runner.run(cfg, text, d, resume=True, progress=False)
            wall = time.perf_counter() - t0
    else:
        _err(f"N = {n}: fragmentation phase to {sph_end:g} s into {d} (progress in {d}/run.log)")
        t0 = time.perf_counter()
        runner.run(cfg, text, d, progress=False)
        wall = time.perf_counter() - t0
    if wall is None:  # reused: the last diagnostics row's wall time
        import csv

        with open(os.path.join(d, "diagnostics.csv"), encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
        wall = float(rows[-1]["wall_s"])
    snaps = _snapshot_times(io.snapshots(d, name))
    with open(os.path.join(d, "run.json"), encoding="utf-8") as f:
        info = json.load(f)
    _err(f"N = {n}: fragmentation phase {wall:.0f} s wall")
    return cfg, text, d, snaps, info, wall


def nbody(cfg, text, snap, variant, nbody_end, run_dir, info, spacing):
    """One handoff + N-body run; returns the row."""

    import jax

    from jaxsph.impact import config as _config
    from jaxsph.nbody import handoff
    from jaxsph.impact import pipeline
    from jaxsph.impact import model as impact_model
    from jaxsph.nbody import reaccumulation as ra

    rc = dataclasses.replace(cfg.reaccumulation, **VARIANTS[variant], end_time=float(nbody_end))
    cfg = dataclasses.replace(cfg, reaccumulation=rc)
    jax.config.update("jax_enable_x64", cfg.run.precision == "float64")
    inputs = impact_model.snapshot_inputs(snap)
    s, hinfo = handoff.from_snapshot(snap, inputs["materials"], eta=inputs["eta"], keep_intact=rc.keep_intact,
                                     intact_damage=rc.intact_damage,
                                     remove_vapour=rc.remove_vapour,
                                     vapour_energy=None if rc.vapour_energy == _config.AUTO else rc.vapour_energy)
    t0 = float(hinfo["time_s"])
    os.makedirs(run_dir, exist_ok=True)
    p = impact_model.plan(cfg, text)
    R = pipeline._target_radius(p)
    wall = time.perf_counter()
    res, ninfo = pipeline.reaccumulate(cfg, text, s, t0, run_dir, cfg.run.name, target_radius=R,
                                       progress=False)
    wall = time.perf_counter() - wall
    bodies = ra.final_bodies(res)
    out = pipeline.outcome(bodies, p.energetics, run_dir, t=t0 + res.t, plots=False, impact=cfg.impact,
                           target_diameter=2 * R, extra={"handoff": hinfo, "nbody_wall_s": ninfo["wall_s"]})
    D = 2 * np.asarray(bodies["r"], np.float64)
    d_h = SPHERE_PER_SPACING * spacing
    with open(os.path.join(run_dir, "run.log"), encoding="utf-8") as f:
        warnings_ = [ln.strip() for ln in f if "WARNING" in ln]
    row = {"particles": int(info["particles"]), "handoff_time_s": t0, "variant": variant,
           "collisions": rc.collisions, "set_aside": rc.aside_distance == _config.AUTO,
           "aside_distance_m": ninfo["aside_distance_m"], "spheres_at_handoff": int(s.n),
           "vapour_mass_kg": float(hinfo.get("vapour_mass_kg", 0.0)),
           "M_LR_over_M_tot": out["M_LR_over_M_tot"], "M_LF_over_M_tot": out["M_LF_over_M_tot"],
           "bodies": out["bodies"], "bodies_aside": out["bodies_aside"], "D_LR_m": out["D_LR_m"],
           "sphere_diameter_m": d_h,
           **{f"N_gt_{k}dh": int(np.sum(D > k * d_h)) for k in D_MULTIPLES},
           "M_LR_ls2012": out.get("M_LR_ls2012"), "nbody_end_s": float(nbody_end), "nbody_steps": ninfo["steps"],
           "nbody_energy_error": ninfo["energy_error_final"], "nbody_wall_s": wall,
           "energy_warnings": warnings_, "dir": run_dir}
    return row


def summarize(path, spacing, vapour_mass=0.0):
    """M_LR/M_tot, M_LF/M_tot, bodies and N(>k d_h) of an N-body sphere snapshot
    (NAME.nbody.NNNN.h5: every body, aside ones too), for comparing runs at a common time."""
    from jaxsph.nbody.spheres import read_spheres

    s, attrs = read_spheres(path)
    alive = np.asarray(s.alive)
    m = np.sort(np.asarray(s.m, np.float64)[alive])[::-1]
    D = 2 * np.asarray(s.r, np.float64)[alive]
    total = m.sum() + vapour_mass
    d_h = SPHERE_PER_SPACING * spacing
    return {"file": path, "time_s": float(attrs.get("time", np.nan)), "M_LR_over_M_tot": float(m[0] / total),
            "M_LF_over_M_tot": float(m[1] / total) if len(m) > 1 else 0.0, "bodies": int(len(m)),
            "bodies_aside": int(np.sum(np.asarray(s.aside)[alive])),
            **{f"N_gt_{k}dh": int(np.sum(D > k * d_h)) for k in D_MULTIPLES}}


def sph_wall_at(sph_dir, T):
    """Wall time of the fragmentation run up to its output at T [s] (diagnostics.csv), or None."""
    import csv

    with open(os.path.join(sph_dir, "diagnostics.csv"), encoding="utf-8") as f:
        for r in csv.DictReader(f):
            if abs(float(r["time"]) - T) <= 1e-9 * max(1.0, T):
                return float(r["wall_s"])
    return None


def table(rows):
    head = ("| N | T [s] | merge rule | set-aside | M_LR/M_tot | M_LF/M_tot | bodies | "
            + " | ".join(f"N(>{k} d_h)" for k in D_MULTIPLES) + " | N-body end [s] | SPH wall to T [s] | N-body wall [s] | dE/E |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        lines.append(f"| {r['particles']} | {r['handoff_time_s']:g} | {r['collisions']} | "
                     f"{'on' if r['set_aside'] else 'off'} | {r['M_LR_over_M_tot']:.4f} | {r['M_LF_over_M_tot']:.4f} | "
                     f"{r['bodies']} | " + " | ".join(str(r[f'N_gt_{k}dh']) for k in D_MULTIPLES)
                     + f" | {r.get('nbody_end_s', 86400.0):g} | {r.get('sph_wall_to_T_s') or r['sph_wall_s']:.0f} | {r['nbody_wall_s']:.0f} | "
                     + (f"{r['nbody_energy_error']:.1e}" if r["nbody_energy_error"] is not None else "-") + " |")
    return "\n".join(lines)


def jobs(times, variants):
    """(T, variant) in priority order: all variants at the first time, merge+aside at the
    others, the rest."""
    order = [(times[0], v) for v in variants]
    order += [(t, "merge+aside") for t in times[1:] if "merge+aside" in variants]
    order += [(t, v) for t in times[1:] for v in variants if v != "merge+aside"]
    return order


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="seed-1km")
    ap.add_argument("--particles", type=int, nargs="+", default=[2000, 5000])
    ap.add_argument("--handoff-times", type=float, nargs="+", default=[1.25, 5.0, 20.0, 36.0])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--sph-end", type=float, default=None,
                    help="end of the fragmentation run [s] (default: the largest handoff time)")
    ap.add_argument("--nbody-end", type=float, default=86400.0, help="N-body phase after the handoff [s]")
    ap.add_argument("--sph-dir", help="use this fragmentation run's snapshots as they are (one particle count; "
                    "nothing is run or resumed there)")
    ap.add_argument("--rows-from", nargs="*", default=[], help="seed_dependence.json files of other runs of this "
                    "script: their rows join the table (and are not rerun)")
    ap.add_argument("--summarize", nargs="*", default=[], metavar="NBODY_SNAPSHOT",
                    help="only print the outcome of these N-body snapshots (needs --spacing) and exit")
    ap.add_argument("--spacing", type=float, help="lattice spacing [m] for --summarize (run.json spacing_m)")
    ap.add_argument("--table-only", action="store_true", help="run nothing: join --rows-from into "
                    "DIR/seed_dependence.json and print the table")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    if args.summarize:
        for path in args.summarize:
            print(json.dumps(summarize(path, args.spacing)))
        return
    if not args.out:
        ap.error("--out is required")
    os.makedirs(args.out, exist_ok=True)
    sph_end = args.sph_end or max(args.handoff_times)
    times = sorted(t for t in args.handoff_times if t <= sph_end)
    if len(times) < len(args.handoff_times):
        _err(f"handoff times beyond --sph-end {sph_end:g} s dropped: "
             f"{sorted(set(args.handoff_times) - set(times))}")
    json_path = os.path.join(args.out, "seed_dependence.json")
    rows = []
    if os.path.exists(json_path):
        with open(json_path, encoding="utf-8") as f:
            rows = json.load(f)
    for path in args.rows_from:
        with open(path, encoding="utf-8") as f:
            rows += [r for r in json.load(f)
                     if (r["particles"], r["handoff_time_s"], r["variant"])
                     not in {(q["particles"], q["handoff_time_s"], q["variant"]) for q in rows}]
    done = {(r["particles"], r["handoff_time_s"], r["variant"]) for r in rows}
    for n in ([] if args.table_only else args.particles):
        base = os.path.join(args.out, f"{args.preset}-{n}")
        cfg, text, sph_dir, snaps, info, sph_wall = fragmentation(args.preset, n, sph_end, times, base,
                                                                     args.sph_dir)
        spacing = info["spacing_m"]["target"] if isinstance(info["spacing_m"], dict) else info["spacing_m"]
        by_time = {round(t, 9): p for p, t in snaps.items()}
        for T, variant in jobs(times, args.variants):
            if (int(info["particles"]), T, variant) in done:
                continue
            snap = by_time.get(round(T, 9))
            if snap is None:
                _err(f"N = {n}: no snapshot at t = {T:g} s; skipped")
                continue
            run_dir = os.path.join(base, f"nbody-{T:g}s-{variant}")
            if os.path.isdir(run_dir) and os.listdir(run_dir):  # an interrupted run: start over
                import shutil

                shutil.rmtree(run_dir)
            _err(f"N = {n}: N-body from t = {T:g} s, {variant}, {args.nbody_end:g} s ({run_dir})")
            row = nbody(cfg, text, snap, variant, args.nbody_end, run_dir, info, spacing)
            row["sph_wall_s"] = sph_wall
            row["sph_wall_to_T_s"] = sph_wall_at(sph_dir, T)
            row["sph_end_s"] = sph_end
            rows.append(row)
            _err(f"  -> M_LR/M_tot {row['M_LR_over_M_tot']:.4f}, M_LF/M_tot {row['M_LF_over_M_tot']:.4f}, "
                 f"{row['bodies']} bodies, N(>2,4,8 d_h) = "
                 f"{[row[f'N_gt_{k}dh'] for k in D_MULTIPLES]}, {row['nbody_wall_s']:.0f} s wall"
                 + (f"; {len(row['energy_warnings'])} energy warning(s)" if row["energy_warnings"] else ""))
            with open(json_path + ".tmp", "w", encoding="utf-8") as f:
                json.dump(rows, f, indent=2, default=float)
            os.replace(json_path + ".tmp", json_path)
    rows.sort(key=lambda r: (r["particles"], r["handoff_time_s"], list(VARIANTS).index(r["variant"])))
    if args.table_only:
        if args.sph_dir:
            with open(os.path.join(args.sph_dir, "run.json"), encoding="utf-8") as f:
                n_sph = json.load(f)["particles"]
            for r in rows:
                if r["particles"] == n_sph and not r.get("sph_wall_to_T_s"):
                    r["sph_wall_to_T_s"] = sph_wall_at(args.sph_dir, r["handoff_time_s"])
        with open(json_path + ".tmp", "w", encoding="utf-8") as f:
            json.dump(rows, f, indent=2, default=float)
        os.replace(json_path + ".tmp", json_path)
    print(table(rows))


if __name__ == "__main__":
    main()
