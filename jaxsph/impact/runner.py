"""The impact run: a validated config -> scene -> model -> snapshots, diagnostics, log.

Output directory layout (all written by this module)::

    DIR/config.toml          the run's config text, exactly as given (the resume check)
    DIR/run.json             energetics (Q, Q*_D, Q/Q*_D, ...), particle counts, spacing, version
    DIR/NAME.NNNN.h5         snapshots (jaxsph.io schema) at t = 0 and every output time,
                             written atomically; attrs carry time, step, config, version and
                             the cell-list capacities (so a resumed run compiles the same program)
    DIR/NAME.xdmf            XDMF over the snapshots for ParaView/VisIt (jaxsph.formats.xdmf),
                             rewritten after each; NAME-xdmf.h5 holds its polyvertex connectivity
    DIR/diagnostics.csv      one row per output: conservation and damage diagnostics
    DIR/run.log              progress lines and messages

Runs are segmented at output times: each segment starts from the state that
is also written to the snapshot (neighbour list rebuilt, the stepper's
carried derivative re-evaluated), so ``--resume`` from a snapshot repeats the
uninterrupted run exactly.

End of the phase.  ``end_time = "auto"`` stops at the first output at which
(i) at least ``settle.min_crossings`` sound-crossing times 2R/c_L of the
target have passed and (ii) over the last ``settle.window_crossings``
crossing times neither the mass-weighted mean damage nor the fully damaged
(D >= 0.999) mass fraction changed by more than ``settle.tolerance`` and the
kinetic energy by more than ``settle.flow_tolerance`` (relative) -- Durda et
al.'s handoff once "ejecta flow fields [are] established with no further
fragmentation/damage" made operational -- and at the latest at ``t_max``
(default 3600 s x R/50 km, OpenSPH's SPH phase).

Settling.  With ``[run.stabilisation] crossings > 0`` a fresh run first settles
the target alone, at rest in its own frame, under velocity damping
(``hydrostatic.stabilise``; combine with ``hydrostatic = true`` on the body for
a self-gravitating target); the settled target is snapshot 0, t = 0 is the
start of the impact, and run.json records the settling cost and the residual
speeds.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time

import jax
import numpy as np

from jaxsph import __version__, io
from jaxsph.formats import xdmf
from jaxsph.logs import Progress, log_to, logger as log
from jaxsph.impact import config as _config
from jaxsph.impact.config import Config
from jaxsph.impact.model import Plan, model_of, plan, scene_of, stabilised_target, stepper_of
from jaxsph import gravity as _gravity
from jaxsph.sph import neighbors
from jaxsph.sph.simulate import simulate
from jaxsph.state import ParticleState

DIAGNOSTICS = ("time", "step", "dt", "wall_s", "mass", "px", "py", "pz", "Lx", "Ly", "Lz", "E_kin", "E_int",
               "E_grav", "E_tot", "mean_damage", "damaged_fraction", "rho_min", "rho_max", "h_max", "rebuilds")
FULLY_DAMAGED = 0.999


class RunError(RuntimeError):
    """A run that cannot start (bad output directory, resume mismatch); nothing was written."""


# -- diagnostics ---------------------------------------------------------------------------------

def diagnostics(state, model, t: float, step: int, dt: float, wall: float, rebuilds: int) -> dict:
    act = np.asarray(state.active)
    m = np.asarray(state.m, np.float64)[act]
    x = np.asarray(state.x, np.float64)[act]
    v = np.asarray(state.v, np.float64)[act]
    u = np.asarray(state.u, np.float64)[act]
    rho = np.asarray(state.rho, np.float64)[act]
    p = (m[:, None] * v).sum(0)
    L = (m[:, None] * np.cross(x, v)).sum(0)
    ek = float(0.5 * np.sum(m * np.sum(v * v, axis=1)))
    ei = float(np.sum(m * u))
    eg = float("nan")
    if model.gravity is not None:
        eg = float(_gravity.potential_energy(model.gravity, state.x, state.m, state.h, state.active))
    D = io.damage_of(state.damage)[act] if state.damage is not None else np.zeros_like(m)
    return {"time": t, "step": step, "dt": dt, "wall_s": wall, "mass": float(m.sum()), "px": p[0], "py": p[1],
            "pz": p[2], "Lx": L[0], "Ly": L[1], "Lz": L[2], "E_kin": ek, "E_int": ei, "E_grav": eg,
            "E_tot": ek + ei + (0.0 if math.isnan(eg) else eg), "mean_damage": float(np.sum(m * D) / m.sum()),
            "damaged_fraction": float(np.sum(m[D >= FULLY_DAMAGED]) / m.sum()), "rho_min": float(rho.min()),
            "rho_max": float(rho.max()), "h_max": float(np.asarray(state.h)[act].max()), "rebuilds": rebuilds}


def settled(history: list[dict], t: float, p: Plan) -> bool:
    s = p.cfg.run.settle
    if t < s.min_crossings * p.crossing:
        return False
    window = s.window_crossings * p.crossing
    earlier = [r for r in history if r["time"] <= t - window * (1 - 1e-9)]
    if not earlier:
        return False
    a, b = earlier[-1], history[-1]
    return (abs(b["mean_damage"] - a["mean_damage"]) <= s.tolerance
            and abs(b["damaged_fraction"] - a["damaged_fraction"]) <= s.tolerance
            and abs(b["E_kin"] - a["E_kin"]) <= s.flow_tolerance * max(abs(b["E_kin"]), 1e-300))


# -- the output directory ---------------------------------------------------------------------------

def _body_velocities(state, body, bodies) -> dict:
    """Mass-weighted mean velocity [m/s] of each body's particles, by body name."""
    m = np.asarray(state.m, np.float64)
    v = np.asarray(state.v, np.float64)
    return {b.name: ((m[body == i, None] * v[body == i]).sum(0) / m[body == i].sum()).tolist()
            for i, b in enumerate(bodies)}


