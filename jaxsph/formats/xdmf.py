"""XDMF for ParaView and VisIt: one ``NAME.xdmf`` per run directory over the HDF5 snapshots of both phases.

The file is a temporal collection (XDMF 3): one uniform grid per snapshot in time order — the
fragmentation phase's particles (``NAME.NNNN.h5``) up to the handoff, then the N-body phase's
spheres (``NAME.nbody.NNNN.h5``); the handoff file itself is left out, since it holds the spheres at
the time of the last SPH snapshot and two grids at one time would be ambiguous.  Each grid is a
polyvertex point set whose geometry is ``/x`` [m] and whose attributes are every field the snapshot
holds (SI units; names below).  The polyvertex connectivity (0 … N-1, which VisIt and meshio want)
lives in ``NAME-xdmf.h5`` (one dataset ``/polyvertex/N`` per particle count), so the snapshots
themselves are referenced unchanged.  Both files are rewritten atomically after every snapshot.

Attributes of a particle grid: velocity [m/s], density [kg/m^3], pressure [Pa], specific internal
energy [J/kg], sound speed [m/s], mass [kg], smoothing length h [m] (support 2h), material id, body
id, damage D (not D^(1/3); older snapshots without ``/damage`` get it as the cube of
``/DIM_root_of_damage_tensile`` through an XDMF function), deviatoric stress [Pa] (a 9-component
tensor), activated flaws, local strain, neighbours.  Of a sphere grid: velocity [m/s], mass [kg],
radius [m], spin [rad/s], origin (the SPH particle a body started as), colour.  Boolean datasets
(``active``, ``alive``, ``aside``) are left out: HDF5 stores them as enumerations, which XDMF
readers do not convert.
"""

from __future__ import annotations

import os
import re
from xml.etree import ElementTree as ET

import h5py
import numpy as np

from jaxsph import io
from jaxsph.logs import logger

PARTICLE_FIELDS = (  # (attribute name, dataset, attribute type)
    ("velocity", "v", "Vector"), ("density", "rho", "Scalar"), ("pressure", "p", "Scalar"),
    ("specific_internal_energy", "e", "Scalar"), ("sound_speed", "soundspeed", "Scalar"), ("mass", "m", "Scalar"),
    ("smoothing_length", "sml", "Scalar"), ("material_id", "material_type", "Scalar"), ("body_id", "body", "Scalar"),
    ("damage", "damage", "Scalar"), ("deviatoric_stress", "deviatoric_stress", "Tensor"),
    ("activated_flaws", "number_of_activated_flaws", "Scalar"), ("local_strain", "local_strain", "Scalar"),
    ("neighbours", "number_of_interactions", "Scalar"))
SPHERE_FIELDS = (("velocity", "v", "Vector"), ("mass", "m", "Scalar"), ("radius", "radius", "Scalar"),
                 ("spin", "spin", "Vector"), ("origin", "origin", "Scalar"), ("colour", "colour", "Scalar"))
CUBE_ROOT_DAMAGE = "DIM_root_of_damage_tensile"

_NBODY = re.compile(r"\.nbody\.(\d{4,})\.h5$")


def _number_type(dtype: np.dtype) -> tuple[str, int] | None:
    kind = {"f": "Float", "i": "Int", "u": "UInt"}.get(dtype.kind)
    return None if kind is None else (kind, dtype.itemsize)


_described: dict = {}  # (path, mtime, size) -> description: a rewrite after each snapshot opens only the new one


def _describe(path: str) -> dict:
    """Time, kind and the (shape, dtype) of every dataset of one snapshot."""
    st = os.stat(path)
    key = (os.path.abspath(path), st.st_mtime_ns, st.st_size)
    if key not in _described:
        _described[key] = _read_description(path)
    return _described[key]


def _read_description(path: str) -> dict:
    with io.open_h5(path) as f:
        kind = f.attrs.get("kind", "particles")
        kind = kind.decode() if isinstance(kind, bytes) else kind
        if "x" not in f:
            raise io.SnapshotError(f"{path}: no /x dataset; not a jaxsph snapshot")
        sets = {k: (f[k].shape, f[k].dtype) for k in f.keys() if isinstance(f[k], h5py.Dataset)}
        return {"time": float(f.attrs["time"]), "kind": kind, "datasets": sets}


def _data_item(parent, file: str, name: str, shape, dtype) -> ET.Element:
    kind, precision = _number_type(np.dtype(dtype))
    el = ET.SubElement(parent, "DataItem", Dimensions=" ".join(str(int(d)) for d in shape), NumberType=kind,
                       Precision=str(precision), Format="HDF")
    el.text = f"{file}:/{name}"
    return el


def _grid(collection, path: str, desc: dict, topology_file: str) -> None:
    file = os.path.basename(path)
    sets = desc["datasets"]
    n = int(sets["x"][0][0])
    spheres = desc["kind"] == "spheres"
    # one grid name for every step (VisIt names its mesh from it); the snapshot is in the Information
    g = ET.SubElement(collection, "Grid", Name=collection.get("Name"), GridType="Uniform")
    ET.SubElement(g, "Information", Name="snapshot", Value=file)
    ET.SubElement(g, "Time", Value=repr(desc["time"]))
    top = ET.SubElement(g, "Topology", TopologyType="Polyvertex", NumberOfElements=str(n), NodesPerElement="1")
    _data_item(top, topology_file, f"polyvertex/{n}", (n,), np.int64)
    geo = ET.SubElement(g, "Geometry", GeometryType="XY" if sets["x"][0][1:] == (2,) else "XYZ")
    _data_item(geo, file, "x", sets["x"][0], sets["x"][1])
    for label, name, atype in (SPHERE_FIELDS if spheres else PARTICLE_FIELDS):
        if name in sets and _number_type(sets[name][1]) is not None:
            shape, dtype = sets[name]
            a = ET.SubElement(g, "Attribute", Name=label, AttributeType=atype, Center="Node")
            _data_item(a, file, name, shape, dtype)
        elif name == "damage" and CUBE_ROOT_DAMAGE in sets:
            shape, dtype = sets[CUBE_ROOT_DAMAGE]
            a = ET.SubElement(g, "Attribute", Name=label, AttributeType=atype, Center="Node")
            fn = ET.SubElement(a, "DataItem", ItemType="Function", Function="$0 * $0 * $0",
                               Dimensions=" ".join(map(str, shape)))
            _data_item(fn, file, CUBE_ROOT_DAMAGE, shape, dtype)


