"""Ensembles of whole impacts: angle x speed x flaw-realisation sweeps through the same chain as
``jaxsph impact`` (fragmentation to its auto end, handoff, N-body reaccumulation, analysis), one member
after another, resumable member by member.  ``jaxsph ensemble`` runs it.

Sweep directory::

    DIR/config.toml          the base config, exactly as given
    DIR/sweep.json           the sweep: phase, angles, speeds, seeds, SFD diameters, members (the resume check)
    DIR/members/NNN/         member NNN's run directory (``jaxsph impact``'s layout, or ``jaxsph run``'s with
                             phase "sph"), its own config.toml (the base with [impact] speed, angle,
                             [run] seed and, where the sweep sets it, the projectile's radius), snapshots,
                             outcome.json / summary.json and run.log
    DIR/members/NNN/member.json   the member's row, written last: a member is finished when it exists
    DIR/ensemble.csv         one row per finished member (:data:`COLUMNS` and N(>D) at the chosen D)
    DIR/ensemble.json        the spread over flaw seeds at each (angle, speed, projectile radius), the columns'
                             meaning
    DIR/ensemble.png         M_LR/M_tot and M_LF/M_tot against angle, seed-to-seed spread, Durda et al.
                             (2007)'s runs where the target is within a factor 3 of their D = 100 km
    DIR/sfds.png             every member's cumulative SFD over D / D_target
    DIR/ensemble.log         progress lines (each member's run.log gets its own)

Members are ordered seed slowest, then speed, angle fastest, so the first members already span the
angles.  Member k uses flaw and lattice seed ``run.seed + s`` for its seed index s.  :func:`start` runs
any list of members instead of the grid; a member may then also set the projectile's radius
(``jaxsph qstar`` sizes its trial projectiles so), which keeps the projectile's ``particles`` as given
(the same shapes, so the members share their compiled programs) or, with ``spacing`` or neither, its
lattice spacing.

One after the other, or in lockstep batches (``batch``, ``--batch``).  On a CPU (the default there,
``batch = "auto"``) the members run one after the other in one process: they share the compiled
programs (same shapes and capacities compile once), each stops at its own auto end, and a vmapped
batch gains nothing (BENCHMARKS.md, "Lockstep").  On an accelerator ``auto`` puts all of a process's
members in one batch: their fragmentation phases step together through ``runner.run_lockstep``
(``engine.Lockstep``: one list-rebuild decision per step for the batch, members of unequal length
masked and, as they end, left out of the re-stacked batch), the member axis sharded over the
process's devices; then each member's handoff, N-body phase and analysis run one after the other.
A member of a batch leaves the directory it would leave alone, with the capacities covering the
batch's; its states equal its own run's to round-off (tests/test_sweep.py) unless the shared
capacities grow mid-segment (``runner.run_lockstep``), and a member's ``wall_s`` is an equal share of
the batch's wall time up to its end plus its own later phases.  Several processes
(``jax.distributed``, one per host or GPU) split the members by ``jax.process_index()`` (member k
runs on process k mod P) and meet at a barrier before process 0 writes the tables; the directory
must be on a file system every process sees.

Resume (``--resume DIR``): the sweep's config.toml and sweep.json are the definition; members with
member.json are left untouched, a member with snapshots continues its own fragmentation phase
(``runner.run`` resume) and reruns its handoff and N-body phase, a member without one starts again.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
import tomllib
from typing import Sequence

import jax
import numpy as np

from jaxsph import __version__, io
from jaxsph.impact import config as _config
from jaxsph.impact import model as _model
from jaxsph.impact import pipeline, runner
from jaxsph.logs import log_to, logger
from jaxsph.schema import AUTO

PHASES = ("all", "sph")
COLUMNS = ("member", "angle_deg", "speed_m_s", "seed", "projectile_radius_m", "M_LR_over_M_tot", "M_LF_over_M_tot", "bodies",
           "sfd_slope", "median_ejecta_speed_m_s", "Q_over_QstarD", "t_end_s", "wall_s")
COLUMN_DOC = {
    "member": "member index (its directory members/NNN)",
    "angle_deg": "impact angle from the surface normal [deg]",
    "speed_m_s": "impact speed [m/s]",
    "seed": "jax.random seed of the lattice jitter and the Weibull flaws",
    "projectile_radius_m": "the projectile's radius [m] (the config's unless the sweep sets it; NaN for an "
                           "ellipsoid or a source body)",
    "M_LR_over_M_tot": "largest remnant / colliding mass (phase all: after reaccumulation, vapour left out at the "
                       "handoff counted in M_tot; phase sph: largest friends-of-friends body at the end of the "
                       "fragmentation phase)",
    "M_LF_over_M_tot": "second-largest body / colliding mass",
    "bodies": "number of final bodies (phase sph: friends-of-friends fragments)",
    "sfd_slope": "d ln N(>D) / d ln D, least squares over the bodies other than the largest remnant with at "
                 f"least {10} times the smallest body's mass (a resolved fragment); NaN with fewer than 3",
    "median_ejecta_speed_m_s": "mass-weighted median speed relative to the largest remnant of every other body",
    "Q_over_QstarD": "specific impact energy over Benz & Asphaug (1999)'s Q*_D of the target",
    "t_end_s": "model time of the outcome [s] (phase all: end of the N-body phase; sph: the auto end)",
    "wall_s": "wall time of the member [s] (of its last attempt, when resumed)",
}
RESOLVED = 10.0  # a body of >= RESOLVED x the smallest body's mass counts in the SFD slope
DURDA_SCALE = 3.0  # Durda et al.'s D = 100 km runs are drawn where D_target is within this factor of 100 km


class SweepError(ValueError):
    """A sweep that cannot start or resume, or members that failed; the message names the member and key."""


@dataclasses.dataclass(frozen=True)
class Member:
    """One impact of the sweep."""

    index: int
    angle: float  # deg from the surface normal
    speed: float  # m/s
    seed: int  # jax.random seed
    projectile_radius: float | None = None  # m; None: the config's

    @property
    def name(self) -> str:
        return f"{self.index:03d}"

    def describe(self) -> str:
        size = "" if self.projectile_radius is None else f", projectile radius {self.projectile_radius:.6g} m"
        return f"member {self.name} (angle {self.angle:g} deg, speed {self.speed:g} m/s, seed {self.seed}{size})"


def grid(angles: Sequence[float], speeds: Sequence[float], seeds: Sequence[int]) -> list[Member]:
    """Every angle x speed x seed, angle fastest and seed slowest; bad values are errors naming them."""
    a = np.asarray(angles, np.float64)
    s = np.asarray(speeds, np.float64)
    if a.ndim != 1 or a.size == 0:
        raise SweepError("--angles: give at least one angle")
    if s.ndim != 1 or s.size == 0:
        raise SweepError("--speeds: give at least one speed")
    if not len(seeds):
        raise SweepError("--seeds = 0: give at least one flaw seed")
    bad = a[(a < 0) | (a >= 90) | ~np.isfinite(a)]
    if bad.size:
        raise SweepError(f"--angles {bad.tolist()}: must lie in [0, 90) degrees from the surface normal")
    bad = s[(s <= 0) | ~np.isfinite(s)]
    if bad.size:
        raise SweepError(f"--speeds {bad.tolist()}: must be > 0 (m/s)")
    for name, v in (("--angles", a), ("--speeds", s), ("seeds", np.asarray(seeds))):
        if len(set(v.tolist())) != len(v):
            raise SweepError(f"{name} {v.tolist()}: a value is repeated")
    out = []
    for seed in seeds:
        for speed in s:
            for angle in a:
                out.append(Member(len(out), float(angle), float(speed), int(seed)))
    return out


def member_text(base_text: str, m: Member) -> str:
    """The member's config: the base config with ``[impact] angle, speed``, ``[run] seed`` and, where the
    member sets it, the projectile body's ``radius`` set."""
    raw = tomllib.loads(base_text)
    if not raw.get("impact"):
        raise SweepError("the config has no [impact] table: an ensemble sweeps an impact's angle and speed")
    _update(raw, {"impact": {"angle": m.angle, "speed": m.speed}, "run": {"seed": m.seed}})
    if m.projectile_radius is not None:
        projectile_body(raw)["radius"] = float(m.projectile_radius)
    return _config.to_text(raw, f"ensemble {m.describe()}")