def _check_out_dir(out_dir: str, resume: bool) -> None:
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise RunError(f"--out {out_dir!r} exists and is not a directory")
    if resume:
        if not os.path.isdir(out_dir):
            raise RunError(f"--resume {out_dir!r}: no such directory")
        if not os.path.exists(os.path.join(out_dir, "config.toml")):
            raise RunError(f"--resume {out_dir!r}: no config.toml there (not a jaxsph run directory)")
        if not io.snapshots(out_dir):
            raise RunError(f"--resume {out_dir!r}: no snapshot to continue from")
    else:
        if os.path.isdir(out_dir) and (io.snapshots(out_dir) or os.path.exists(os.path.join(out_dir, "config.toml"))):
            raise RunError(f"--out {out_dir!r} already holds a run; continue it with --resume {out_dir} "
                           f"or choose another directory (nothing was overwritten)")
    parent = out_dir if os.path.isdir(out_dir) else os.path.dirname(os.path.abspath(out_dir))
    while not os.path.isdir(parent):
        parent = os.path.dirname(parent)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise RunError(f"output directory {out_dir!r} is not writable")


def _spec_attr(spec) -> str:
    return json.dumps(dataclasses.asdict(spec))


def _spec_from_attr(s: str):
    d = json.loads(s)
    d["grid"] = tuple(d["grid"])
    return neighbors.CellListSpec(**d)


# -- the run -----------------------------------------------------------------------------------------

@dataclasses.dataclass
class _Start:
    """Where a run starts: the state and everything carried from before (a fresh start or a snapshot)."""

    state: ParticleState
    body: np.ndarray | None  # body index per particle
    t0: float
    step0: int
    index: int  # number of the next snapshot file
    spec: object  # the cell-list capacities (None: allocate)
    history: list  # diagnostics rows so far
    info: dict  # run.json


def _stored_config(cfg: Config | None, out_dir: str) -> tuple[Config, str]:
    """The config of the run in ``out_dir``; a ``cfg`` given beside it must be the same."""
    with open(os.path.join(out_dir, "config.toml"), encoding="utf-8") as f:
        stored_text = f.read()
    stored = _config.loads(stored_text)
    if cfg is not None and cfg != stored:
        diff = [f.name for f in dataclasses.fields(stored) if getattr(cfg, f.name) != getattr(stored, f.name)]
        raise RunError(f"--resume {out_dir!r}: the given config differs from the run's config.toml "
                       f"(sections {diff}); resume without a config or with the same one")
    return stored, stored_text


