"""CSV tables of particles and of spheres: one row per particle or body, a header whose every column
names its SI unit (``x_m``, ``vx_m_s``, ``mass_kg`` …; a bare name is dimensionless).

Particles (an SPH snapshot):  x_m y_m z_m vx_m_s vy_m_s vz_m_s mass_kg density_kg_m3
    specific_energy_J_kg h_m material_id [pressure_Pa sound_speed_m_s body_id damage]
Spheres (a handoff or N-body snapshot, a .ss file):  x_m y_m z_m vx_m_s vy_m_s vz_m_s mass_kg radius_m
    spin_x_rad_s spin_y_rad_s spin_z_rad_s origin [colour]

Reading checks the header (a known column in another unit, e.g. ``x_au``, or an unknown column is an
error naming it), the row lengths and that every value is a finite number; errors name the file and
the line.  Values are written with 17 significant digits, so a round trip is exact in float64.
"""

from __future__ import annotations

import csv

import numpy as np

from jaxsph import io
from jaxsph.nbody import spheres as sp

# column -> (dataset, component); the bracketed columns of the module docstring are optional
PARTICLE_COLUMNS = {
    "x_m": ("x", 0), "y_m": ("x", 1), "z_m": ("x", 2), "vx_m_s": ("v", 0), "vy_m_s": ("v", 1), "vz_m_s": ("v", 2),
    "mass_kg": ("m", None), "density_kg_m3": ("rho", None), "specific_energy_J_kg": ("e", None),
    "h_m": ("sml", None), "material_id": ("material_type", None), "pressure_Pa": ("p", None),
    "sound_speed_m_s": ("soundspeed", None), "body_id": ("body", None), "damage": ("damage", None)}
SPHERE_COLUMNS = {
    "x_m": ("x", 0), "y_m": ("x", 1), "z_m": ("x", 2), "vx_m_s": ("v", 0), "vy_m_s": ("v", 1), "vz_m_s": ("v", 2),
    "mass_kg": ("m", None), "radius_m": ("radius", None), "spin_x_rad_s": ("spin", 0), "spin_y_rad_s": ("spin", 1),
    "spin_z_rad_s": ("spin", 2), "origin": ("origin", None), "colour": ("colour", None)}
PARTICLE_REQUIRED = list(PARTICLE_COLUMNS)[:11]
SPHERE_REQUIRED = list(SPHERE_COLUMNS)[:12]
INTEGER = {"material_id", "body_id", "origin", "colour"}


class TableError(ValueError):
    """A CSV table with an unknown column or unit, a short row or a value that is not a finite number."""


SI_SUFFIXES = ("_kg_m3", "_J_kg", "_rad_s", "_m_s", "_Pa", "_kg", "_m")


def _quantity(column: str) -> str:
    """The column name without its SI unit: 'vx_m_s' -> 'vx'."""
    return next((column[:-len(u)] for u in SI_SUFFIXES if column.endswith(u)), column)


def _columns_of(arrays: dict, columns: dict, required: list) -> list[str]:
    return [c for c, (name, _) in columns.items() if c in required or name in arrays]


def write_table(path: str, arrays: dict, kind: str) -> str:
    """Write ``arrays`` (dataset name -> array, the snapshot schema's names) as a CSV table of ``kind``
    ("particles" or "spheres"), atomically."""
    columns = PARTICLE_COLUMNS if kind == "particles" else SPHERE_COLUMNS
    required = PARTICLE_REQUIRED if kind == "particles" else SPHERE_REQUIRED
    cols = _columns_of(arrays, columns, required)
    data = []
    for c in cols:
        name, k = columns[c]
        a = np.asarray(arrays[name])
        data.append(a[:, k] if k is not None else a)
    n = len(data[0])
    fmt = [(lambda v: str(int(v))) if c in INTEGER else (lambda v: f"{float(v):.17g}") for c in cols]
    rows = ([f(d[i]) for f, d in zip(fmt, data)] for i in range(n))
    return io.write_csv(path, rows, cols)


def sniff(path: str) -> str:
    """"particles" or "spheres": which table the header of ``path`` is (radius_m marks spheres)."""
    with open(path, newline="", encoding="utf-8") as f:
        header = next(csv.reader(f), [])
    if not header:
        raise TableError(f"{path}: empty file, no header line")
    return "spheres" if "radius_m" in header else "particles"


def read_table(path: str) -> tuple[dict, str]:
    """(arrays in the snapshot schema's names, kind) of a CSV table written by :func:`write_table`
    (or by hand with the same header)."""
    kind = sniff(path)
    columns = PARTICLE_COLUMNS if kind == "particles" else SPHERE_COLUMNS
    required = PARTICLE_REQUIRED if kind == "particles" else SPHERE_REQUIRED
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    header = [h.strip() for h in rows[0]]
    stems = {_quantity(c): c for c in columns}
    for h in header:
        if h in columns:
            continue
        known = next((c for stem, c in sorted(stems.items(), key=lambda kv: -len(kv[0]))
                      if h.startswith(stem + "_") or h == stem), None)
        if known is not None:
            raise TableError(f"{path}: column {h!r}: unknown unit; jaxsph tables are SI, this quantity is {known!r}")
        raise TableError(f"{path}: unknown column {h!r}; a {kind} table has {list(columns)}")
    missing = [c for c in required if c not in header]
    if missing:
        raise TableError(f"{path}: missing columns {missing} for a {kind} table")
    body = rows[1:]
    values = np.empty((len(body), len(header)))
    for i, r in enumerate(body):
        if len(r) != len(header):
            raise TableError(f"{path}: line {i + 2} has {len(r)} values, the header {len(header)}")
        for j, v in enumerate(r):
            try:
                values[i, j] = float(v)
            except ValueError:
                raise TableError(f"{path}: line {i + 2}, column {header[j]!r}: {v!r} is not a number") from None
        bad = ~np.isfinite(values[i])
        if bad.any():
            raise TableError(f"{path}: line {i + 2}, column {header[int(np.argmax(bad))]!r}: non-finite value")
    arrays: dict = {}
    for j, h in enumerate(header):
        name, k = columns[h]
        col = values[:, j].astype(np.int64) if h in INTEGER else values[:, j]
        if k is None:
            arrays[name] = col
        else:
            arrays.setdefault(name, np.zeros((len(body), 3)))[:, k] = col
    return arrays, kind


def spheres_of(arrays: dict, where: str) -> sp.Spheres:
    """A sphere state from a sphere table's arrays (errors name ``where``)."""
    try:
        return sp.make_spheres(arrays["x"], arrays["v"], arrays["m"], arrays["radius"], arrays.get("spin"),
                               origin=arrays.get("origin"))
    except ValueError as e:
        raise TableError(f"{where}: {e}") from None
