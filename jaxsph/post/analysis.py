"""Fragment analysis of a run directory: tables (CSV) and figures (PNG).

``analyze_snapshot`` returns the numbers (for notebooks); ``analyze_run``
writes, for the chosen snapshot (default: the last):

    fragments.csv      one row per fragment, largest first (SI units)
    summary.json       largest remnant and largest fragment (M_LR, M_LF: the biggest and
                       second biggest connected friends-of-friends bodies), bound mass
                       (Benz & Asphaug 1999 iteration), Q/Q*_D and the laws' M_LR
    sfd.png            log-log cumulative size-frequency distribution N(>D)
    velocities.png     differential histograms of particle and fragment speeds
                       relative to the bound clump (or the largest remnant), in units of
                       the target's escape speed (summary: mass fraction above it)
    damage.png         the debris in the impact plane coloured by damage
    conservation.png   energy, momentum and angular-momentum drift per output
"""

from __future__ import annotations

import json
import os

import numpy as np

from jaxsph.post import energetics, fragments as fr
from jaxsph import io
from jaxsph.logs import logger
from jaxsph.materials.library import MaterialSet
from jaxsph.plotting import pyplot, save_figure


def analyze_snapshot(path: str, materials: MaterialSet, *, eta: float, link: float = 1.0,
                     damage_threshold: float | None = None, v_esc: float | None = None, target: str | None = None
                     ) -> dict:
    """Fragments and bound mass of one snapshot; returns a dict with ``fragments``
    (:class:`jaxsph.post.fragments.Fragments`) and the summary numbers.  ``materials``: the run's
    material set (reference densities by ``material_type``); ``eta``: the run's h0 = eta (m/rho0)^(1/3)
    (the linking length is h0).  ``jaxsph.impact.model.snapshot_inputs(path)`` reads both (and
    ``target``, unused here) from the config the snapshot carries."""
    arr, attrs = io.read_arrays(path)
    f64 = lambda k: np.asarray(arr[k], np.float64)
    x, v, m, h = f64("x"), f64("v"), f64("m"), f64("sml")
    act = arr["active"].astype(bool) if "active" in arr else np.ones(len(m), bool)
    D = io.damage_of(arr)
    rho0 = materials.reference_densities()[np.asarray(arr["material_type"])]
    # linking length: the initial smoothing length (initial spacing), not the evolved sml (up to 10 h0)
    h0 = fr.initial_smoothing_length(m, rho0, eta)
    labels = fr.friends_of_friends(x, h0, link=link, damage=D, damage_threshold=damage_threshold, active=act)
    frags = fr.properties(labels, x, v, m, rho0, D)
    total = float(m[act].sum())
    bound, m_bound, iters = fr.bound_mass(x[act], v[act], m[act], frags.label[act] == 0, softening=h[act])
    Vb = (m[act][bound, None] * v[act][bound]).sum(0) / m_bound if m_bound > 0 else frags.velocity[0]
    state = {"x": x, "h": h, "damage": D, "active": act, "v": v, "m": m}
    particle_speeds = np.linalg.norm(v[act] - Vb, axis=1)
    speeds = np.linalg.norm(frags.velocity - Vb, axis=1)
    out = {"snapshot": os.path.basename(path), "time": float(attrs["time"]), "particles": int(act.sum()),
           "total_mass": total, "n_fragments": len(frags),
           # the literature's names: largest remnant M_LR, largest fragment M_LF (the second body)
           "largest_remnant_fof_mass": float(frags.mass[0]),
           "largest_remnant_fof_fraction": float(frags.mass[0] / total),
           "largest_fragment_fof_fraction": float(frags.mass[1] / total) if len(frags) > 1 else 0.0,
           "bound_mass": m_bound, "bound_mass_fraction": m_bound / total, "bound_iterations": iters,
           "link": link, "damage_threshold": damage_threshold, "fragments": frags, "speeds": speeds,
           "v_esc": v_esc, "labels": frags.label, "state": state, "particle_speeds": particle_speeds}
    if v_esc:
        out["mass_fraction_above_v_esc"] = float(m[act][particle_speeds > v_esc].sum() / total)
    return out


def _run_info(out_dir: str) -> dict:
    p = os.path.join(out_dir, "run.json")
    if not os.path.exists(p):
        return {}
    with open(p, encoding="utf-8") as f:
        return json.load(f)




