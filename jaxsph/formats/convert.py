"""``jaxsph convert IN OUT``: between jaxsph HDF5 snapshots, pkdgrav ``.ss`` files and CSV tables, and
XDMF regeneration for a run directory.  What each pair does:

    particle snapshot NAME.NNNN.h5   -> .csv (one row per particle)
    sphere snapshot (handoff, N-body) -> .ss, .csv
    .ss                               -> .h5 (a sphere snapshot; colours kept in /colour), .csv
    sphere .csv                       -> .h5, .ss            (time 0: a table carries no time)
    particle .csv                     -> .h5 (a particle snapshot at time 0)
    run directory                     -> DIR/NAME.xdmf (and NAME-xdmf.h5), rewritten over its snapshots

The kind of IN is read from its extension and contents (an HDF5 file with the root attribute
``kind = "spheres"`` is a sphere snapshot; a table with a ``radius_m`` column is a sphere table); OUT's
from its extension.  An SPH snapshot goes to pkdgrav through the handoff (``jaxsph impact`` writes
``NAME.handoff.h5``; convert that).  Every file is written atomically; OUT must not exist unless
``overwrite``.
"""

from __future__ import annotations

import os

import numpy as np

from jaxsph import io
from jaxsph.formats import pkdgrav, tables, xdmf
from jaxsph.nbody import spheres as sp
from jaxsph.state import make_state

PAIRS = {("particles", ".csv"), ("spheres", ".ss"), ("spheres", ".csv"), ("ss", ".h5"), ("ss", ".csv"),
         ("spheres-csv", ".h5"), ("spheres-csv", ".ss"), ("particles-csv", ".h5"), ("run", ".xdmf")}


class ConvertError(ValueError):
    """A conversion that cannot be done: an unknown or unsupported pair, or OUT exists."""


def kind_of(path: str) -> str:
    """"run", "ss", "particles", "spheres", "particles-csv" or "spheres-csv"."""
    if os.path.isdir(path):
        return "run"
    if not os.path.exists(path):
        raise ConvertError(f"{path}: no such file or directory")
    ext = os.path.splitext(path)[1].lower()
    if ext == ".ss":
        return "ss"
    if ext == ".csv":
        return f"{tables.sniff(path)}-csv"
    if ext in (".h5", ".hdf5"):
        with io.open_h5(path) as f:
            kind = f.attrs.get("kind", "")
        return "spheres" if (kind.decode() if isinstance(kind, bytes) else kind) == "spheres" else "particles"
    raise ConvertError(f"{path}: unknown format {ext!r}; jaxsph converts .h5, .ss, .csv and run directories")


def convert(src: str, dst: str, *, overwrite: bool = False) -> dict:
    """Convert ``src`` to ``dst`` (see the module docstring); returns what was written."""
    kind = kind_of(src)
    ext = os.path.splitext(dst)[1].lower()
    if (kind, ext) not in PAIRS:
        can = sorted(e for k, e in PAIRS if k == kind)
        raise ConvertError(f"cannot convert {src} ({kind}) to {ext or 'a file without extension'}; a {kind} "
                           f"converts to {can}")
    if kind == "run":
        return _xdmf(src, dst)
    if os.path.exists(dst) and not overwrite:
        raise ConvertError(f"{dst} exists; remove it or pass --force")
    if kind == "particles":
        arrays, attrs = io.read_arrays(src)
        if "damage" not in arrays and "DIM_root_of_damage_tensile" in arrays:
            arrays["damage"] = io.damage_of(arrays)
        tables.write_table(dst, arrays, "particles")
        return {"out": dst, "kind": "particles", "rows": int(len(arrays["m"])), "time_s": float(attrs["time"])}
    if kind == "particles-csv":
        arrays, _ = tables.read_table(src)
        return _particle_snapshot(arrays, dst, src)
    s, t, colour = _spheres(src, kind)
    if ext == ".ss":
        pkdgrav.write_ss(dst, s, t, colour)
    elif ext == ".h5":
        sp.write_spheres(dst, s, t, attrs={"source": os.path.abspath(src)},
                         extra=None if colour is None else {"colour": np.asarray(colour, np.int32)})
    else:
        arrays = {"x": s.x, "v": s.v, "m": s.m, "radius": s.r, "spin": s.w, "origin": s.origin}
        if colour is not None:
            arrays["colour"] = colour
        keep = np.asarray(s.alive)
        tables.write_table(dst, {k: np.asarray(a)[keep] for k, a in arrays.items()}, "spheres")
    return {"out": dst, "kind": "spheres", "rows": int(np.sum(np.asarray(s.alive))), "time_s": t}


def _spheres(src: str, kind: str):
    """(Spheres, time [s], colours or None) of a sphere snapshot, .ss file or sphere table."""
    if kind == "ss":
        s, info = pkdgrav.read_ss(src)
        return s, info["time"], info["colour"]
    if kind == "spheres":
        s, attrs = sp.read_spheres(src)
        colour = io.read_dataset(src, "colour") if "colour" in _datasets(src) else None
        return s, float(attrs.get("time", 0.0)), colour
    arrays, _ = tables.read_table(src)
    return tables.spheres_of(arrays, src), 0.0, arrays.get("colour")


def _datasets(path: str) -> list[str]:
    with io.open_h5(path) as f:
        return list(f.keys())


def _particle_snapshot(arrays: dict, dst: str, src: str) -> dict:
    try:
        state = make_state(arrays["x"], arrays["v"], arrays["m"], arrays["rho"], arrays["e"], arrays["sml"],
                           arrays["material_type"])
    except ValueError as e:
        raise tables.TableError(f"{src}: {e}") from None
    extra = {k: arrays[k] for k in ("p", "soundspeed", "body") if k in arrays}
    if "damage" in arrays:
        extra["damage"] = arrays["damage"]
        extra["DIM_root_of_damage_tensile"] = np.cbrt(arrays["damage"])
    io.write_snapshot(dst, state, 0.0, 0, extra=extra, attrs={"source": os.path.abspath(src)})
    return {"out": dst, "kind": "particles", "rows": int(state.n), "time_s": 0.0}


def _xdmf(run_dir: str, dst: str) -> dict:
    where, file = os.path.split(dst)
    if where and os.path.abspath(where) != os.path.abspath(run_dir):
        raise ConvertError(f"{dst}: an XDMF file must sit in the run directory {run_dir} (it names the "
                           f"snapshots beside it); give {os.path.join(run_dir, file)}")
    name = file[:-len(".xdmf")]
    if name not in xdmf.run_names(run_dir):
        raise ConvertError(f"{run_dir}: no snapshots {name}.NNNN.h5; runs here: {xdmf.run_names(run_dir)}")
    path = xdmf.write_run(run_dir, name)[0]
    return {"out": path, "kind": "xdmf", "snapshots": len(xdmf.run_snapshots(run_dir, name))}