def projectile_body(raw: dict) -> dict:
    """The projectile's ``[[bodies]]`` entry of the raw config (named by ``[impact] projectile``)."""
    name = raw.get("impact", {}).get("projectile", "projectile")
    for body in raw.get("bodies", []):
        if body.get("name") == name:
            return body
    raise SweepError(f"impact.projectile = {name!r}: no [[bodies]] entry has that name")


def _update(raw: dict, tables: dict) -> None:
    for table, keys in tables.items():
        raw[table] = dict(raw.get(table, {}), **keys)


def _set_keys(text: str, tables: dict, title: str = "") -> str:
    """The config ``text`` with the keys of ``tables`` ({table: {key: value}}) set, as commented TOML."""
    raw = tomllib.loads(text)
    _update(raw, tables)
    return _config.to_text(raw, title)


# -- the member's outcome ----------------------------------------------------------------------------

def _bodies_table(path: str) -> dict:
    rows = io.read_csv(path)
    if not rows:
        raise SweepError(f"{path}: no bodies")
    return {k: np.asarray([r[k] for r in rows]) for k in ("mass_kg", "diameter_m", "speed_rel_lr_m_s")}


def sfd_slope(mass: np.ndarray, diameter: np.ndarray) -> float:
    """d ln N(>D) / d ln D over the resolved bodies other than the largest (see COLUMN_DOC)."""
    order = np.argsort(-mass, kind="stable")
    m, d = mass[order], diameter[order]
    keep = np.arange(len(m)) >= 1
    keep &= m >= RESOLVED * m.min()
    dd = d[keep]
    if len(dd) < 3 or np.ptp(np.log(dd)) == 0:
        return float("nan")
    n = np.arange(2, len(m) + 1)[keep[1:]]  # N(>=D) counts the largest remnant too
    return float(np.polyfit(np.log(dd), np.log(n), 1)[0])