def intact_fragments(path: str, info: dict, materials: MaterialSet, *, eta: float, target: str | None,
                     threshold: float = 0.5, largest: int = 10) -> dict:
    """The ``largest`` intact fragments of a snapshot -- friends-of-friends groups of particles with
    D < ``threshold`` (the intact threshold of ``objectives.intact_weight``) -- with masses, diameters
    and speeds in the initial frame of body ``target`` (what a laboratory measures: the target starts at
    rest).  Runs written before the initial velocities were recorded are measured in the run's frame."""
    res = analyze_snapshot(path, materials, eta=eta, damage_threshold=threshold)
    frags = res["fragments"]
    name = target
    v0 = (info.get("initial_velocity_m_s") or {}).get(name)
    v0 = np.zeros(3) if v0 is None else np.asarray(v0, np.float64)
    keep = np.flatnonzero(frags.damage < threshold)[:largest]
    total = res["total_mass"]
    rows = [{"mass_kg": float(frags.mass[k]), "mass_fraction": float(frags.mass[k] / total),
             "diameter_m": float(frags.diameter[k]), "particles": int(frags.particles[k]),
             "mean_damage": float(frags.damage[k]),
             "speed_target_frame_m_s": float(np.linalg.norm(frags.velocity[k] - v0))} for k in keep]
    return {"threshold_damage": threshold, "frame": f"initial frame of body {name!r}"
            if "initial_velocity_m_s" in info else "the run's frame (no initial velocities recorded)",
            "largest": rows}


def write_table(path: str, frags: fr.Fragments, speeds: np.ndarray) -> None:
    cols = ["rank", "mass_kg", "diameter_m", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s",
            "speed_rel_lr_m_s", "spin_x_rad_s", "spin_y_rad_s", "spin_z_rad_s", "particles", "mean_damage"]
    rows = [[k, f"{frags.mass[k]:.6e}", f"{frags.diameter[k]:.6e}", *(f"{a:.6e}" for a in frags.position[k]),
             *(f"{a:.6e}" for a in frags.velocity[k]), f"{speeds[k]:.6e}",
             *(f"{a:.6e}" for a in frags.spin[k]), int(frags.particles[k]), f"{frags.damage[k]:.4f}"]
            for k in range(len(frags))]
    io.write_csv(path, rows, cols)


def analyze_run(out_dir: str, materials: MaterialSet, *, eta: float, target: str | None,
                snapshot: str | None = None, time: float | None = None, link: float = 1.0,
                damage_threshold: float | None = None, plots: bool = True) -> dict:
    """Analyse a run directory (see the module docstring); returns the summary dict.  ``materials``, ``eta``
    and ``target`` as :func:`analyze_snapshot` (``jaxsph.impact.model.post_inputs(cfg)`` gives all three)."""
    snaps = io.snapshots(out_dir)
    if not snaps:
        raise FileNotFoundError(f"{out_dir!r}: no snapshots (NAME.NNNN.h5) to analyse")
    if snapshot is None:
        last, _, unreadable = io.last_readable(snaps)
        for msg in unreadable:
            logger.warning(f"analyze: {msg}; using the last readable snapshot, {os.path.basename(last)}")
        snaps = snaps[:snaps.index(last) + 1]
        if time is not None:
            times = [float(io.read_snapshot_time(s)) for s in snaps]
            snapshot = snaps[int(np.argmin(np.abs(np.asarray(times) - time)))]
    path = snapshot or snaps[-1]
    info = _run_info(out_dir)
    en = info.get("energetics") or {}
    res = analyze_snapshot(path, materials, eta=eta, link=link, damage_threshold=damage_threshold,
                           v_esc=en.get("v_esc_target"))
    frags, speeds = res["fragments"], res["speeds"]
    write_table(os.path.join(out_dir, "fragments.csv"), frags, speeds)
    summary = {k: v for k, v in res.items() if k not in ("fragments", "speeds", "labels", "state", "particle_speeds")}
    summary["intact_fragments"] = intact_fragments(path, info, materials, eta=eta, target=target)
    summary["figures"] = {
        "largest_remnant_fof_fraction": "largest connected friends-of-friends component (link = "
                                     f"{link} x (h0_i + h0_j), h0 = eta (m/rho0)^(1/3) the initial smoothing length); at the end of the fragmentation phase touching rubble "
                                     "counts as one body; largest_fragment_fof_fraction is the second largest",
        "bound_mass_fraction": "Benz & Asphaug (1999) iterative gravitationally bound mass around the largest "
                               "friends-of-friends body: the estimate of the largest remnant after reaccumulation"}
    if en and "Q_over_QstarD" in en:
        q = en["Q_over_QstarD"]
        summary.update({"Q_over_QstarD": q, "M_LR_ls2012": float(energetics.largest_remnant_ls2012(q)),
                        "M_LR_ba99_linear": float(energetics.largest_remnant_ba99(q))})
    with open(os.path.join(out_dir, "summary.json"), "w", encoding="utf-8") as f:
        json.dump(summary, f, indent=2, default=float)
    if plots:
        _plots(out_dir, res, info)
    return summary


