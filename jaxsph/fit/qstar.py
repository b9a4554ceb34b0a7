"""Q*_D by bisection: the specific impact energy that leaves half the mass in the largest remnant.

Benz & Asphaug (1999, "BA99") define the catastrophic-disruption threshold Q*_D as the
specific energy Q = m_p v^2 / (2 M_t) at which the largest remnant holds M_LR/M_tot = 0.5.
``find_qstar`` measures it with jaxsph for one target radius, speed and angle: each trial is
an impact (a member of a sweep, below, of a config built here) with the projectile sized for a chosen
ratio q = Q / Q*_D,BA99(R); M_LR/M_tot is measured at the end of the fragmentation phase;
bisection in ln q brackets M_LR/M_tot = 0.5, and the answer is the ln-linear interpolation
between the last bracket ends, Q*_D = q* Q*_D,BA99.

How M_LR is measured, by regime (chosen from BA99's own law, so the rule is stated before
any run): where the gravity term B rho R^b is below ``GRAVITY_SHARE`` (10 %) of BA99's Q*_D
at R the target is in the strength regime and M_LR is the largest *intact* fragment (a
friends-of-friends group of particles with D < 0.5, the threshold of
``objectives.intact_weight``): fractured material is dust that gravity cannot hold. Above
it, self-gravity is switched on in the SPH phase (direct sum) and M_LR is the BA99 iterated
bound mass around the largest friends-of-friends body at the end of the fragmentation
phase -- SPH alone plus the bound-mass estimate, not the N-body reaccumulation (which
``jaxsph impact`` runs; at Q ~ Q*_D the bound-mass estimate and the reaccumulated M_LR of
the qstar-1km preset agreed to 1 %: 75 % and 74 %, README).

The trials of one (radius, speed) run in rounds, each round a sweep of whole impacts
(``jaxsph.impact.sweep``) whose members differ only in the projectile's radius: round 0 the two
bracket ends, then K trials per round equally spaced in ln q (K = 1: bisection; by default K is the
number of ``jax.distributed`` processes, so that on P GPUs or hosts P trials run at once and each
round narrows the bracket (P + 1)-fold).

Outputs (``out_dir``): ``request.json`` (the search's arguments, what ``--resume`` continues),
``vV_RR/roundNN/`` (round NN of the point at speed V and radius R: a sweep directory, each trial's
run in ``members/NNN/`` with its measured M_LR/M_tot in ``qstar_trial.json``; the round's
``ensemble.csv`` has the sweep's columns, whose M_LR is the friends-of-friends body over every
particle, not this module's measure), ``qstar.csv`` (one row per trial: radius, speed, q, Q, M_LR/M_tot, regime,
run directory), ``qstar.json`` (per radius: Q*_D, the BA99 value, their ratio, the particle count
and bracket) and ``qstar.png`` (the measured Q*_D over BA99's curve).  A search killed at any point
and resumed (``jaxsph qstar --resume DIR``) reads its finished trials back, replays the same
decisions, resumes the unfinished trial and ends with the same tables.
"""

from __future__ import annotations

import json
import logging
import math
import numbers
import os
import shutil
from dataclasses import dataclass

import jax
import numpy as np

from jaxsph import __version__
from jaxsph.post import analysis, energetics
from jaxsph.fit import law_reference
from jaxsph import io
from jaxsph.impact import runner
from jaxsph.impact import sweep as sweep_mod
from jaxsph.impact.model import snapshot_inputs
from jaxsph.impact import config as _config
from jaxsph.materials import library as _materials
from jaxsph.io import write_csv

log = logging.getLogger("jaxsph.fit.qstar")

GRAVITY_SHARE = 0.1  # gravity term of BA99's law above this share of Q*_D: gravity regime
INTACT_DAMAGE = 0.5  # D below which a particle is intact (objectives.intact_weight's threshold)


@dataclass(frozen=True)
class Trial:
    radius: float
    speed: float
    q: float
    Q: float
    m_lr: float
    regime: str
    run_dir: str