def weighted_median(v: np.ndarray, w: np.ndarray) -> float:
    if not len(v) or not np.sum(w) > 0:
        return float("nan")
    o = np.argsort(v)
    c = np.cumsum(w[o])
    return float(v[o][np.searchsorted(c, 0.5 * c[-1])])


def member_row(m: Member, mdir: str, phase: str, diameters: Sequence[float], wall: float,
               projectile_radius: float = float("nan")) -> dict:
    """The member's row of ensemble.csv from its run directory (outcome.json or summary.json)."""
    if phase == "all":
        with open(os.path.join(mdir, "outcome.json"), encoding="utf-8") as f:
            out = json.load(f)
        table = _bodies_table(os.path.join(mdir, "bodies.csv"))
        lr, lf, t_end = out["M_LR_over_M_tot"], out["M_LF_over_M_tot"], out["time_s"]
        q = out.get("Q_over_QstarD", float("nan"))
    else:
        with open(os.path.join(mdir, "summary.json"), encoding="utf-8") as f:
            out = json.load(f)
        table = _bodies_table(os.path.join(mdir, "fragments.csv"))
        lr, lf, t_end = out["largest_remnant_fof_fraction"], out["largest_fragment_fof_fraction"], out["time"]
        q = out.get("Q_over_QstarD", float("nan"))
    mass, diam, speed = table["mass_kg"], table["diameter_m"], table["speed_rel_lr_m_s"]
    first = int(np.argmax(mass))
    others = np.arange(len(mass)) != first
    row = {"member": m.index, "angle_deg": m.angle, "speed_m_s": m.speed, "seed": m.seed,
           "projectile_radius_m": float(projectile_radius),
           "M_LR_over_M_tot": float(lr), "M_LF_over_M_tot": float(lf), "bodies": int(len(mass)),
           "sfd_slope": sfd_slope(mass, diam),
           "median_ejecta_speed_m_s": weighted_median(speed[others], mass[others]),
           "Q_over_QstarD": float(q), "t_end_s": float(t_end), "wall_s": float(wall)}
    for D in diameters:
        row[n_above_column(D)] = int(np.sum(diam >= D))
    return row


def n_above_column(D: float) -> str:
    """The N(>D) column's name for D [m], in plain digits: N_above_10000_m, N_above_37.5_m."""
    return f"N_above_{np.format_float_positional(float(D), precision=6, trim='-')}_m"


# -- the sweep ---------------------------------------------------------------------------------------

def digest(text: str) -> str:
    """The SHA-256 of a config text, as sweep.json records it (``config_sha256``)."""
    return hashlib.sha256(text.encode()).hexdigest()


