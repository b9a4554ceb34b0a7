"""pkdgrav's solar-system files (``.ss``): the N-body phase's bodies in and out.

Layout, as pkdgrav's ``ssio.h`` documents it (XDR: big-endian, 8-byte doubles, 4-byte ints)::

    header, 16 bytes:  double time; int n_data; int magic          (magic -1: standard records)
    n_data records, 96 bytes each:
        double mass, radius, pos[3], vel[3], spin[3]; int color, org_idx

Units are pkdgrav's G = 1 system: length 1 AU, mass 1 solar mass, time 1 yr/2π (so that
G M_sun = 1 AU^3 (yr/2π)^-2); velocities AU per (yr/2π), spin rad per (yr/2π).  jaxsph converts with
the IAU 2012 astronomical unit and the IAU nominal solar mass parameter GM_sun, and takes the mass
unit as GM_sun / G with jaxsph's own G (:data:`jaxsph.constants.G_SI`), so a body's orbit is the same
in both codes to rounding; the time unit sqrt(AU^3/GM_sun) is then the Gaussian year / 2π.  pkdgrav's
own tools define their constants in their headers (``ss.h``: the sidereal year, G = 6.6743e-11; older
tools M_SUN = 1.9891e30 kg): a file from them converts to kg and s with units that differ from these
by 5e-5 to 3e-4 in mass and 1.5e-6 in time — the dynamics in G = 1 units do not differ.

Only standard records under the 16-byte header are read; pkdgrav's reduced (single-precision,
magic -10101) files, PKDGRAV3's longer headers (24 or 32 bytes) and members of aggregates (negative
``org_idx``) are refused with a message.  Colours: pkdgrav's convention (3 = green, "planetesimal"), kept on import
and export; jaxsph writes 3 unless given colours.  ``org_idx`` is jaxsph's ``origin`` (the SPH
particle a body started as).
"""

from __future__ import annotations

import math
import os

import numpy as np

from jaxsph import io
from jaxsph.constants import G_SI
from jaxsph.nbody import spheres as sp

AU_M = 1.495978707e11  # m, IAU 2012 resolution B2
GM_SUN = 1.3271244e20  # m^3 s^-2, IAU 2015 resolution B3 (nominal solar mass parameter)
MASS_UNIT_KG = GM_SUN / G_SI
TIME_UNIT_S = math.sqrt(AU_M**3 / GM_SUN)  # yr/2π, about 5.0226e6 s
VELOCITY_UNIT_M_S = AU_M / TIME_UNIT_S

MAGIC_STANDARD = -1
MAGIC_REDUCED = -10101
PLANETESIMAL = 3  # pkdgrav's colour of a planetesimal (green)

HEADER = np.dtype([("time", ">f8"), ("n_data", ">i4"), ("magic", ">i4")])
RECORD = np.dtype([("mass", ">f8"), ("radius", ">f8"), ("pos", ">f8", (3,)), ("vel", ">f8", (3,)),
                   ("spin", ">f8", (3,)), ("color", ">i4"), ("org_idx", ">i4")])
assert HEADER.itemsize == 16 and RECORD.itemsize == 96  # ssio.h's SSHEAD_SIZE and SSDATA_SIZE


class SSFormatError(ValueError):
    """A .ss file that is truncated, of the wrong record size, or holds unusable values."""


def write_ss(path: str, s: sp.Spheres, t: float, colour=None) -> str:
    """Write the live bodies of ``s`` at run time ``t`` [s] to a pkdgrav ``.ss`` file, atomically.

    ``colour``: one int per slot of ``s`` (default :data:`PLANETESIMAL`).  Dead slots (merged bodies)
    are left out; bodies set aside as escaping are written like the others (pkdgrav has no such state)."""
    alive = np.asarray(s.alive, bool)
    n = int(alive.sum())
    col = np.full(s.n, PLANETESIMAL, np.int64) if colour is None else np.asarray(colour, np.int64)
    if col.shape != (s.n,):
        raise ValueError(f"{path}: colour must have one entry per body ({s.n}), got shape {col.shape}")
    if not math.isfinite(t):
        raise ValueError(f"{path}: time {t!r} is not finite")
    head = np.zeros(1, HEADER)
    head["time"], head["n_data"], head["magic"] = t / TIME_UNIT_S, n, MAGIC_STANDARD
    rec = np.zeros(n, RECORD)
    rec["mass"] = np.asarray(s.m, np.float64)[alive] / MASS_UNIT_KG
    rec["radius"] = np.asarray(s.r, np.float64)[alive] / AU_M
    rec["pos"] = np.asarray(s.x, np.float64)[alive] / AU_M
    rec["vel"] = np.asarray(s.v, np.float64)[alive] / VELOCITY_UNIT_M_S
    rec["spin"] = np.asarray(s.w, np.float64)[alive] * TIME_UNIT_S
    rec["color"] = col[alive]
    rec["org_idx"] = np.asarray(s.origin, np.int64)[alive]

    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(head.tobytes())
            f.write(rec.tobytes())

    return io.atomic_write(path, write)


