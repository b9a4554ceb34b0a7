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

Lockstep.  :func:`run_lockstep` runs the fragmentation phases of several such runs together (the
accelerator path of ``jaxsph ensemble --batch``): each directory ends as :func:`run` would leave it.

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
from jaxsph.sph.simulate import simulate, simulate_lockstep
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
    seg = _Segments(cfg, text, p, out_dir, name, diag_path, start, resume=resume)
    prog = Progress(seg.t, p.t_end, enabled=progress, expected_end=expected_end(p))
    holder = {}
    try:
        for t_out in seg.begin():
            prog.step_offset = seg.step
            state, sinfo = simulate(seg.model, seg.stepper, seg.state, t_out, t0=seg.t,
                                    on_output=lambda t, s, st, nl: holder.update(nlist=nl), progress=prog,
                                    spec=seg.spec, steps_per_report=cfg.run.steps_per_report, skin=cfg.run.skin)
            if seg.record(state, holder["nlist"], t_out, sinfo):
                break
    finally:
        prog.close()
    return seg.finish()


class _Segments:
    """What a run writes over its output segments, apart from stepping them: snapshot 0, then after each
    segment the diagnostics row, the snapshot and the log line, and the auto end's test.  The run of
    one config (:func:`_segments`) and the lockstep batch of several (:func:`run_lockstep`) step the
    segments their own way and keep one of these per run, so that a member of a batch leaves the
    directory a run of its own leaves."""

    def __init__(self, cfg, text, p: Plan, out_dir, name, diag_path, start: _Start, *, resume):
        # the fields as they are (dataclasses.astuple would deep-copy the state and the history)
        (self.state, self.body, self.t, self.step, self.index, self.spec, self.history,
         self.info) = (getattr(start, f.name) for f in dataclasses.fields(start))
        self.cfg, self.text, self.p, self.out_dir, self.name, self.diag_path = cfg, text, p, out_dir, name, diag_path
        self.resume = resume
        self.model = model_of(cfg, p.materials, self.info["h0_max"])
        self.stepper = stepper_of(cfg)
        self.wall0 = time.perf_counter()
        self.rebuilds = int(self.history[-1]["rebuilds"]) if self.history else 0
        self.reallocs = 0
        self.stop_reason = "end_time"
        self.label = ""  # prefixes the log lines of a run in a lockstep batch
        self.remaining: list[float] = []  # output times still to run (run_lockstep's)
        self.open_s = 0.0  # wall time of the start: scene, stabilisation, snapshot 0 (run_lockstep's)

    def _say(self, msg: str) -> None:
        log.info(f"{self.label}: {msg}" if self.label else msg)

    def _write(self, state, t, step, dt, nlist):
        extra = dict(self.model.snapshot_fields(state, nlist))
        extra["number_of_interactions"] = np.asarray(nlist.count, np.int32)
        if self.body is not None:
            extra["body"] = np.asarray(self.body, np.int32)
        path = os.path.join(self.out_dir, f"{self.name}.{self.index:04d}.h5")
        io.write_snapshot(path, state, t, step, config=self.text, extra=extra,
                          attrs={"cell_list_spec": _spec_attr(self.spec), "dt": dt})
        xdmf.write_run(self.out_dir, self.name)
        self.index += 1
        return path

    def begin(self) -> list[float]:
        """Snapshot 0 of a fresh run (its lists allocated); returns the output times still to run."""
        cfg, state = self.cfg, self.state
        if not self.resume:
            self.spec, nl0 = neighbors.allocate(self.model.space, state.x, state.h, state.active,
                                                skin_fraction=cfg.run.skin, batch_size=self.model.batch_size)
            self._write(state, 0.0, 0, 0.0, nl0)
            self.history.append(diagnostics(state, self.model, 0.0, 0, 0.0, 0.0, 0))
            io.write_csv(self.diag_path, self.history, DIAGNOSTICS)
        t0 = self.t
        if self.resume and self.p.auto and settled(self.history, t0, self.p):
            self.stop_reason = "already complete (damage had settled)"
            return []
        self.stop_reason = "t_max reached before damage settled" if self.p.auto else "end_time"
        return [o for o in self.p.output_times if o > t0 * (1 + 1e-12) + 1e-300]

    def record(self, state, nlist, t_out: float, sinfo: dict) -> bool:
        """The segment to ``t_out`` is done (``sinfo``: simulate's info): write its outputs; True when the
        run ends here (its auto end)."""
        cfg, history = self.cfg, self.history
        self.state, self.spec, self.t = state, sinfo["spec"], t_out
        self.step += sinfo["steps"]
        self.rebuilds += sinfo["rebuilds"]
        self.reallocs += sinfo["reallocations"]
        dt = (t_out - history[-1]["time"]) / max(1, sinfo["steps"])
        row = diagnostics(state, self.model, t_out, self.step, dt, time.perf_counter() - self.wall0, self.rebuilds)
        history.append(row)
        path = self._write(state, t_out, self.step, dt, nlist)
        io.write_csv(self.diag_path, history, DIAGNOSTICS)
        e0 = history[0]["E_tot"]
        self._say(f"output t = {t_out:.4g} s, step {self.step} ({sinfo['reallocations']} re-allocations): "
                 f"{os.path.basename(path)}; mean D = {row['mean_damage']:.4f}, fully damaged "
                 f"{100 * row['damaged_fraction']:.1f} % of mass, E/E0 - 1 = {row['E_tot'] / e0 - 1:.2e}")
        if self.p.auto and settled(history, t_out, self.p):
            s = cfg.run.settle
            self.stop_reason = (f"damage and flow settled (damage change <= {s.tolerance:g}, kinetic energy <= "
                                f"{s.flow_tolerance:g} over {s.window_crossings:g} crossing times)")
            return True
        return False

    def finish(self) -> dict:
        """The log's last line and :func:`run`'s result."""
        self._say(f"done: t = {self.t:.4g} s, {self.step} steps, {self.rebuilds} list rebuilds, {self.reallocs} "
                 f"re-allocations, {time.perf_counter() - self.wall0:.1f} s wall; stop: {self.stop_reason}")
        return {"t": self.t, "steps": self.step, "stop": self.stop_reason, "out": self.out_dir, "state": self.state,
                "history": self.history, "snapshots": io.snapshots(self.out_dir, self.name), "info": self.info,
                "wall_s": time.perf_counter() - self.wall0}