def sfd_diameters(cfg, text: str, diameters) -> list[float]:
    """The D [m] of the N(>D) columns: given, or 5 %, 10 % and 20 % of the target's diameter."""
    if diameters is None or diameters == AUTO:
        D = 2.0 * pipeline.target_radius(_model.plan(cfg, text))
        return [0.05 * D, 0.1 * D, 0.2 * D]
    d = [float(v) for v in diameters]
    bad = [v for v in d if not (np.isfinite(v) and v > 0)]
    if bad or not d:
        raise SweepError(f"--sfd-diameters {d}: give diameters > 0 (m)")
    return d


def sweep(text: str, out_dir: str, *, angles, speeds=None, seeds: int = 1, phase: str = "all",
          diameters=None, nbody_end_time: float | None = None, progress: bool = True, batch=None) -> dict:
    """Start a sweep of the config ``text`` over every angle x speed x seed into the new directory
    ``out_dir``; see the module docstring.  ``seeds``: the number of flaw realisations (seeds run.seed,
    run.seed + 1, ...)."""
    if phase not in PHASES:
        raise SweepError(f"--phase = {phase!r}: choose one of {list(PHASES)}")
    if not isinstance(seeds, int) or seeds < 1:
        raise SweepError(f"--seeds = {seeds!r}: give the number of flaw realisations, an integer >= 1")
    if nbody_end_time is not None:
        if phase != "all":
            raise SweepError("--nbody-end-time applies to --phase all (the N-body phase)")
        if not nbody_end_time > 0:
            raise SweepError(f"--nbody-end-time = {nbody_end_time!r}: must be > 0 (s)")
        text = _set_keys(text, {"reaccumulation": {"end_time": float(nbody_end_time)}})
    cfg = _config.loads(text)
    if cfg.impact is None:
        raise SweepError("the config has no [impact] table: an ensemble sweeps an impact's angle and speed")
    speeds = [cfg.impact.speed] if speeds is None else speeds
    members = grid(angles, speeds, [cfg.run.seed + k for k in range(seeds)])
    return start(text, out_dir, members, phase=phase, diameters=diameters, progress=progress, batch=batch)


def start(text: str, out_dir: str, members: Sequence[Member], *, phase: str = "all", diameters=None,
          progress: bool = True, batch=None) -> dict:
    """Run the given ``members`` (indices 0, 1, ... in order) of the config ``text`` as a sweep in the new
    directory ``out_dir``: what :func:`sweep` does for its grid, for any list (``jaxsph qstar``'s trials)."""
    if phase not in PHASES:
        raise SweepError(f"--phase = {phase!r}: choose one of {list(PHASES)}")
    members = list(members)
    _check_members(members)
    batch_size(batch, len(members))  # a bad --batch is refused before anything is written
    cfg = _config.loads(text)
    if cfg.impact is None:
        raise SweepError("the config has no [impact] table: an ensemble sweeps an impact's angle and speed")
    if any(m.projectile_radius is not None for m in members):
        body = projectile_body(tomllib.loads(text))
        if body.get("radius") is None:
            raise SweepError(f"bodies: the projectile {body.get('name')!r} has no radius (an ellipsoid or a source "
                             "body): a member cannot set its radius")
    spec = {"version": __version__, "phase": phase,
            "angles_deg": _unique(m.angle for m in members), "speeds_m_s": _unique(m.speed for m in members),
            "seeds": _unique(m.seed for m in members),
            "sfd_diameters_m": sfd_diameters(cfg, text, diameters), "config_sha256": digest(text),
            "members": [dataclasses.asdict(m) for m in members]}
    if os.path.exists(out_dir) and (not os.path.isdir(out_dir) or os.listdir(out_dir)):
        raise SweepError(f"--out {out_dir!r} already exists and is not an empty directory; continue a sweep "
                         f"with --resume {out_dir} or choose another directory (nothing was overwritten)")
    barrier("jaxsph ensemble: checked")  # every process has looked before process 0 writes
    if jax.process_index() == 0:
        os.makedirs(out_dir, exist_ok=True)
        io.write_text(os.path.join(out_dir, "config.toml"), text)
        io.write_json(os.path.join(out_dir, "sweep.json"), spec)
    barrier("jaxsph ensemble: directory")
    return _run(text, spec, out_dir, progress, batch)


def _unique(values) -> list:
    return list(dict.fromkeys(values))  # in order of first appearance: the grid's order of the given values