def regime(material: str, radius: float, speed: float) -> tuple[str, float]:
    """("strength" | "gravity", the gravity term's share of BA99's Q*_D at ``radius`` [m])."""
    law = energetics.qstar_law(material, speed)
    rho = _materials.material(material).rho0
    strength_only = energetics.QStarLaw(law.Q0, law.a, 0.0, law.b, law.speed)
    share = 1.0 - float(strength_only(radius, rho)) / float(law(radius, rho))
    return ("gravity" if share > GRAVITY_SHARE else "strength"), share


def trial_config(material: str, radius: float, speed: float, angle: float, q: float, *, particles: int,
                 projectile_particles: int, gravity: bool, seed: int = 0) -> tuple[dict, float]:
    """(raw run config for the trial, projectile radius [m]): a ``material`` sphere of ``radius``
    hit at ``speed``, ``angle`` by a sphere of the same material with Q = q Q*_D,BA99(R)."""
    mat = _materials.material(material)
    K, mu = mat.strength.get("bulk_modulus", 0.0), mat.strength.get("shear_modulus", 0.0)
    crossing = 2.0 * radius / math.sqrt((K + 4.0 * mu / 3.0) / mat.rho0)
    # outputs every sound-crossing time: the auto end is checked at outputs (>= 5 crossings, settled over 2)
    raw = {"run": {"name": "trial", "seed": seed, "output_interval": crossing},
           "physics": {"gravity": "direct" if gravity else "off"},
           "bodies": [{"name": "target", "material": material, "radius": float(radius), "particles": int(particles)},
                      {"name": "projectile", "material": material, "radius": float(radius) / 30.0,
                       "particles": int(projectile_particles)}],
           "impact": {"target": "target", "projectile": "projectile", "speed": float(speed), "angle": float(angle)}}
    return law_reference.member_config(raw, q)


def measure(run_dir: str, kind: str) -> float:
    """M_LR/M_tot at the end of the run in ``run_dir``: largest intact fragment (strength) or
    bound mass (gravity)."""
    last = io.snapshots(run_dir)[-1]
    inputs = snapshot_inputs(last)
    if kind == "strength":
        res = analysis.analyze_snapshot(last, inputs["materials"], eta=inputs["eta"], damage_threshold=INTACT_DAMAGE)
        return float(res["largest_remnant_fof_fraction"])
    return float(analysis.analyze_snapshot(last, inputs["materials"], eta=inputs["eta"])["bound_mass_fraction"])


def check_bracket(bracket) -> tuple[float, float]:
    """The (q_lo, q_hi) bracket in units of BA99's Q*_D, validated before any run."""
    try:
        lo, hi = (float(b) for b in bracket)
    except (TypeError, ValueError):
        raise _config.ConfigError(f"--bracket = {bracket!r}: give two numbers q_lo,q_hi (Q / Q*_D,BA99)") from None
    if not (0 < lo < hi and math.isfinite(hi)):
        raise _config.ConfigError(f"--bracket = {lo:g},{hi:g}: need 0 < q_lo < q_hi (Q / Q*_D,BA99)")
    return lo, hi


def check_rounds(iterations, trials_per_round) -> tuple[int, int]:
    """(rounds after the bracket ends, trials per round), validated before any run; ``trials_per_round``
    None: one per process of a ``jax.distributed`` run (1, plain bisection, in one process)."""
    if not (isinstance(iterations, int) and iterations >= 0):
        raise _config.ConfigError(f"--iterations = {iterations!r}: give the number of rounds, an integer >= 0")
    k = jax.process_count() if trials_per_round is None else trials_per_round
    if not (isinstance(k, int) and k >= 1):
        raise _config.ConfigError(f"--trials-per-round = {k!r}: give an integer >= 1 (1: bisection)")
    return iterations, k


