"""The seed's whole chain as one job: fragmentation (SPH), handoff, reaccumulation
(N-body) and the outcome's analysis.  ``jaxsph impact`` runs it.

Run directory (beside the fragmentation phase's files, see :mod:`jaxsph.impact.runner`):

    NAME.handoff.h5        the spheres at the handoff (rerun the N-body phase alone with
                           ``jaxsph reaccumulate DIR/NAME.handoff.h5 --out OTHER``)
    NAME.nbody.NNNN.h5     sphere snapshots at the N-body outputs (every body, aside ones too)
    NAME.xdmf              the XDMF over both phases' snapshots (ParaView/VisIt), rewritten after each
    nbody.csv              one row per N-body output (reaccumulation.DIAGNOSTICS)
    bodies.csv             the final bodies, largest first
    outcome.json           M_LR/M_tot, M_LF/M_tot, number of bodies, Q/Q*_D, the Leinhardt &
                           Stewart (2012) law's M_LR/M_tot at that Q/Q*_D, timings
    sfd_final.png          cumulative SFD of the final bodies, with the nearest Durda et al. (2007)
                           D = 100 km run's SFD scaled to the target's diameter
    velocities_final.png   differential histograms of the final bodies' speeds relative to the
                           largest remnant, escape speeds marked
    remnant_law.png        M_LR/M_tot against Q/Q*_D: this run, LS2012's law and Sevecek et al.
                           (2017, D = 10 km) digitized
"""

from __future__ import annotations

import json
import math
import os
import time

import jax
import numpy as np

from jaxsph.nbody import collisions as col
from jaxsph.impact import config as _config
from jaxsph.impact.config import Config, ImpactConfig, Reaccumulation
from jaxsph.post import energetics
from jaxsph import gravity as _gravity
from jaxsph.nbody import handoff

from jaxsph.nbody import reaccumulation as ra
from jaxsph import io
from jaxsph.formats import pkdgrav, xdmf
from jaxsph.logs import log_to, logger
from jaxsph.impact import model as _model, runner
from jaxsph.nbody import spheres as sp
from jaxsph.gravity import tree as _tree
from jaxsph.plotting import pyplot, save_figure

REFERENCE = os.environ.get("JAXSPH_REFERENCE", os.path.join(os.path.dirname(os.path.dirname(__file__)), "data"))


def nbody_model(rc: Reaccumulation) -> ra.NBody:
    """The N-body model of a validated ``[reaccumulation]`` table."""
    grav = (_tree.TreeGravity(theta=float(rc.theta)) if rc.gravity == "tree"
            else _gravity.DirectGravity())
    rules = col.CollisionRules(mode=rc.collisions, merge_speed=float(rc.merge_speed),
                               restitution_normal=float(rc.restitution_normal),
                               restitution_tangential=float(rc.restitution_tangential), passes=int(rc.passes))
    return ra.NBody(gravity=grav, rules=rules, dt_max=float(rc.dt_max), accel_factor=float(rc.accel_factor),
                    capacity=int(rc.capacity))


def output_times(rc: Reaccumulation) -> list[float]:
    if rc.output_times != _config.AUTO:
        return sorted(float(t) for t in rc.output_times if t < rc.end_time)
    return [10.0**k for k in range(1, 12) if 10.0**k < rc.end_time]


def reaccumulate(cfg: Config, text: str, s: sp.Spheres, t0: float, out_dir: str, name: str, *,
                 target_radius: float | None = None, progress: bool = True) -> tuple[ra.Result, dict]:
    """The N-body phase from spheres ``s`` at run time ``t0`` into ``out_dir`` (messages to its run.log)."""
    with log_to(os.path.join(out_dir, "run.log"), echo=progress):
        return _reaccumulate(cfg, text, s, t0, out_dir, name, target_radius)