def _check_members(members: list[Member]) -> None:
    if not members:
        raise SweepError("a sweep needs at least one member")
    for k, m in enumerate(members):
        if m.index != k:
            raise SweepError(f"{m.describe()}: members must be numbered 0, 1, ... in order (expected {k})")
        if not (0 <= m.angle < 90):
            raise SweepError(f"{m.describe()}: angle {m.angle!r} must lie in [0, 90) degrees from the normal")
        if not (m.speed > 0 and np.isfinite(m.speed)):
            raise SweepError(f"{m.describe()}: speed {m.speed!r} must be > 0 (m/s)")
        r = m.projectile_radius
        if r is not None and not (r > 0 and np.isfinite(r)):
            raise SweepError(f"{m.describe()}: projectile radius {r!r} must be > 0 (m)")
    same = {(m.angle, m.speed, m.seed, m.projectile_radius) for m in members}
    if len(same) != len(members):
        raise SweepError("two members have the same angle, speed, seed and projectile radius")


def resume(out_dir: str, *, progress: bool = True, batch=None) -> dict:
    """Continue the sweep in ``out_dir``: only the members without member.json run (module docstring)."""
    paths = [os.path.join(out_dir, f) for f in ("config.toml", "sweep.json")]
    missing = [p for p in paths if not os.path.exists(p)]
    if missing:
        raise SweepError(f"--resume {out_dir!r}: {', '.join(os.path.basename(p) for p in missing)} missing "
                         f"(not a jaxsph ensemble directory)")
    with open(paths[0], encoding="utf-8") as f:
        text = f.read()
    with open(paths[1], encoding="utf-8") as f:
        spec = json.load(f)
    if spec.get("config_sha256") != digest(text):
        raise SweepError(f"--resume {out_dir!r}: config.toml was changed after the sweep started (its sha256 "
                         f"differs from sweep.json's config_sha256); a changed config is a new sweep")
    batch_size(batch, 1)
    return _run(text, spec, out_dir, progress, batch)


def barrier(name: str) -> None:
    """Wait for every process of a ``jax.distributed`` run (nothing with one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def batch_size(batch, members: int) -> int:
    """Members per lockstep batch: ``batch`` members (an int >= 1), or for ``"auto"``/None one (one after the
    other) on a CPU and every member on an accelerator (module docstring)."""
    if batch is None or batch == AUTO:
        return 1 if jax.default_backend() == "cpu" else max(1, members)
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise SweepError(f"--batch = {batch!r}: give the members per lockstep batch, an integer >= 1, or auto")
    return min(batch, max(1, members))


def _run(text: str, spec: dict, out_dir: str, progress: bool, batch=None) -> dict:
    members = [Member(**m) for m in spec["members"]]
    phase, diameters = spec["phase"], spec["sfd_diameters_m"]
    mine = [m for m in members if m.index % jax.process_count() == jax.process_index()]
    log_name = "ensemble.log" if jax.process_count() == 1 else f"ensemble.{jax.process_index()}.log"
    wall0 = time.perf_counter()
    failed = []
    with log_to(os.path.join(out_dir, log_name), echo=progress):
        say = logger.info
        todo = [m for m in mine if not os.path.exists(_member_file(out_dir, m))]
        say(f"jaxsph {__version__} ensemble: {len(members)} members (phase {phase}), "
            f"{len(mine) - len(todo)} finished, {len(todo)} to run"
            + (f" on process {jax.process_index()} of {jax.process_count()}" if jax.process_count() > 1 else ""))
        size = batch_size(batch, len(todo))
        for a in range(0, len(todo), size):
            chunk = todo[a:a + size]
            if len(chunk) > 1:
                say(f"members {', '.join(m.name for m in chunk)}: fragmentation phases in one lockstep batch")
            outcomes = _run_members(text, chunk, out_dir, phase, diameters, progress)
            for j, (m, row) in enumerate(zip(chunk, outcomes)):
                k = a + j
                if isinstance(row, Exception):  # a member's failure must not take the finished members with it
                    msg = f"{m.describe()} in {member_dir(out_dir, m)}: {type(row).__name__}: {row}"
                    say(f"[{k + 1}/{len(todo)}] FAILED: {msg}")
                    failed.append(msg)
                    continue
                say(f"[{k + 1}/{len(todo)}] {m.describe()}: M_LR/M_tot = {row['M_LR_over_M_tot']:.4f}, "
                    f"M_LF/M_tot = {row['M_LF_over_M_tot']:.4f}, {row['bodies']} bodies, {row['wall_s']:.1f} s; "
                    f"process memory {_resident_mib():.0f} MiB (peak {_peak_mib():.0f} MiB)")
        barrier("jaxsph ensemble: members")
        rows = [r for r in (_read_member(out_dir, m) for m in members) if r is not None]
        if jax.process_index() == 0 and rows:
            write_tables(out_dir, spec, rows)
            say(f"ensemble: {len(rows)} of {len(members)} members finished; {out_dir}/ensemble.csv, "
                f"ensemble.json, ensemble.png, sfds.png ({time.perf_counter() - wall0:.1f} s)")
    if failed:
        raise SweepError(f"{len(failed)} member(s) failed (the finished ones are kept; fix the config and "
                         f"resume with --resume {out_dir}):\n  " + "\n  ".join(failed))
    return {"rows": rows, "wall_s": time.perf_counter() - wall0, "out": out_dir}


def _release_if_crowded(say) -> None:
    """Drop JAX's compiled programs between members once the process holds more than half of Linux's
    memory-mapping limit (vm.max_map_count; XLA:CPU keeps each program in its own mappings, and past
    the limit the next compilation fails inside LLVM) or half of the machine's memory.  The next
    member compiles again (from the persistent compilation cache where it is on)."""
    try:
        with open("/proc/self/maps") as f:
            maps = sum(1 for _ in f)
        with open("/proc/sys/vm/max_map_count") as f:
            limit = int(f.read())
        total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):
        return
    rss = _resident_mib()
    if maps > 0.5 * limit or rss > 0.5 * total:
        import gc

        jax.clear_caches()
        gc.collect()
        say(f"released the compiled programs: {maps} memory mappings of vm.max_map_count = {limit}, "
            f"{rss:.0f} MiB resident of {total:.0f} MiB; now {_resident_mib():.0f} MiB")


def _resident_mib() -> float:
    """The process's resident set size now [MiB] (Linux /proc; NaN elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return float("nan")