def find_qstar(material: str, radius: float, speed: float, out_dir: str, *, angle: float = 45.0,
               particles: int = 2000, projectile_particles: int = 30, bracket=(0.3, 3.0), iterations: int = 4,
               seed: int = 0, trials_per_round: int | None = None, resume: bool = False,
               trials: list | None = None, batch=None) -> dict:
    """Q*_D [J/kg] of ``material`` at ``radius`` [m] and ``speed`` [m/s] (module docstring).

    Round 0 runs the bracket ends; each of the ``iterations`` rounds after it runs ``trials_per_round``
    trials equally spaced in ln q inside the bracket and keeps the pair of neighbours that straddles
    M_LR/M_tot = 0.5 (one trial: bisection).  Each round is a sweep (:func:`jaxsph.impact.sweep.start`,
    phase "sph") in ``out_dir/roundNN/`` whose members differ only in the projectile's radius, so they
    share their compiled programs and, under ``jax.distributed``, run on different processes at once.
    ``resume``: rounds already in ``out_dir`` are resumed (finished trials are read, not rerun).
    ``batch``: the sweep's (:func:`jaxsph.impact.sweep.batch_size`; auto: a process's trials of a round
    step as one lockstep batch on an accelerator, one after the other on a CPU).
    Appends each :class:`Trial` to ``trials``; raises ConfigError when the bracket does not bracket 0.5."""
    lo, hi = check_bracket(bracket)
    iterations, k = check_rounds(iterations, trials_per_round)
    kind, share = regime(material, radius, speed)
    law = energetics.qstar_law(material, speed)
    qs_ba99 = float(law(radius, _materials.material(material).rho0))
    trials = [] if trials is None else trials
    base, _ = trial_config(material, radius, speed, angle, 1.0, particles=particles,
                           projectile_particles=projectile_particles, gravity=kind == "gravity", seed=seed)
    text = _config.to_text(base, f"jaxsph qstar trials: {material}, R = {radius:g} m, {speed:g} m/s; each member "
                                 "sets the projectile's radius")

    def run_round(n: int, qs: list[float]) -> list[float]:
        rdir = os.path.join(out_dir, f"round{n:02d}")
        members = [sweep_mod.Member(i, float(angle), float(speed), int(seed),
                                projectile_radius=law_reference.member_config(base, q)[1]) for i, q in enumerate(qs)]
        log.info("R = %g m, v = %g m/s, round %d: Q/Q*_D,BA99 = %s", radius, speed, n,
                 ", ".join(f"{q:.4g}" for q in qs))
        # every process looks before any clears or writes (nothing of this round is written before this)
        started = os.path.exists(os.path.join(rdir, "sweep.json"))
        cleared = resume and not started and os.path.exists(rdir)  # killed before its sweep.json: nothing ran
        sweep_mod.barrier("jaxsph qstar: round looked")
        if resume and started:
            _check_round(rdir, members, text)
            res = sweep_mod.resume(rdir, progress=False, batch=batch)
        else:
            if cleared and jax.process_index() == 0:
                shutil.rmtree(rdir, ignore_errors=True)  # a failure shows below, on every process
            sweep_mod.barrier("jaxsph qstar: round cleared")
            if cleared and os.path.exists(rdir):
                raise sweep_mod.SweepError(f"--resume: could not clear the half-written round {rdir}; remove it")
            res = sweep_mod.start(text, rdir, members, phase="sph", progress=False, batch=batch)
        if len(res["rows"]) != len(members):  # a trial failed on another process: stop on every one
            raise sweep_mod.SweepError(f"{rdir}: {len(members) - len(res['rows'])} trial(s) did not finish (their "
                                       f"errors are in ensemble.*.log); continue with jaxsph qstar --resume")
        # process 0 measures each finished trial once and writes it beside the trial; every process reads
        # the same numbers back, so all take the same decisions, and a resume reads instead of measuring
        failed = None
        if jax.process_index() == 0:
            try:
                for m, q in zip(members, qs):
                    path = os.path.join(sweep_mod.member_dir(rdir, m), TRIAL_FILE)
                    if not os.path.exists(path):
                        io.write_json(path, {"q_over_ba99": q, "regime": kind,
                                             "M_LR_over_M_tot": measure(os.path.dirname(path), kind)})
            except Exception as exc:  # every process must still reach the barrier, then fail alike
                failed = f"{type(exc).__name__}: {exc}"
        sweep_mod.barrier("jaxsph qstar: measured")
        out = []
        for m, q in zip(members, qs):
            mdir = sweep_mod.member_dir(rdir, m)
            path = os.path.join(mdir, TRIAL_FILE)
            if not os.path.exists(path):
                raise sweep_mod.SweepError(f"{m.describe()} in {mdir}: its M_LR/M_tot could not be measured "
                                           f"({failed or 'on process 0; see its log'})")
            with open(path, encoding="utf-8") as f:
                value = float(json.load(f)["M_LR_over_M_tot"])
            if not math.isfinite(value):
                raise sweep_mod.SweepError(f"{m.describe()} in {mdir}: M_LR/M_tot = {value} (not finite); delete "
                                           f"{TRIAL_FILE} and member.json there to run the trial again")
            trials.append(Trial(radius, speed, q, q * qs_ba99, value, kind, mdir))
            log.info("R = %g m, v = %g m/s: Q/Q*_D,BA99 = %.4g -> M_LR/M_tot = %.4f (%s regime)", radius, speed, q,
                     value, kind)
            out.append(value)
        return out

    m_lo, m_hi = run_round(0, [lo, hi])
    if not (m_lo > 0.5 > m_hi):
        raise _config.ConfigError(
            f"--bracket = {lo:g},{hi:g} does not bracket M_LR/M_tot = 0.5 at R = {radius:g} m: "
            f"M_LR/M_tot = {m_lo:.3f} at q = {lo:g} and {m_hi:.3f} at q = {hi:g} (need > 0.5, then < 0.5); "
            "widen it")
    for n in range(1, iterations + 1):
        qs = [math.exp(math.log(lo) + j / (k + 1) * (math.log(hi) - math.log(lo))) for j in range(1, k + 1)]
        points = [(lo, m_lo), *zip(qs, run_round(n, qs)), (hi, m_hi)]
        # the first point at or below one half, so a noisy non-monotone M_LR(q) still gives a straddling pair
        j = next(i for i in range(1, len(points)) if points[i][1] <= 0.5)
        (lo, m_lo), (hi, m_hi) = points[j - 1], points[j]
    # ln-linear interpolation of M_LR between the bracket ends
    w = (m_lo - 0.5) / (m_lo - m_hi)
    q_star = math.exp(math.log(lo) + w * (math.log(hi) - math.log(lo)))
    return {"material": material, "radius_m": radius, "speed_m_s": speed, "angle_deg": angle,
            "particles": particles, "projectile_particles": projectile_particles, "regime": kind,
            "gravity_share_ba99": share, "measure": "largest intact fragment (D < 0.5)" if kind == "strength"
            else "BA99 bound mass at the end of the fragmentation phase",
            "rounds": iterations + 1, "trials_per_round": k,
            "bracket_final": [lo, hi], "M_LR_at_bracket": [m_lo, m_hi], "q_star": q_star,
            "QstarD_J_per_kg": q_star * qs_ba99, "QstarD_ba99_J_per_kg": qs_ba99,
            "ratio_to_ba99": q_star, "within_factor_1p5": bool(1 / 1.5 <= q_star <= 1.5)}