def _reaccumulate(cfg, text, s, t0, out_dir, name, target_radius):
    rc = cfg.reaccumulation
    model = nbody_model(rc)
    log = logger.info
    if rc.aside_distance == _config.AUTO:
        R = target_radius if target_radius else float(np.cbrt(np.sum(np.asarray(s.r) ** 3)))
        aside = 2.0 * R
    else:
        aside = float(rc.aside_distance)
    log(f"N-body phase: {s.n} spheres, {rc.gravity} gravity, collisions {rc.collisions}, "
        f"{rc.end_time:.4g} s after the handoff (t = {t0:.4g} s); set aside beyond {aside:.4g} m")
    index = [0]
    rows: list[dict] = []

    def on_output(t, c, escaped, row):
        res = ra.Result(spheres=c.s, escaped=escaped, t=t, steps=int(c.step), history=[])
        fb = ra.final_bodies(res)
        s_all = sp.make_spheres(fb["x"], fb["v"], fb["m"], fb["r"], fb["w"], aside=fb["aside"], origin=fb["origin"])
        sp.write_spheres(os.path.join(out_dir, f"{name}.nbody.{index[0]:04d}.h5"), s_all, t0 + t, row["step"],
                         config=text)
        xdmf.write_run(out_dir, name)
        index[0] += 1
        rows.append(dict(row, t_run=t0 + row["t"]))
        io.write_csv(os.path.join(out_dir, "nbody.csv"), rows, list(rows[0]))

    wall = time.perf_counter()
    res = ra.run(model, s, float(rc.end_time), outputs=output_times(rc), aside_distance=aside,
                 energy_tolerance=float(rc.energy_tolerance), on_output=on_output, log=log)
    info = {"wall_s": time.perf_counter() - wall, "steps": res.steps, "aside_distance_m": aside,
            "energy_error_final": res.history[-1]["energy_error"] if res.history else None}
    log(f"N-body phase done: {res.steps} steps, {info['wall_s']:.1f} s wall")
    return res, info


def durda_reference(q_ratio: float, speed: float, angle: float):
    """The Durda et al. (2007) digitized run nearest in (speed, angle, log Q/Q*_D), or None."""
    path = os.path.join(REFERENCE, "collision-sfd-digitized.json")
    if not os.path.exists(path):
        return None
    with open(path, encoding="utf-8") as f:
        runs = json.load(f)["durda2007_sfd"]["runs"]
    key = lambda r: (abs(r["v_kms"] - speed / 1e3) > 0.01, abs(r["angle_deg"] - angle) > 0.5,
                     abs(math.log(r["Q_over_QstarD"] / q_ratio)))
    return min(runs, key=key)


def sevecek2017():
    path = os.path.join(REFERENCE, "collision-sfd-digitized.json")
    if not os.path.exists(path):
        return None
    with open(path, encoding="utf-8") as f:
        return np.asarray(json.load(f)["sevecek2017_fig4_digitized"]["M_LR_over_M_pb"])


def outcome(bodies: dict, energetics_: dict | None, out_dir: str, *, t: float, plots: bool = True,
            impact: ImpactConfig | None = None, target_diameter: float | None = None, extra: dict | None = None) -> dict:
    """Largest remnant, SFD and speeds of the final bodies; writes bodies.csv, figures and
    outcome.json (with ``extra`` added).  With the run's ``impact`` and ``target_diameter`` [m] the SFD
    figure shows Durda et al.'s nearest published run."""
    m, r, v = bodies["m"], bodies["r"], bodies["v"]
    order = np.argsort(-m, kind="stable")
    m, r, v, x = m[order], r[order], v[order], bodies["x"][order]
    # the colliding mass: vapour left out at the handoff still counts (Durda et al.'s M_tot)
    vapour = float((extra or {}).get("handoff", {}).get("vapour_mass_kg", 0.0))
    total = float(m.sum()) + vapour
    rel = np.linalg.norm(v - v[0], axis=1)
    res = {"time_s": t, "bodies": int(len(m)), "total_mass_kg": total, "M_LR_over_M_tot": float(m[0] / total),
           "M_LF_over_M_tot": float(m[1] / total) if len(m) > 1 else 0.0, "D_LR_m": float(2 * r[0]),
           "bodies_aside": int(np.sum(bodies["aside"])),
           "v_esc_largest_remnant_m_s": float(energetics.escape_speed(m[0], r[0]))}
    if energetics_:
        res["v_esc_target_m_s"] = energetics_.get("v_esc_target")
        if "Q_over_QstarD" in energetics_:
            q = energetics_["Q_over_QstarD"]
            res.update({"Q_over_QstarD": q, "M_LR_ls2012": float(energetics.largest_remnant_ls2012(q))})
        res["mass_fraction_above_v_esc_target"] = float(m[1:][rel[1:] > energetics_["v_esc_target"]].sum() / total) \
            if energetics_.get("v_esc_target") else None
    io.write_csv(os.path.join(out_dir, "bodies.csv"),
                 [[k, f"{m[k]:.6e}", f"{2 * r[k]:.6e}", *(f"{a:.6e}" for a in x[k]), *(f"{a:.6e}" for a in v[k]),
                   f"{rel[k]:.6e}"] for k in range(len(m))],
                 ["rank", "mass_kg", "diameter_m", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s",
                  "speed_rel_lr_m_s"])
    if plots:
        _plots(out_dir, res, 2 * r, rel, m, impact, target_diameter)
    res.update(extra or {})
    with open(os.path.join(out_dir, "outcome.json"), "w", encoding="utf-8") as f:
        json.dump(res, f, indent=2, default=float)
    return res