def _peak_mib() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


def member_dir(out_dir: str, m: Member) -> str:
    return os.path.join(out_dir, "members", m.name)


def _member_file(out_dir: str, m: Member) -> str:
    return os.path.join(member_dir(out_dir, m), "member.json")


def _read_member(out_dir: str, m: Member) -> dict | None:
    path = _member_file(out_dir, m)
    if not os.path.exists(path):
        return None
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def _prepared(text: str, m: Member, out_dir: str) -> tuple:
    """(directory, config text, config, resume) of a member about to run; a member killed before its
    first snapshot starts again."""
    mdir = member_dir(out_dir, m)
    mtext = member_text(text, m)
    cfg = _config.loads(mtext)
    again = os.path.isdir(mdir) and bool(io.snapshots(mdir))
    if os.path.isdir(mdir) and not again:  # killed before its first snapshot: nothing to continue
        shutil.rmtree(mdir)
    return mdir, mtext, cfg, again


def _run_members(text: str, members: list[Member], out_dir: str, phase: str, diameters, progress: bool) -> list:
    """Run the members (one: on its own; several: their fragmentation phases in one lockstep batch,
    ``runner.run_lockstep``, then each one's handoff, N-body phase and analysis); returns each
    member's row, or the exception that stopped it."""
    ready, rows = [], []
    for m in members:
        try:
            ready.append(_prepared(text, m, out_dir))
        except Exception as exc:
            ready.append(exc)
    fragmentation = [None] * len(members)
    if len(members) > 1:
        jobs = [(k, runner.Job(r[2], r[1], r[0], resume=r[3], label=f"member {m.name}"))
                for k, (m, r) in enumerate(zip(members, ready)) if not isinstance(r, Exception)]
        done = runner.run_lockstep([j for _, j in jobs], progress=progress, sharding=_member_sharding())
        for (k, _), res in zip(jobs, done):
            fragmentation[k] = res
    for m, r, frag in zip(members, ready, fragmentation):
        rows.append(r if isinstance(r, Exception) else frag if isinstance(frag, Exception)
                    else _finish_member(m, r, frag, out_dir, phase, diameters, progress))
        _release_if_crowded(logger.info)  # between members' N-body phases too, not only between batches
    return rows