def _resumed(out_dir: str, name: str, diag_path: str) -> _Start:
    snaps = io.snapshots(out_dir, name)
    if not snaps:
        raise RunError(f"--resume {out_dir!r}: no snapshots {name}.NNNN.h5 to resume from")
    last, (state, attrs), unreadable = io.last_readable(snaps, io.read_snapshot)
    for msg in unreadable:
        log.warning(f"resume: {msg}; resuming from the last readable snapshot, {os.path.basename(last)} "
                    f"(the later outputs are computed again and overwrite it)")
    t0, step0 = float(attrs["time"]), int(attrs["step"])
    spec = _spec_from_attr(attrs["cell_list_spec"]) if "cell_list_spec" in attrs else None
    with open(os.path.join(out_dir, "run.json"), encoding="utf-8") as f:
        info = json.load(f)
    body = np.asarray(io.read_dataset(last, "body")) if "body" in attrs["datasets"] else None
    history = [r for r in io.read_csv(diag_path, ints=("step", "rebuilds")) if r["time"] <= t0 * (1 + 1e-12)]
    log.info(f"resuming {out_dir} from {os.path.basename(last)} at t = {t0:.6g} s, step {step0}")
    return _Start(state, body, t0, step0, int(io.SNAPSHOT_NAME.search(last).group(1)) + 1, spec, history, info)


def _fresh(cfg: Config, text: str, p: Plan, out_dir: str) -> _Start:
    scene = scene_of(cfg, p)
    state, body = scene.state, scene.body
    stabilised = None
    if cfg.run.stabilisation.crossings > 0:
        state, stabilised = stabilised_target(cfg, p, scene, log.info)
    with open(os.path.join(out_dir, "config.toml"), "w", encoding="utf-8") as f:
        f.write(text)
    info = {"version": __version__, "particles": int(state.n),
            "particles_per_body": {b.name: int(np.sum(body == i)) for i, b in enumerate(scene.bodies)},
            "spacing_m": scene.spacing, "crossing_time_s": p.crossing, "t_end_latest_s": p.t_end,
            "end_criterion": "auto (damage settled)" if p.auto else "fixed end_time",
            "energetics": p.energetics,
            "bodies": [dataclasses.asdict(b) for b in scene.bodies],
            # in the centre-of-mass frame of the run; analysis reports speeds in the target's initial frame
            "initial_velocity_m_s": _body_velocities(state, body, scene.bodies),
            "h0_max": float(np.max(np.asarray(state.h))), "stabilisation": stabilised}
    with open(os.path.join(out_dir, "run.json"), "w", encoding="utf-8") as f:
        json.dump(info, f, indent=2)
    log.info(f"jaxsph {__version__}: {state.n} particles ({info['particles_per_body']}), "
             f"{cfg.run.precision}, end {'auto, at most ' if p.auto else ''}{p.t_end:.4g} s")
    if p.energetics:
        e = p.energetics
        law = (f", Q*_D = {e['QstarD']:.4g} J/kg [{e['QstarD_law']}], Q/Q*_D = {e['Q_over_QstarD']:.4g}"
               if "QstarD" in e else " (no Q*_D law for the target's material)")
        log.info(f"Q = {e['Q']:.4g} J/kg, Q_R = {e['Q_R']:.4g} J/kg{law}")
    return _Start(state, body, 0.0, 0, 0, None, [], info)


def expected_end(p: Plan) -> float | None:
    """Where an ``end_time = "auto"`` run is expected to stop: its earliest settled end, ``min_crossings``
    crossing times (None for a fixed end)."""
    if not p.auto:
        return None
    return min(p.cfg.run.settle.min_crossings * p.crossing, p.t_end)


def run(cfg: Config | None, text: str, out_dir: str, *, resume: bool = False, progress: bool = True) -> dict:
    """Run the fragmentation phase of ``cfg`` into ``out_dir`` (or continue it: ``resume``, ``cfg`` None or the
    run's own config); returns the final state, the diagnostics history and the stop reason."""
    _check_out_dir(out_dir, resume)
    if resume:
        cfg, text = _stored_config(cfg, out_dir)
    jax.config.update("jax_enable_x64", cfg.run.precision == "float64")
    p = plan(cfg, text)
    name = cfg.run.name
    os.makedirs(out_dir, exist_ok=True)
    diag_path = os.path.join(out_dir, "diagnostics.csv")
    with log_to(os.path.join(out_dir, "run.log"), echo=progress):
        start = _resumed(out_dir, name, diag_path) if resume else _fresh(cfg, text, p, out_dir)
        return _segments(cfg, text, p, out_dir, name, diag_path, start, resume=resume, progress=progress)