def _plots(out_dir: str, res: dict, info: dict) -> None:
    plt = pyplot()
    frags, speeds, state = res["fragments"], res["speeds"], res["state"]
    t = res["time"]
    # cumulative SFD
    d, n = fr.cumulative_sfd(frags.diameter)
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    ax.loglog(d, n, "k.-", drawstyle="steps-post", label=f"friends-of-friends, t = {t:.3g} s")
    tot = res["total_mass"]
    rho_lr = frags.mass[0] / (np.pi / 6 * frags.diameter[0] ** 3)
    if res["bound_mass"] > 0:
        d_b = (6 * res["bound_mass"] / (np.pi * rho_lr)) ** (1 / 3)
        ax.axvline(d_b, color="tab:red", ls="--", label=f"bound mass (BA99) {100 * res['bound_mass'] / tot:.2g} %")
    ax.set(xlabel="fragment diameter D [m]", ylabel="N(>D)", title="cumulative size-frequency distribution")
    ax.legend(fontsize=8)
    save_figure(fig, os.path.join(out_dir, "sfd.png"))
    # velocity histogram
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    v_esc = res.get("v_esc")
    s = speeds[1:] if len(speeds) > 1 else speeds
    unit, label = (v_esc, "v / v_esc (target)") if v_esc else (1.0, "v [m/s]")
    s = np.maximum(s / unit, 1e-6)
    bins = np.logspace(np.log10(max(s.min(), 1e-3)), np.log10(max(s.max(), 1e-2)) + 1e-9, 30)
    ps = np.maximum(res["particle_speeds"] / unit, 1e-6)
    bins = np.logspace(np.log10(max(min(s.min(), ps.min()), 1e-3)), np.log10(max(s.max(), ps.max(), 1e-2)) + 1e-9,
                       40)
    pm = state["m"][state["active"]]
    ax.hist(ps, bins=bins, weights=pm / tot, histtype="step", color="k", label="particles: mass fraction")
    ax.hist(s, bins=bins, weights=frags.mass[1:] / tot if len(speeds) > 1 else None, histtype="step",
            color="tab:orange", label="fragments (not the largest): mass fraction")
    ax.hist(s, bins=bins, histtype="step", color="tab:blue", label="fragments: number", alpha=0.8)
    ax.set_xscale("log")
    if len(s) > 1:
        ax.set_yscale("log")
    if v_esc:
        ax.axvline(1.0, color="tab:red", ls="--", label=f"v_esc = {v_esc:.3g} m/s")
    ax.set(xlabel=label + ", relative to the largest remnant", ylabel="per bin",
           title=f"fragment speeds, t = {t:.3g} s")
    ax.legend(fontsize=8)
    save_figure(fig, os.path.join(out_dir, "velocities.png"))
    # damage picture: particles near the impact plane z = 0
    x, h = state["x"], state["h"]
    D = state["damage"] if state["damage"] is not None else np.zeros(len(x))
    sl = np.abs(x[:, 2]) < np.median(h)
    fig, ax = plt.subplots(figsize=(6, 5))
    sc = ax.scatter(x[sl, 0], x[sl, 1], c=D[sl], s=3, cmap="inferno", vmin=0, vmax=1)
    fig.colorbar(sc, ax=ax, label="damage D")
    # frame the bulk (1 - 99 % of the particles) with a margin; far ejecta fall outside
    lo = np.percentile(x[:, :2], 1, axis=0)
    hi = np.percentile(x[:, :2], 99, axis=0)
    c, half = 0.5 * (lo + hi), 0.65 * float(np.max(hi - lo))
    ax.set(aspect="equal", xlabel="x [m]", ylabel="y [m]", xlim=(c[0] - half, c[0] + half),
           ylim=(c[1] - half, c[1] + half), title=f"slice |z| < h, t = {t:.3g} s")
    save_figure(fig, os.path.join(out_dir, "damage.png"))
    # conservation
    rows = io.read_csv(os.path.join(out_dir, "diagnostics.csv"))
    if len(rows) > 1:
        tt = np.array([r["time"] for r in rows])
        e = np.array([r["E_tot"] for r in rows])
        p = np.array([[r["px"], r["py"], r["pz"]] for r in rows])
        L = np.array([[r["Lx"], r["Ly"], r["Lz"]] for r in rows])
        ek0 = rows[0]["E_kin"] + rows[0]["E_int"]
        pscale = rows[0]["mass"] * max(np.sqrt(2 * ek0 / rows[0]["mass"]), 1e-300)
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.semilogy(tt, np.abs(e / e[0] - 1) + 1e-17, label="|E/E0 - 1|")
        ax.semilogy(tt, np.linalg.norm(p - p[0], axis=1) / pscale + 1e-17, label="|dP| / (M v_rms)")
        Ls = max(np.linalg.norm(L[0]), 1e-300)
        ax.semilogy(tt, np.linalg.norm(L - L[0], axis=1) / Ls + 1e-17, label="|dL| / |L0|")
        ax.set(xlabel="t [s]", ylabel="relative drift", title="conservation")
        ax.legend(fontsize=8)
        save_figure(fig, os.path.join(out_dir, "conservation.png"))