def _finish_member(m: Member, ready: tuple, frag, out_dir: str, phase: str, diameters, progress: bool):
    """The member's phases after (or, without ``frag``, with) its fragmentation phase, and its row
    (member.json); the exception that stopped it instead of a row."""
    from jaxsph.post import analysis

    mdir, mtext, cfg, again = ready
    wall = time.perf_counter()
    try:
        if phase == "all":
            pipeline.impact(cfg, mtext, mdir, progress=progress, resume=again, fragmentation=frag)
        else:
            if frag is None:
                runner.run(cfg, mtext, mdir, progress=progress, resume=again)
            analysis.analyze_run(mdir, **_model.post_inputs(cfg))
        r_p = projectile_body(tomllib.loads(mtext)).get("radius", float("nan"))
        share = 0.0 if frag is None else frag["wall_s"]  # its share of the batch's fragmentation phases
        row = member_row(m, mdir, phase, diameters, share + time.perf_counter() - wall, r_p)
        io.write_json(_member_file(out_dir, m), row)
        return row
    except Exception as exc:
        return exc


def _member_sharding():
    """The member axis of a lockstep batch over this process's devices (None with one device)."""
    devices = jax.local_devices()
    if len(devices) == 1:
        return None
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    return NamedSharding(Mesh(np.asarray(devices), ("batch",)), PartitionSpec("batch"))


# -- tables and figures ------------------------------------------------------------------------------

def write_tables(out_dir: str, spec: dict, rows: list[dict]) -> None:
    """ensemble.csv, ensemble.json and the figures from the finished members' rows."""
    rows = sorted((_with_radius(out_dir, r) for r in rows), key=lambda r: r["member"])
    diameters = spec["sfd_diameters_m"]
    cols = list(COLUMNS[:-1]) + [n_above_column(D) for D in diameters] + ["wall_s"]
    io.write_csv(os.path.join(out_dir, "ensemble.csv"), rows, cols)
    stats = [c for c in cols if c not in ("member", "angle_deg", "speed_m_s", "seed", "projectile_radius_m",
                                          "wall_s")]
    spread = []
    for speed, r_p in _lines(rows):
        for angle in spec["angles_deg"]:
            sel = [r for r in rows if r["angle_deg"] == angle and _line(r) == (speed, r_p)]
            if not sel:
                continue
            entry = {"angle_deg": angle, "speed_m_s": speed, "projectile_radius_m": r_p,
                     "seeds": [r["seed"] for r in sel]}
            for c in stats:
                v = np.asarray([r[c] for r in sel], np.float64)
                ok = v[np.isfinite(v)]
                entry[c] = ({"mean": float(ok.mean()), "std": float(ok.std(ddof=1)) if len(ok) > 1 else 0.0,
                             "min": float(ok.min()), "max": float(ok.max())} if len(ok) else None)
            spread.append(entry)
    meta = {"version": __version__, "phase": spec["phase"], "members": len(spec["members"]), "finished": len(rows),
            "columns": dict(COLUMN_DOC, **{n_above_column(D): f"number of bodies with diameter >= {D:.4g} m"
                                           for D in diameters}),
            "spread_over_seeds": spread}
    io.write_json(os.path.join(out_dir, "ensemble.json"), meta)
    _plots(out_dir, spec, rows)


def _with_radius(out_dir: str, row: dict) -> dict:
    """The row with its projectile radius: a row written before that was a column (a sweep resumed
    across the change) takes it from its member's config.toml."""
    if "projectile_radius_m" in row:
        return row
    r_p = float("nan")
    try:
        with open(os.path.join(out_dir, "members", f"{int(row['member']):03d}", "config.toml"), "rb") as f:
            r_p = float(projectile_body(tomllib.load(f)).get("radius") or float("nan"))
    except (OSError, SweepError, tomllib.TOMLDecodeError):
        pass
    return {**row, "projectile_radius_m": r_p}


def _line(row: dict) -> tuple:
    """(speed, projectile radius): the members that differ only in angle and seed."""
    r_p = row["projectile_radius_m"]
    return row["speed_m_s"], (float(r_p) if np.isfinite(r_p) else None)


def _lines(rows: list[dict]) -> list[tuple]:
    return _unique(_line(r) for r in sorted(rows, key=lambda r: r["member"]))