def _check_round(rdir: str, members: list, text: str) -> None:
    with open(os.path.join(rdir, "sweep.json"), encoding="utf-8") as f:
        spec = json.load(f)
    had = [sweep_mod.Member(**m) for m in spec["members"]]
    if spec.get("config_sha256") != sweep_mod.digest(text):
        raise _config.ConfigError(f"--resume: {rdir}'s trials were run with another trial config than this "
                                  f"Q*_D search builds (its config.toml differs); not a round of this search")
    if had != members:
        raise _config.ConfigError(f"--resume: {rdir} holds other trials than this Q*_D search would run "
                                  f"({[m.projectile_radius for m in had]} m against "
                                  f"{[m.projectile_radius for m in members]} m); not a round of this search")


REQUEST = "request.json"  # the search's own arguments: what --resume continues
TRIAL_FILE = "qstar_trial.json"  # beside a trial's member.json: its q and measured M_LR/M_tot


def sweep(material: str, radii, speeds, out_dir: str, *, batch=None, **kw) -> list[dict]:
    """``find_qstar`` for every radius x speed; writes request.json, qstar.csv, qstar.json and qstar.png.
    ``kw``: ``find_qstar``'s keyword arguments; ``batch`` (how the trials run, not part of the search's
    definition): theirs."""
    if os.path.exists(out_dir) and os.listdir(out_dir):
        raise runner.RunError(f"output directory {out_dir!r} is not empty (continue a search with --resume)")
    radii, speeds = [float(r) for r in radii], [float(v) for v in speeds]
    for r in radii:
        if not (r > 0 and math.isfinite(r)):
            raise _config.ConfigError(f"--radii: {r!r} is not a positive radius (m)")
    for v in speeds:
        if not (v > 0 and math.isfinite(v)):
            raise _config.ConfigError(f"--speeds: {v!r} is not a positive speed (m/s)")
    for flag, vals in (("--radii", radii), ("--speeds", speeds)):
        if len({_point_name(x) for x in vals}) != len(vals):
            raise _config.ConfigError(f"{flag} {vals}: a value is repeated")
    for v in speeds:
        energetics.qstar_law(material, v)  # a material without a BA99 law fails here, before any run
    check_bracket(kw.get("bracket", (0.3, 3.0)))
    sweep_mod.batch_size(batch, 1)
    _check_trials(material, radii, speeds, kw)
    # resolved now, so that a resume with another number of processes replays the same rounds
    kw["trials_per_round"] = check_rounds(kw.get("iterations", 4), kw.get("trials_per_round"))[1]
    request = {"version": __version__, "material": material, "radii_m": radii, "speeds_m_s": speeds,
               **{key: list(val) if isinstance(val, tuple) else val for key, val in kw.items()}}
    sweep_mod.barrier("jaxsph qstar: checked")
    if jax.process_index() == 0:
        os.makedirs(out_dir, exist_ok=True)
        io.write_json(os.path.join(out_dir, REQUEST), request)
    sweep_mod.barrier("jaxsph qstar: directory")
    return _search(request, out_dir, resume=False, batch=batch)