# -- several runs in lockstep --------------------------------------------------------------------------

@dataclasses.dataclass
class Job:
    """One run of a lockstep batch: what :func:`run` takes."""

    cfg: Config
    text: str
    out_dir: str
    resume: bool = False
    label: str = ""  # names the run in the batch's messages (e.g. "member 003")


def _fingerprint(tree) -> tuple:
    """A hashable summary of a pytree: its structure and every leaf's bytes and dtype."""
    leaves, structure = jax.tree_util.tree_flatten(tree)
    return structure, tuple(np.asarray(v).tobytes() + str(np.asarray(v).dtype).encode() for v in leaves)


def lockstep_key(seg: "_Segments") -> tuple:
    """What the runs of one lockstep batch must share: the model, the stepper, the particle arrays'
    shapes and dtypes, and the [run] settings of the stepping (skin, steps per report)."""
    shapes = jax.tree_util.tree_map(lambda a: (a.shape, str(a.dtype)), seg.state)
    return (_fingerprint(seg.model), _fingerprint(seg.stepper), jax.tree_util.tree_structure(shapes),
            tuple(jax.tree_util.tree_leaves(shapes)), seg.cfg.run.skin, seg.cfg.run.steps_per_report)


def run_lockstep(jobs, *, progress: bool = True, batch: int | None = None, sharding=None) -> list:
    """The fragmentation phases of several runs, stepped together (``jaxsph ensemble`` on an accelerator).

    Each job's directory ends as :func:`run` leaves it (config.toml, run.json, snapshots, diagnostics.csv,
    run.log; ``resume`` continues it), but the runs that share a model, a stepper and array shapes
    (:func:`lockstep_key`; the members of a sweep over angle, speed and seed do) advance from output to
    output as one batch (:func:`jaxsph.sph.simulate.simulate_lockstep`): at each round every running
    member steps to its own next output time, in one compiled loop, and writes it.  ``batch`` caps the
    members of one batch (None: all).  Members leave the batch at their own end (auto end, t_max, end
    time); the batch is then re-stacked from the running members, padded to a power of two (rounded up
    to a multiple of the devices of ``sharding``), so a shrinking batch compiles for few sizes.  The jobs
    share a precision.  Returns, job by job, run's result or the exception that stopped that job (the
    others go on; a run that has left the batch keeps its result whatever happens to the batch later).

    The members' capacities are the covering of theirs; a member's snapshots record them, and its list is
    rebuilt at each output (as in :func:`run`), so a member's steps are those of its own run with those
    capacities, unless the shared capacities grow in the middle of a segment (every member's list is
    then rebuilt: :func:`jaxsph.sph.simulate.simulate_lockstep`).  Against :func:`run` with its own
    capacities the states differ by round-off (another order of the pair sums), which the damage
    dynamics amplify over a long run (BENCHMARKS.md).  Each run's run.log gets its start, outputs,
    and end, the output and end lines prefixed with its ``label``; the batch's progress lines go to the
    caller's log.  A run's ``wall_s`` is an equal share of the batch's wall time."""
    if batch is not None and (isinstance(batch, bool) or not isinstance(batch, int) or batch < 1):
        raise ValueError(f"run_lockstep: batch = {batch!r}: an integer >= 1, or None (all)")
    results: list = [None] * len(jobs)
    segs = {}
    groups: dict = {}
    precision = None
    for i, job in enumerate(jobs):
        try:  # a job that cannot start does not stop the others
            mine = (job.cfg if job.cfg is not None else _stored_config(None, job.out_dir)[0]).run.precision
            precision = precision or mine
            if mine != precision:  # refused before anything of it is written
                raise RunError(f"{job.out_dir}: run.precision = {mine!r} differs from the batch's first run's "
                               f"({precision!r}; the runs of one call share a precision)")
            seg = _open(job)
            groups.setdefault(lockstep_key(seg), []).append(i)
            segs[i] = seg
        except Exception as exc:
            results[i] = exc
    for members in groups.values():
        for a in range(0, len(members), batch or len(members)):
            chunk = members[a:a + (batch or len(members))]
            try:
                _run_batch(jobs, segs, chunk, results, progress, sharding)
            except Exception as exc:  # before or after the batch's own guard: its runs without a result
                for i in chunk:
                    if results[i] is None:
                        results[i] = exc
    return results