def _plots(out_dir, res, D, rel, m, impact, target_diameter):
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    d = np.sort(D)[::-1]
    ax.loglog(d, np.arange(1, len(d) + 1), "k.-", drawstyle="steps-post", label=f"jaxsph, t = {res['time_s']:.3g} s")
    if impact and target_diameter and "Q_over_QstarD" in res:
        ref = durda_reference(res["Q_over_QstarD"], impact.speed, impact.angle)
        if ref is not None:
            sfd = np.asarray(ref["sfd"])
            ax.loglog(sfd[:, 0] * 1e3 * target_diameter / 100e3, sfd[:, 1], "--", color="tab:blue",
                      label=f"Durda et al. 2007 {ref['file'][:-4]} (D = 100 km, Q/Q*_D = {ref['Q_over_QstarD']:.2g}),"
                            f" D scaled x{target_diameter / 100e3:.3g}")
    ax.set(xlabel="body diameter D [m]", ylabel="N(>D)", title="cumulative SFD after reaccumulation")
    ax.legend(fontsize=7)
    save_figure(fig, os.path.join(out_dir, "sfd_final.png"))

    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    s = np.maximum(rel[1:], 1e-6)
    if len(s):
        bins = np.logspace(np.log10(max(s.min(), 1e-4)), np.log10(max(s.max(), 1e-3)) + 1e-9, 40)
        ax.hist(s, bins=bins, histtype="step", color="tab:blue", label="bodies: number")
        ax.hist(s, bins=bins, weights=m[1:] / m.sum(), histtype="step", color="k", label="bodies: mass fraction")
        ax.set_xscale("log")
        ax.set_yscale("log")
    for key, colour, lab in (("v_esc_target_m_s", "tab:red", "v_esc target"),
                             ("v_esc_largest_remnant_m_s", "tab:orange", "v_esc largest remnant")):
        if res.get(key):
            ax.axvline(res[key], color=colour, ls="--", label=f"{lab} = {res[key]:.3g} m/s")
    ax.set(xlabel="speed relative to the largest remnant [m/s]", ylabel="per bin",
           title="differential speed distribution (final bodies)")
    ax.legend(fontsize=7)
    save_figure(fig, os.path.join(out_dir, "velocities_final.png"))

    if "Q_over_QstarD" in res:
        fig, ax = plt.subplots(figsize=(5.5, 4.5))
        q = np.logspace(-2, 1.5, 200)
        ax.semilogx(q, np.asarray(energetics.largest_remnant_ls2012(q)), "k-", label="Leinhardt & Stewart 2012")
        sv = sevecek2017()
        if sv is not None:
            ax.semilogx(sv[:, 0], sv[:, 1], "s", ms=3, color="tab:green", label="Sevecek et al. 2017 (D = 10 km)")
        ax.semilogx([res["Q_over_QstarD"]], [res["M_LR_over_M_tot"]], "r*", ms=12, label="this run")
        ax.set(xlabel="Q / Q*_D", ylabel="M_LR / M_tot", ylim=(0, 1.05), title="largest remnant")
        ax.legend(fontsize=8)
        save_figure(fig, os.path.join(out_dir, "remnant_law.png"))


def target_radius(p) -> float:
    """Equivalent radius [m] of the plan's target body (the first body without an impact)."""
    names = [b.name for b in p.bodies]
    return (p.bodies[names.index(p.impact.target)] if p.impact else p.bodies[0]).equivalent_radius