def resume(out_dir: str, *, batch=None) -> list[dict]:
    """Continue the Q*_D search in ``out_dir`` (killed at any point): finished trials are read back and
    the bisection replays them, unfinished trials resume or start; the result equals an uninterrupted
    search's."""
    path = os.path.join(out_dir, REQUEST)
    if not os.path.exists(path):
        raise runner.RunError(f"--resume {out_dir!r}: no {REQUEST} (not a jaxsph qstar directory)")
    with open(path, encoding="utf-8") as f:
        request = json.load(f)
    sweep_mod.batch_size(batch, 1)
    return _search(request, out_dir, resume=True, batch=batch)


_KWARGS = ("angle", "particles", "projectile_particles", "bracket", "iterations", "seed", "trials_per_round")


def _search(request: dict, out_dir: str, *, resume: bool, batch=None) -> list[dict]:
    material = request["material"]
    kw = {k: request[k] for k in _KWARGS if k in request}
    trials: list[Trial] = []
    results, missed = [], []
    for v in request["speeds_m_s"]:
        for r in request["radii_m"]:
            try:
                results.append(find_qstar(material, r, v, os.path.join(out_dir, f"v{_point_name(v)}_R{_point_name(r)}"),
                                          trials=trials, resume=resume, batch=batch, **kw))
            except _config.ConfigError as e:
                if str(e).startswith("--resume"):
                    raise
                # a bracket that misses at one radius should not cost the others their runs: the
                # point is recorded with the reason, the sweep goes on, and the error comes at the end
                missed.append(str(e))
                results.append({"material": material, "radius_m": r, "speed_m_s": v, "error": str(e)})
            if jax.process_index() == 0:
                _write(out_dir, trials, results)
    if jax.process_index() == 0:
        plot(out_dir, material, [r for r in results if "error" not in r])
    if missed:
        raise _config.ConfigError("; ".join(missed) + f" (the other points are in {out_dir}/qstar.json)")
    return results


