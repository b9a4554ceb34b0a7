"""HDF5 snapshots with miluphcuda's dataset names (its src/io.cu; README.md, "Formats").

Schema (one file per output, SI units, arrays (N, ...) in particle order of
the state, gzip-compressed):

    /time               (1,)    s
    /x, /v              (N, 3)  m, m/s
    /m                  (N,)    kg
    /rho                (N,)    kg m^-3
    /e                  (N,)    J kg^-1   specific internal energy
    /sml                (N,)    m         textbook smoothing length h (support 2h;
                                          miluphcuda's sml is the support, = 2h)
    /p                  (N,)    Pa
    /soundspeed         (N,)    m/s
    /material_type      (N,)    int
    /number_of_interactions (N,) int      neighbours in the Verlet list (within 2h+skin)
    /active             (N,)    bool      False for padding particles (jaxsph only)
    /deviatoric_stress  (N, 9)  Pa        solids only, row-major S[a][b]
    /DIM_root_of_damage_tensile (N,)      solids with fracture: d = D^(1/3)
    /damage             (N,)      float64 the damage D itself (jaxsph; what the XDMF shows)
    /number_of_activated_flaws  (N,)      largest number of flaws active so far
    /maximum_number_of_flaws    (N,) int  flaws the particle holds
    /activation_thresholds      (N, F)    activation strains, +inf in unused slots
    /local_strain               (N,)      sigma_max / ((1 - D) E) (written by SnapshotWriter)
    /flaw_log_rank              (N, F)    ln(j / V) of each flaw [ln m^-3] (jaxsph; thresholds
                                          are (exp(.)/k)^(1/m))
    /body               (N,)    int       body index in the run's config (impact runs; jaxsph)

Root attributes: ``time`` (s), ``step``, ``code`` ("jaxsph"), ``version``,
``config`` (the run's config text), ``units`` ("SI"), ``sml_convention``;
impact runs add ``dt`` (mean step of the last segment, s) and
``cell_list_spec`` (JSON: the neighbour-list capacities, for exact resumes).
Files are written to a temporary name in the same directory and renamed,
so a killed run never leaves a truncated snapshot under the final name.

Sphere snapshots (the N-body phase, written and read by :mod:`jaxsph.nbody.spheres`:
``NAME.handoff.h5``, ``NAME.nbody.NNNN.h5``),
root attribute ``kind = "spheres"``, SI units, one row per body:

    /x, /v              (N, 3)  m, m/s
    /m                  (N,)    kg
    /radius             (N,)    m
    /spin               (N,3)   rad/s     angular velocity
    /alive              (N,)    bool      False: merged into another body
    /aside              (N,)    bool      set aside as escaping (drifts in a straight line)
    /origin             (N,)    int       SPH particle (or handoff fragment) the body started as
    /colour             (N,)    int       optional: pkdgrav colour, kept from an imported .ss file

Attributes: ``time`` (s, the run's clock: the handoff time plus the N-body
time), ``step``, ``code``, ``version``, ``config``, ``units``, ``kind``;
a handoff file adds ``source`` (the SPH snapshot) and ``handoff`` (JSON).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import glob
import json
import os
import re
import tempfile

import h5py
import jax.numpy as jnp
import numpy as np

from jaxsph import __version__
from jaxsph.state import ParticleState, make_state

REQUIRED = ("x", "v", "m", "rho", "e", "sml", "material_type")


def atomic_write(path: str, write) -> str:
    """Write a file through ``write(tmp_path)`` to a temporary name beside ``path``, then
    rename it into place (a killed run never leaves a truncated file under the final name)."""
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.splitext(path)[1], dir=d)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_h5(path: str, fill) -> str:
    """Write an HDF5 file through ``fill(h5py.File)``, atomically (:func:`atomic_write`)."""

    def write(tmp):
        with h5py.File(tmp, "w") as f:
            fill(f)

    return atomic_write(path, write)


def write_text(path: str, text: str) -> str:
    """Write a text file atomically (:func:`atomic_write`)."""

    def write(tmp):
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)

    return atomic_write(path, write)


def write_json(path: str, obj) -> str:
    """Write ``obj`` as indented JSON atomically (:func:`atomic_write`); numpy scalars are written as floats."""
    return write_text(path, json.dumps(obj, indent=2, default=float) + "\n")


def write_csv(path: str, rows, columns) -> str:
    """Write a CSV table atomically (:func:`atomic_write`): a header of ``columns``, then one line per row;
    a row is a dict (its values for ``columns``, in that order) or a sequence of cells (strings are written
    as they are, so callers choose the number format)."""
    columns = list(columns)

    def write(tmp):
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(columns)
            for r in rows:
                w.writerow([r[k] for k in columns] if isinstance(r, dict) else r)

    return atomic_write(path, write)


def read_csv(path: str, *, ints=()) -> list[dict]:
    """Rows of a CSV table written by :func:`write_csv` as dicts of floats (the columns in ``ints`` as int);
    a missing file reads as no rows."""
    if not os.path.exists(path):
        return []
    with open(path, newline="", encoding="utf-8") as f:
        return [{k: (int(float(v)) if k in ints else float(v)) for k, v in r.items()} for r in csv.DictReader(f)]


SNAPSHOT_NAME = re.compile(r"\.(\d{4,})\.h5$")  # NAME.NNNN.h5
NBODY_NAME = re.compile(r"\.nbody\.\d{4,}\.h5$")  # NAME.nbody.NNNN.h5, the N-body phase's sphere snapshots


def snapshots(out_dir: str, name: str | None = None) -> list[str]:
    """The SPH snapshots NAME.NNNN.h5 in ``out_dir`` (any NAME if None), in output order; the N-body phase's
    NAME.nbody.NNNN.h5 beside them are not among them."""
    pat = os.path.join(out_dir, f"{name or '*'}.*.h5")
    return sorted((p for p in glob.glob(pat) if SNAPSHOT_NAME.search(p) and not NBODY_NAME.search(p)),
                  key=lambda p: int(SNAPSHOT_NAME.search(p).group(1)))


class SnapshotError(OSError):
    """A snapshot that cannot be read: truncated (a disk filled up, a copy cut short), not HDF5, or missing
    datasets.  The message names the file."""


@contextlib.contextmanager
def open_h5(path: str):
    """``h5py.File(path, "r")`` whose errors, opening or reading, name the file (h5py's own do not)."""
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise SnapshotError(f"{path}: not a readable HDF5 file ({e}); truncated or not HDF5?") from None
    try:
        with f:
            yield f
    except (OSError, RuntimeError, KeyError) as e:
        raise SnapshotError(f"{path}: reading failed ({type(e).__name__}: {e}); truncated?") from None


def last_readable(paths: list[str], read=None) -> tuple[str, object, list[str]]:
    """The last of ``paths`` (snapshots in output order) that ``read`` (default :func:`read_arrays`, which
    reads every dataset) reads, what it returned, and the messages of the later ones that do not (newest
    first); :class:`SnapshotError` if none reads."""
    read = read or read_arrays
    skipped = []
    for path in reversed(paths):
        try:
            return path, read(path), skipped
        except (SnapshotError, ValueError) as e:
            skipped.append(str(e))
    raise SnapshotError(f"none of the {len(paths)} snapshots reads; the last: {skipped[0] if skipped else '-'}")


def write_snapshot(path: str, state: ParticleState, t: float, step: int = 0, *, config: str = "",
                   extra: dict | None = None, attrs: dict | None = None) -> str:
    """Write ``state`` atomically to ``path``; ``extra`` maps dataset names to arrays."""

    def fill(f):
        def put(name, arr):
            arr = np.asarray(arr)
            if arr.ndim == 0:
                f.create_dataset(name, data=arr.reshape(1))
            else:
                f.create_dataset(name, data=arr, compression="gzip", compression_opts=4)

        put("time", np.array([t], np.float64))
        put("x", state.x)
        put("v", state.v)
        put("m", state.m)
        put("rho", state.rho)
        put("e", state.u)
        put("sml", state.h)
        put("material_type", np.asarray(state.material, np.int32))
        put("active", np.asarray(state.active))
        if state.S is not None:
            put("deviatoric_stress", np.asarray(state.S).reshape(state.n, 9))
        if state.damage is not None:
            put("DIM_root_of_damage_tensile", state.damage)
            put("damage", damage_of(state.damage))
        if state.n_flaws is not None:
            put("maximum_number_of_flaws", np.asarray(state.n_flaws, np.int32))
            put("number_of_activated_flaws", state.n_active)
            put("flaw_log_rank", state.flaw_log_rank)
        for k, v in (extra or {}).items():
            put(k, v)
        f.attrs["time"] = float(t)
        f.attrs["step"] = int(step)
        f.attrs["code"] = "jaxsph"
        f.attrs["version"] = __version__
        f.attrs["config"] = config
        f.attrs["units"] = "SI"
        f.attrs["sml_convention"] = "textbook h; kernel support 2h"
        for k, v in (attrs or {}).items():
            f.attrs[k] = v

    return atomic_h5(path, fill)


def read_snapshot(path: str) -> tuple[ParticleState, dict]:
    """Read a snapshot back into a state; returns (state, attrs)."""
    with open_h5(path) as f:
        missing = [k for k in REQUIRED if k not in f]
        if missing:
            raise ValueError(f"snapshot {path}: missing datasets {missing} (need {list(REQUIRED)})")
        get = lambda k: np.asarray(f[k][...])
        active = get("active") if "active" in f else None
        state = make_state(get("x"), get("v"), get("m"), get("rho"), get("e"), get("sml"), get("material_type"),
                           active)
        dtype = state.x.dtype
        solid = {}
        if "deviatoric_stress" in f:
            solid["S"] = jnp.asarray(get("deviatoric_stress").reshape(-1, 3, 3), dtype)
        if "DIM_root_of_damage_tensile" in f:
            solid["damage"] = jnp.asarray(get("DIM_root_of_damage_tensile"), dtype)
        if "flaw_log_rank" in f:
            solid["flaw_log_rank"] = jnp.asarray(get("flaw_log_rank"), dtype)
            solid["n_flaws"] = jnp.asarray(get("maximum_number_of_flaws"), jnp.int32)
            solid["n_active"] = jnp.asarray(get("number_of_activated_flaws"), dtype)
        if solid:
            state = dataclasses.replace(state, **solid)
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
        attrs["datasets"] = sorted(f.keys())
    return state, attrs


def damage_of(source):
    """The damage D (not its cube root d = D^(1/3), which states and snapshots hold) as a float64 host array:
    of snapshot arrays (:func:`read_arrays`) or of a state's ``damage``; None without fracture."""
    d = source.get("DIM_root_of_damage_tensile") if isinstance(source, dict) else source
    return None if d is None else np.asarray(d, np.float64) ** 3


def read_snapshot_time(path: str) -> float:
    """The ``time`` attribute of a snapshot [s] (without reading the particles)."""
    with open_h5(path) as f:
        return float(f.attrs["time"])


def read_arrays(path: str) -> tuple[dict, dict]:
    """Every dataset of a snapshot as numpy arrays in the file's precision, and the attrs
    (no JAX state: what analysis scripts want)."""
    with open_h5(path) as f:
        missing = [k for k in REQUIRED if k not in f]
        if missing:
            raise ValueError(f"snapshot {path}: missing datasets {missing} (need {list(REQUIRED)})")
        arrays = {k: np.asarray(f[k][...]) for k in f.keys()}
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    return arrays, attrs


def read_dataset(path: str, name: str) -> np.ndarray:
    """One dataset of a snapshot (e.g. ``"body"``, ``"p"``) as a numpy array."""
    with open_h5(path) as f:
        if name not in f:
            raise ValueError(f"snapshot {path}: no dataset /{name}; has {sorted(f.keys())}")
        return np.asarray(f[name][...])


class SnapshotWriter:
    """An ``on_output`` callback for ``simulate``: writes ``DIR/NAME.NNNN.h5``.

    ``model`` supplies pressure and sound speed (``model.thermo``) so the files
    carry ``/p`` and ``/soundspeed`` as miluphcuda's do.
    """

    def __init__(self, out_dir: str, name: str, model, config: str = ""):
        self.out_dir, self.name, self.model, self.config = out_dir, name, model, config
        self.paths: list[str] = []
        os.makedirs(out_dir, exist_ok=True)
        if not os.access(out_dir, os.W_OK):
            raise PermissionError(f"output directory {out_dir!r} is not writable")

    def __call__(self, t, step, state, nlist):
        extra = dict(self.model.snapshot_fields(state, nlist))
        extra["number_of_interactions"] = np.asarray(nlist.count, np.int32)
        path = os.path.join(self.out_dir, f"{self.name}.{len(self.paths):04d}.h5")
        self.paths.append(write_snapshot(path, state, float(t), int(step), config=self.config, extra=extra))