def read_ss(path: str, dtype=None) -> tuple[sp.Spheres, dict]:
    """Read a pkdgrav ``.ss`` file: (Spheres in SI units, info) with info ``time`` [s], ``colour`` (int
    array), ``magic``.  A truncated file, a size that is not 16 + 96 n_data bytes, a reduced-format or
    unknown magic number, and non-finite or non-positive masses and radii raise :class:`SSFormatError`
    naming the file and the record."""
    size = os.path.getsize(path)
    if size < HEADER.itemsize:
        raise SSFormatError(f"{path}: {size} bytes, shorter than the 16-byte .ss header (truncated?)")
    with open(path, "rb") as f:
        head = np.frombuffer(f.read(HEADER.itemsize), HEADER)[0]
        n, magic, t = int(head["n_data"]), int(head["magic"]), float(head["time"])
        if magic == MAGIC_REDUCED:
            raise SSFormatError(f"{path}: a reduced (single-precision) .ss file (magic {magic}); jaxsph reads "
                                f"standard records only (magic {MAGIC_STANDARD})")
        if magic != MAGIC_STANDARD:
            longer = [h for h in (24, 32) if size >= h and (size - h) % RECORD.itemsize == 0
                      and (size - h) // RECORD.itemsize == n]
            hint = (f"; its size fits a {longer[0]}-byte header (PKDGRAV3's ssio.h, with n_planets/dEcoll), which "
                    f"jaxsph does not read" if longer else "")
            raise SSFormatError(f"{path}: unknown .ss magic number {magic} in the header (standard: "
                                f"{MAGIC_STANDARD}){hint}")
        if n < 0:
            raise SSFormatError(f"{path}: header says n_data = {n}")
        want = HEADER.itemsize + n * RECORD.itemsize
        if size != want:
            body = size - HEADER.itemsize
            whole, rest = divmod(body, RECORD.itemsize)
            what = (f"truncated: record {whole} of {n} is cut after {rest} of its {RECORD.itemsize} bytes"
                    if size < want and rest else
                    f"truncated after record {whole} of {n}" if size < want else
                    f"{size - want} bytes beyond the last record")
            raise SSFormatError(f"{path}: {size} bytes, but the header's n_data = {n} needs 16 + {n} x 96 = {want} "
                                f"({what}; is it a .ss file with {RECORD.itemsize}-byte records?)")
        rec = np.frombuffer(f.read(), RECORD, count=n)
    if not math.isfinite(t):
        raise SSFormatError(f"{path}: header time {t!r} is not finite")
    for name in ("mass", "radius", "pos", "vel", "spin"):
        a = rec[name].reshape(n, -1)
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            raise SSFormatError(f"{path}: record {i} (org_idx {int(rec['org_idx'][i])}): non-finite {name} "
                                f"{rec[name][i].tolist()} ({int(bad.sum())} such records)")
    if np.any(rec["org_idx"] < 0):
        i = int(np.argmax(rec["org_idx"] < 0))
        raise SSFormatError(f"{path}: record {i}: org_idx = {int(rec['org_idx'][i])} marks a member of a pkdgrav "
                            f"aggregate (AGGS builds), which jaxsph's N-body phase does not model")
    for name in ("mass", "radius"):
        bad = ~(rec[name] > 0)
        if bad.any():
            i = int(np.argmax(bad))
            raise SSFormatError(f"{path}: record {i} (org_idx {int(rec['org_idx'][i])}): {name} = "
                                f"{float(rec[name][i])!r} must be > 0")
    s = sp.make_spheres(rec["pos"] * AU_M, rec["vel"] * VELOCITY_UNIT_M_S, rec["mass"] * MASS_UNIT_KG,
                        rec["radius"] * AU_M, rec["spin"] / TIME_UNIT_S, origin=rec["org_idx"].astype(np.int64),
                        dtype=dtype)
    return s, {"time": t * TIME_UNIT_S, "colour": rec["color"].astype(np.int32), "magic": magic}