def _open(job: Job) -> "_Segments":
    """A job's directory checked and started (snapshot 0 of a fresh run), as :func:`run` starts it."""
    cfg, text = job.cfg, job.text
    wall0 = time.perf_counter()
    _check_out_dir(job.out_dir, job.resume)
    if job.resume:
        cfg, text = _stored_config(cfg, job.out_dir)
    jax.config.update("jax_enable_x64", cfg.run.precision == "float64")
    p = plan(cfg, text)
    os.makedirs(job.out_dir, exist_ok=True)
    diag_path = os.path.join(job.out_dir, "diagnostics.csv")
    with log_to(os.path.join(job.out_dir, "run.log"), echo=False):
        start = _resumed(job.out_dir, cfg.run.name, diag_path) if job.resume else _fresh(cfg, text, p, job.out_dir)
        seg = _Segments(cfg, text, p, job.out_dir, cfg.run.name, diag_path, start, resume=job.resume)
        seg.label = job.label
        seg.remaining = seg.begin()
        if seg.spec is None:  # a snapshot written before the capacities were recorded
            seg.spec, _ = neighbors.allocate(seg.model.space, seg.state.x, seg.state.h, seg.state.active,
                                             skin_fraction=cfg.run.skin, batch_size=seg.model.batch_size)
    seg.open_s = time.perf_counter() - wall0
    return seg