def _point_name(x: float) -> str:
    return f"{x:.12g}"


def _check_trials(material: str, radii, speeds, kw: dict) -> None:
    """The flags every trial config takes, checked (naming the flag) and each point's trial config
    validated, before anything is written."""
    angle = kw.get("angle", 45.0)
    if not (isinstance(angle, (int, float)) and 0 <= angle < 90):
        raise _config.ConfigError(f"--angle = {angle!r}: must lie in [0, 90) degrees from the surface normal")
    for flag, key in (("--particles", "particles"), ("--projectile-particles", "projectile_particles")):
        n = kw.get(key, 1)
        if not (isinstance(n, numbers.Integral) and n >= 1):
            raise _config.ConfigError(f"{flag} = {n!r}: give a whole number of particles >= 1")
    for v in speeds:
        for r in radii:
            raw, _ = trial_config(material, r, v, angle, 1.0, particles=kw.get("particles", 2000),
                                  projectile_particles=kw.get("projectile_particles", 30),
                                  gravity=regime(material, r, v)[0] == "gravity", seed=kw.get("seed", 0))
            try:
                _config.validate(raw)
            except _config.ConfigError as e:
                raise _config.ConfigError(f"the trial config at R = {r:g} m, v = {v:g} m/s: {e}") from None


def _write(out_dir: str, trials: list[Trial], results: list[dict]) -> None:
    write_csv(os.path.join(out_dir, "qstar.csv"),
              [[t.radius, t.speed, t.q, t.Q, t.m_lr, t.regime, os.path.relpath(t.run_dir, out_dir)] for t in trials],
              ["radius_m", "speed_m_s", "q_over_ba99", "Q_J_per_kg", "M_LR_over_M_tot", "regime", "run_dir"])
    io.write_json(os.path.join(out_dir, "qstar.json"), results)


def plot(out_dir: str, material: str, results: list[dict]) -> None:
    """Measured Q*_D [J/kg] against R [m] over BA99's curve per speed, with a factor-1.5 band."""
    from jaxsph.plotting import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    rho = _materials.material(material).rho0
    rr = np.logspace(-2.5, 4.5, 200)
    for v in sorted({r["speed_m_s"] for r in results}):
        law = energetics.qstar_law(material, v)
        line, = ax.loglog(rr, [float(law(r, rho)) for r in rr], "-", label=f"BA99 {material}, {v / 1e3:g} km/s")
        pts = [r for r in results if r["speed_m_s"] == v]
        ax.loglog([p["radius_m"] for p in pts], [p["QstarD_J_per_kg"] for p in pts], "o", color=line.get_color(),
                  label=f"jaxsph, {v / 1e3:g} km/s (target particles beside each point)")
        for p in pts:
            ax.annotate(str(p["particles"]), (p["radius_m"], p["QstarD_J_per_kg"]), fontsize=6,
                        xytext=(3, 2), textcoords="offset points", color=line.get_color())
        ax.fill_between(rr, [float(law(r, rho)) / 1.5 for r in rr], [float(law(r, rho)) * 1.5 for r in rr],
                        color=line.get_color(), alpha=0.12, lw=0)
    ax.set(xlabel="target radius R [m]", ylabel="Q*_D [J/kg]",
           title="catastrophic-disruption threshold (band: factor 1.5)")
    ax.legend(fontsize=8)
    save_figure(fig, os.path.join(out_dir, "qstar.png"))