def impact(cfg: Config, text: str, out_dir: str, *, progress: bool = True, plots: bool = True,
           resume: bool = False, fragmentation: dict | None = None) -> dict:
    """Fragmentation, handoff, reaccumulation and analysis of ``cfg`` into ``out_dir``.

    ``resume``: continue the fragmentation phase in ``out_dir`` from its last snapshot (``runner.run``'s
    resume; a finished phase returns at once) and run the handoff and the N-body phase again from its end:
    the N-body phase has no snapshot resume, and rerunning it from the same handoff repeats it exactly.
    ``fragmentation``: the result of a fragmentation phase that already ran into ``out_dir``
    (``runner.run``'s, or a member's of ``runner.run_lockstep``); it is not run again."""
    from jaxsph.post import analysis

    wall = time.perf_counter()
    if fragmentation is None:
        sph = runner.run(cfg, text, out_dir, progress=progress, resume=resume)
        t_sph = time.perf_counter() - wall
    else:
        sph, t_sph = fragmentation, float(fragmentation["wall_s"])
    post = time.perf_counter()
    inputs = _model.post_inputs(cfg)
    frag_summary = analysis.analyze_run(out_dir, **inputs, plots=plots)
    rc = cfg.reaccumulation
    name = cfg.run.name
    last = sph["snapshots"][-1]
    jax.config.update("jax_enable_x64", cfg.run.precision == "float64")
    s, hinfo = handoff.from_snapshot(last, inputs["materials"], eta=inputs["eta"], keep_intact=rc.keep_intact,
                                     intact_damage=rc.intact_damage,
                                     remove_vapour=rc.remove_vapour,
                                     vapour_energy=None if rc.vapour_energy == _config.AUTO else rc.vapour_energy)
    t0 = float(sph["t"])
    handoff.write(os.path.join(out_dir, f"{name}.handoff.h5"), s, hinfo, t0, text)
    p = _model.plan(cfg, text)
    R = target_radius(p)
    res, ninfo = reaccumulate(cfg, text, s, t0, out_dir, name, target_radius=R, progress=progress)
    extra = {"handoff_time_s": t0, "handoff": hinfo, "sph_wall_s": t_sph, "nbody_wall_s": ninfo["wall_s"],
             "nbody_steps": ninfo["steps"], "nbody_energy_error": ninfo["energy_error_final"],
             "total_wall_s": t_sph + time.perf_counter() - post,
             "fragmentation_phase": {k: frag_summary.get(k) for k in (
                 "largest_remnant_fof_fraction", "bound_mass_fraction", "mass_fraction_above_v_esc")}}
    return outcome(ra.final_bodies(res), p.energetics, out_dir, t=t0 + res.t, plots=plots, impact=cfg.impact,
                   target_diameter=2 * R, extra=extra)


def reaccumulate_file(handoff_path: str, out_dir: str, cfg: Config | None = None, text: str | None = None, *,
                      progress: bool = True, plots: bool = True, end_time: float | None = None) -> dict:
    """Rerun the N-body phase alone from a handoff (or any sphere) snapshot, or start it from a pkdgrav
    ``.ss`` file.

    The [run] precision and name and the [reaccumulation] settings come from ``cfg`` or, for a sphere
    snapshot, from the config it carries.  A ``.ss`` file records no config and no impact: without
    ``cfg`` the defaults of [run] and [reaccumulation] apply, and the outcome has no Q/Q*_D or Durda
    reference unless ``cfg`` describes the impact."""
    if handoff_path.lower().endswith(".ss"):
        if cfg is None:
            text = ""
            cfg = _config.nbody_defaults()
        jax.config.update("jax_enable_x64", cfg.run.precision == "float64")
        s, info = pkdgrav.read_ss(handoff_path)
        attrs = {"time": info["time"]}
    else:
        with io.open_h5(handoff_path) as f:
            missing = [k for k in sp.SPHERES_REQUIRED if k not in f]
            if missing:
                raise ValueError(f"sphere snapshot {handoff_path}: missing datasets {missing} (need "
                                 f"{list(sp.SPHERES_REQUIRED)}; has {sorted(f.keys())})")
            stored = f.attrs.get("config", "")
        stored = stored.decode() if isinstance(stored, bytes) else stored
        if cfg is None:
            if not stored:
                raise ValueError(f"{handoff_path}: no config attribute; give a CONFIG.toml")
            text = stored
            cfg = _config.loads(text)
        # precision first: the spheres are read into the run's dtype
        jax.config.update("jax_enable_x64", cfg.run.precision == "float64")
        s, attrs = sp.read_spheres(handoff_path)
    cfg = _config.with_nbody_end_time(cfg, end_time)
    if os.path.exists(out_dir) and os.listdir(out_dir):
        raise runner.RunError(f"output directory {out_dir!r} is not empty")
    os.makedirs(out_dir, exist_ok=True)
    if cfg.bodies:
        p = _model.plan(cfg, text)
        R, energetics_, impact_ = target_radius(p), p.energetics, cfg.impact
    else:
        R, energetics_, impact_ = None, None, None
    t0 = float(attrs.get("time", 0.0))
    res, ninfo = reaccumulate(cfg, text, s, t0, out_dir, cfg.run.name, target_radius=R, progress=progress)
    extra = {"nbody_wall_s": ninfo["wall_s"], "nbody_steps": ninfo["steps"], "source": handoff_path}
    if attrs.get("handoff"):  # the handoff's own record (vapour left out there still counts in M_tot)
        h = attrs["handoff"]
        extra["handoff"] = json.loads(h.decode() if isinstance(h, bytes) else h)
    return outcome(ra.final_bodies(res), energetics_, out_dir, t=t0 + res.t, plots=plots, impact=impact_,
                   target_diameter=None if R is None else 2 * R, extra=extra)