def _plots(out_dir: str, spec: dict, rows: list[dict]) -> None:
    from jaxsph.plotting import pyplot, save_figure

    cfg_text = open(os.path.join(out_dir, "config.toml"), encoding="utf-8").read()
    cfg = _config.loads(cfg_text)
    D_target = 2.0 * pipeline.target_radius(_model.plan(cfg, cfg_text))
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    lines = _lines(rows)
    for j, (speed, r_p) in enumerate(lines):
        c = colours[j % len(colours)]
        size = f", projectile {r_p:.3g} m" if r_p is not None and len({r for _, r in lines}) > 1 else ""
        for ax, key in zip(axes, ("M_LR_over_M_tot", "M_LF_over_M_tot")):
            pts = [(r["angle_deg"], r[key]) for r in rows if _line(r) == (speed, r_p)]
            if not pts:
                continue
            a, v = np.asarray(pts).T
            ax.plot(a, v, ".", color=c, alpha=0.5, ms=5)
            ang = sorted(set(a.tolist()))
            mean = [np.mean(v[a == x]) for x in ang]
            lo = [mean[i] - np.min(v[a == x]) for i, x in enumerate(ang)]
            hi = [np.max(v[a == x]) - mean[i] for i, x in enumerate(ang)]
            ax.errorbar(ang, mean, yerr=[lo, hi], fmt="o-", color=c, capsize=3,
                        label=f"jaxsph {speed:g} m/s{size} (mean, min-max over {len(spec['seeds'])} seed(s))")
    near = abs(np.log(D_target / 100e3)) <= np.log(DURDA_SCALE)
    if near and spec["phase"] == "all":
        for j, speed in enumerate(spec["speeds_m_s"]):
            q = [r["Q_over_QstarD"] for r in rows if r["speed_m_s"] == speed and np.isfinite(r["Q_over_QstarD"])]
            if not q:
                continue
            refs = [pipeline.durda_reference(float(np.mean(q)), speed, a) for a in spec["angles_deg"]]
            refs = sorted({r["file"]: r for r in refs if r is not None}.values(), key=lambda r: r["angle_deg"])
            axes[0].plot([r["angle_deg"] for r in refs], [r["M_LR_over_Mpb"] for r in refs], "s--",
                         color=colours[j % len(colours)], mfc="none",
                         label=f"Durda et al. 2007 (D = 100 km; M_LR/M_pb), {refs[0]['v_kms']:g} km/s, "
                               f"Q/Q*_D = {refs[0]['Q_over_QstarD']:.2g}" if refs else None)
    note = "" if near else f" (Durda et al.'s D = 100 km runs not drawn: D_target = {D_target:.3g} m)"
    for ax, label in zip(axes, ("M_LR / M_tot (largest remnant)", "M_LF / M_tot (largest fragment)")):
        ax.set(xlabel="impact angle [deg from normal]", ylabel=label, ylim=(0, 1.05) if "LR" in label else (0, None))
        ax.legend(fontsize=7)
    fig.suptitle(f"{'after reaccumulation' if spec['phase'] == 'all' else 'end of the fragmentation phase'}"
                 f"{note}", fontsize=9)
    save_figure(fig, os.path.join(out_dir, "ensemble.png"))

    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    cmap = plt.get_cmap("viridis")
    for r in rows:
        m = Member(r["member"], r["angle_deg"], r["speed_m_s"], r["seed"])
        table_name = "bodies.csv" if spec["phase"] == "all" else "fragments.csv"
        path = os.path.join(member_dir(out_dir, m), table_name)
        if not os.path.exists(path):
            continue
        d = np.sort(_bodies_table(path)["diameter_m"])[::-1] / D_target
        ax.loglog(d, np.arange(1, len(d) + 1), drawstyle="steps-post", color=cmap(m.angle / 90.0), lw=0.8,
                  alpha=0.8, label=f"{m.angle:g} deg" if m.seed == spec["seeds"][0] and m.speed == spec["speeds_m_s"][0]
                  else None)
    ax.set(xlabel="D / D_target", ylabel="N(>D)", title="cumulative SFDs of every member (colour: angle)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    save_figure(fig, os.path.join(out_dir, "sfds.png"))


__all__ = ["Member", "grid", "member_text", "member_row", "projectile_body", "sfd_slope", "sweep", "start", "batch_size",
           "resume", "member_dir", "barrier", "write_tables", "SweepError", "PHASES", "COLUMNS"]