def _segments(cfg, text, p: Plan, out_dir, name, diag_path, start: _Start, *, resume, progress) -> dict:
    """The run from ``start`` to its end, one compiled segment per output time."""
    # the fields as they are (dataclasses.astuple would deep-copy the state and the history)
    state, body, t0, step0, index, spec, history, info = (getattr(start, f.name) for f in dataclasses.fields(start))
    model = model_of(cfg, p.materials, info["h0_max"])
    stepper = stepper_of(cfg)
    prog = Progress(t0, p.t_end, enabled=progress, expected_end=expected_end(p))
    wall0 = time.perf_counter()
    rebuilds = int(history[-1]["rebuilds"]) if history else 0
    step = step0
    reallocs = 0
    holder = {}

    def keep(t, s, st, nl):
        holder["nlist"] = nl

    def write(state, t, step, dt, nlist):
        nonlocal index
        extra = dict(model.snapshot_fields(state, nlist))
        extra["number_of_interactions"] = np.asarray(nlist.count, np.int32)
        if body is not None:
            extra["body"] = np.asarray(body, np.int32)
        path = os.path.join(out_dir, f"{name}.{index:04d}.h5")
        io.write_snapshot(path, state, t, step, config=text, extra=extra,
                          attrs={"cell_list_spec": _spec_attr(spec), "dt": dt})
        xdmf.write_run(out_dir, name)
        index += 1
        return path

    try:
        if not resume:
            spec, nl0 = neighbors.allocate(model.space, state.x, state.h, state.active,
                                           skin_fraction=cfg.run.skin, batch_size=model.batch_size)
            write(state, 0.0, 0, 0.0, nl0)
            history.append(diagnostics(state, model, 0.0, 0, 0.0, 0.0, 0))
            io.write_csv(diag_path, history, DIAGNOSTICS)
        t = t0
        stop_reason = "end_time"
        remaining = [o for o in p.output_times if o > t0 * (1 + 1e-12) + 1e-300]
        if resume and p.auto and settled(history, t0, p):
            remaining, stop_reason = [], "already complete (damage had settled)"
        for t_out in remaining:
            prog.step_offset = step
            state, sinfo = simulate(model, stepper, state, t_out, t0=t, on_output=keep, progress=prog, spec=spec,
                                    steps_per_report=cfg.run.steps_per_report, skin=cfg.run.skin)
            spec = sinfo["spec"]
            step += sinfo["steps"]
            rebuilds += sinfo["rebuilds"]
            reallocs += sinfo["reallocations"]
            t = t_out
            dt = (t_out - history[-1]["time"]) / max(1, sinfo["steps"])
            row = diagnostics(state, model, t, step, dt, time.perf_counter() - wall0, rebuilds)
            history.append(row)
            path = write(state, t, step, dt, holder["nlist"])
            io.write_csv(diag_path, history, DIAGNOSTICS)
            e0 = history[0]["E_tot"]
            log.info(f"output t = {t:.4g} s, step {step} ({sinfo['reallocations']} re-allocations): "
                     f"{os.path.basename(path)}; mean D = {row['mean_damage']:.4f}, fully damaged "
                     f"{100 * row['damaged_fraction']:.1f} % of mass, E/E0 - 1 = {row['E_tot'] / e0 - 1:.2e}")
            if p.auto and settled(history, t, p):
                stop_reason = (f"damage and flow settled (damage change <= {cfg.run.settle.tolerance:g}, "
                               f"kinetic energy <= {cfg.run.settle.flow_tolerance:g} over "
                               f"{cfg.run.settle.window_crossings:g} crossing times)")
                break
        else:
            if p.auto:
                stop_reason = "t_max reached before damage settled"
    finally:
        prog.close()
    log.info(f"done: t = {t:.4g} s, {step} steps, {rebuilds} list rebuilds, {reallocs} re-allocations, "
             f"{time.perf_counter() - wall0:.1f} s wall; stop: {stop_reason}")
    return {"t": t, "steps": step, "stop": stop_reason, "out": out_dir, "state": state, "history": history,
            "snapshots": io.snapshots(out_dir, name), "info": info}