def _pad(n: int, devices: int) -> int:
    """The batch size for n running members: the next power of two, rounded up to a multiple of the
    devices (the sharded member axis must divide evenly)."""
    size = 1 << max(0, n - 1).bit_length()
    return -(-size // devices) * devices


def _run_batch(jobs, segs, members, results, progress, sharding) -> None:
    """One lockstep batch of the started runs ``members`` (indices of ``jobs``); fills ``results``."""
    first = segs[members[0]]
    cfg = first.cfg
    spec = neighbors.covering(first.model.space, [segs[i].spec for i in members])
    devices = 1 if sharding is None else len(sharding.device_set)
    t0 = min(segs[i].t for i in members)
    t_end = max(segs[i].p.t_end for i in members)
    ends = [expected_end(segs[i].p) for i in members]
    prog = Progress(t0, t_end, enabled=progress, expected_end=None if None in ends else max(ends))
    names = ", ".join(jobs[i].label or jobs[i].out_dir for i in members)
    where = f", member axis over {devices} devices" if devices > 1 else ""
    log.info(f"lockstep batch of {len(members)} runs ({names}): {first.state.n} particles each{where}, spec {spec}")
    wall0 = time.perf_counter()
    opened = sum(segs[i].open_s for i in members)

    def finish(i):
        # a run's result as soon as it leaves the batch, so that a later failure of the batch cannot take it
        with log_to(os.path.join(segs[i].out_dir, "run.log"), echo=False):
            results[i] = segs[i].finish()
        # an equal share of the batch's wall time so far, its start included
        so_far = opened + time.perf_counter() - wall0
        results[i].update(wall_s=so_far / len(members), lockstep={"members": len(members), "wall_s": so_far})

    running = []
    for i in members:
        (running.append if segs[i].remaining else finish)(i)
    try:
        while running:
            res = simulate_lockstep(first.model, first.stepper, [segs[i].state for i in running],
                                    [segs[i].t for i in running], [segs[i].remaining[0] for i in running],
                                    spec=spec, skin=cfg.run.skin, steps_per_report=cfg.run.steps_per_report,
                                    progress=prog, pad_to=_pad(len(running), devices), sharding=sharding,
                                    step0=[segs[i].step for i in running])
            spec = res.spec
            still = []
            for k, i in enumerate(running):
                seg = segs[i]
                try:
                    with log_to(os.path.join(seg.out_dir, "run.log"), echo=False):
                        if res.errors[k] is not None:
                            seg._say(f"stopped: {res.errors[k]}")
                            results[i] = res.errors[k]
                            continue
                        t_out = seg.remaining.pop(0)
                        sinfo = {"steps": res.steps[k], "rebuilds": res.rebuilds[k], "spec": spec,
                                 "reallocations": res.reallocations}
                        ended = seg.record(res.states[k], res.lists[k], t_out, sinfo) or not seg.remaining
                    if ended:
                        finish(i)
                    else:
                        still.append(i)
                except Exception as exc:  # this run's outputs could not be written: it alone stops
                    results[i] = exc
            if len(still) < len(running):
                log.info(f"lockstep batch: {len(running) - len(still)} run(s) left the batch, {len(still)} go on")
            running = still
    except Exception as exc:  # the batch could not go on (its capacities could not grow, ...): the runs still in it
        for i in running:
            if results[i] is None:
                results[i] = exc
    finally:
        prog.close()