def run_snapshots(out_dir: str, name: str) -> list[str]:
    """The snapshots of run ``name`` in ``out_dir`` that an XDMF shows: the SPH ones, then the N-body ones."""
    nbody = sorted((os.path.join(out_dir, f) for f in os.listdir(out_dir)
                    if f.startswith(f"{name}.nbody.") and _NBODY.search(f)),
                   key=lambda p: int(_NBODY.search(p).group(1)))
    return io.snapshots(out_dir, name) + nbody


def run_names(out_dir: str) -> list[str]:
    """The run names (NAME of NAME.NNNN.h5) with snapshots in ``out_dir``."""
    return sorted({io.SNAPSHOT_NAME.sub("", os.path.basename(p)) for p in io.snapshots(out_dir)})


def write_run(out_dir: str, name: str | None = None) -> list[str]:
    """Write (or rewrite) ``NAME.xdmf`` and its ``NAME-xdmf.h5`` for every run (or the one ``name``) in
    ``out_dir``; returns the XDMF paths.  A snapshot that does not read (truncated) is left out with a
    warning that names it."""
    names = [name] if name else run_names(out_dir)
    if not names:
        raise FileNotFoundError(f"{out_dir!r}: no snapshots (NAME.NNNN.h5) to describe")
    return [_write_one(out_dir, n) for n in names]


def _write_one(out_dir: str, name: str) -> str:
    entries = []
    for path in run_snapshots(out_dir, name):
        try:
            entries.append((path, _describe(path)))
        except (io.SnapshotError, KeyError) as e:
            logger.warning(f"XDMF: {path} left out: {e}")
    topology_file = f"{name}-xdmf.h5"
    counts = sorted({int(d["datasets"]["x"][0][0]) for _, d in entries})
    _write_topology(os.path.join(out_dir, topology_file), counts)
    root = ET.Element("Xdmf", Version="3.0")
    domain = ET.SubElement(root, "Domain")
    # the attributes change at the handoff (particles -> spheres): VisIt's flag for that.  Inside the
    # Domain, not beside it: ParaView 5.11's Xdmf3 reader aborts on an Information element under <Xdmf>
    ET.SubElement(domain, "Information", Name="TimeVaryingMetaData", Value="True")
    ET.SubElement(domain, "Information", Name="units", Value="SI (m, kg, s); damage D in [0, 1]")
    collection = ET.SubElement(domain, "Grid", Name=name, GridType="Collection", CollectionType="Temporal")
    for path, desc in entries:
        _grid(collection, path, desc, topology_file)
    ET.indent(root)
    text = '<?xml version="1.0" ?>\n' + ET.tostring(root, encoding="unicode") + "\n"
    return io.write_text(os.path.join(out_dir, f"{name}.xdmf"), text)


def _write_topology(path: str, counts: list[int]) -> None:
    """``/polyvertex/N`` = 0 … N-1 for every particle count N (rewritten only when a count is new)."""
    try:
        with h5py.File(path, "r") as f:
            have = sorted(int(k) for k in f.get("polyvertex", {}).keys())
    except OSError:
        have = []
    if have == counts:
        return

    def fill(f):
        g = f.create_group("polyvertex")
        for n in counts:
            g.create_dataset(str(n), data=np.arange(n, dtype=np.int64), compression="gzip", compression_opts=4)
        f.attrs["about"] = "polyvertex connectivity for the XDMF file of the same name"

    io.atomic_h5(path, fill)


def read_grids(path: str) -> list[tuple[float, np.ndarray, dict]]:
    """Every grid of a jaxsph XDMF file as (time [s], points (N, 3) [m], {attribute name: array}), read
    through meshio's XDMF parser (``pip install meshio``), so what a visualisation tool is told is what
    comes back.  meshio's time-series reader wants one mesh for all steps; a jaxsph file changes its
    point set at the handoff, so each grid is read as its own mesh."""
    try:
        from meshio.xdmf.time_series import TimeSeriesReader
    except ImportError:
        raise ImportError("reading an XDMF file back needs meshio (pip install meshio)") from None
    import pathlib

    reader = TimeSeriesReader.__new__(TimeSeriesReader)  # its __init__ takes the first grid's mesh for all
    reader.filename, reader.hdf5_files, reader.cells = pathlib.Path(path), {}, None
    domain = ET.parse(path).getroot().find("Domain")
    reader.domain = domain
    reader.collection = list(domain.find("Grid"))
    reader.num_steps = len(reader.collection)
    out = []
    try:
        for k, grid in enumerate(reader.collection):
            reader.mesh_grid = grid
            points, cells = reader.read_points_cells()
            t, data, _ = reader.read_data(k)
            out.append((t, points, data))
    finally:
        for f in reader.hdf5_files.values():
            f.close()
    return out

