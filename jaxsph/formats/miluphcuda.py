"""miluphcuda's HDF5 initial conditions in (its ``src/io.cu`` dataset names), for a body with
``source = "file.h5"``.

Read: ``/x`` (N, 3) [m], ``/v`` (N, 3) [m/s], ``/m`` [kg], ``/rho`` [kg m^-3], ``/e`` [J/kg] (0 if absent),
``/sml`` [m], ``/material_type`` (int, 0 if absent), and where present ``/deviatoric_stress`` (N, 9) [Pa]
and ``/DIM_root_of_damage_tensile`` (d = D^(1/3)).  Other datasets (``/p``, ``/soundspeed``, flaw
tables, …) are not used: jaxsph computes pressure and sound speed from its EOS and deals flaws from the
body material's Weibull k and m with the run's seed.

Smoothing length: miluphcuda's ``sml`` is the kernel's support radius (W = 0 beyond r = sml); jaxsph's
h is the textbook one with support 2h, so h = sml / 2.  A file written by jaxsph (root attribute
``code = "jaxsph"``) already holds h and is read unchanged.  Units: miluphcuda writes none and is
unit-agnostic (G is a parameter, SI by default); jaxsph assumes SI, and refuses a file whose root
attribute ``units`` says otherwise.  Only 3-D files are accepted.  (jaxsph's own snapshots use
miluphcuda's names but not every convention: its ``/maximum_number_of_flaws`` is per particle and its
``/activation_thresholds`` are padded with +inf, miluphcuda's with -1; none of these is read here.)
"""

from __future__ import annotations

import numpy as np

from jaxsph import io

NEEDED = ("x", "v", "m", "rho", "sml")


class InitialConditionError(ValueError):
    """An initial-condition file that cannot be used: missing datasets, wrong shapes, other units,
    non-finite or non-positive values.  The message names the file and the dataset."""


def _text(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def read_initial_conditions(path: str) -> dict:
    """The particles of a miluphcuda (or jaxsph) HDF5 file as float64/int arrays in jaxsph's conventions:
    ``x``, ``v``, ``m``, ``rho``, ``e``, ``h`` (textbook), ``material_type``, and ``S`` (N, 3, 3) and
    ``damage`` (d = D^(1/3)) where the file has them."""
    with io.open_h5(path) as f:
        missing = [k for k in NEEDED if k not in f]
        if missing:
            raise InitialConditionError(f"{path}: missing datasets {missing} (a miluphcuda initial condition has "
                                        f"{list(NEEDED)} and optionally e, material_type)")
        units = _text(f.attrs.get("units", "SI"))
        if units.strip().upper() != "SI":
            raise InitialConditionError(f"{path}: units = {units!r}; jaxsph reads SI files only (m, kg, s)")
        jaxsph_file = _text(f.attrs.get("code", "")) == "jaxsph"
        arr = {k: np.asarray(f[k][...]) for k in ("x", "v", "m", "rho", "sml", "e", "material_type",
                                                  "deviatoric_stress", "DIM_root_of_damage_tensile") if k in f}
    x = arr["x"]
    if x.ndim != 2 or x.shape[1] != 3:
        raise InitialConditionError(f"{path}: /x has shape {x.shape}; jaxsph needs 3-D positions (N, 3)")
    n = x.shape[0]
    out = {"x": x.astype(np.float64)}
    for k, shape in (("v", (n, 3)), ("m", (n,)), ("rho", (n,)), ("sml", (n,)), ("e", (n,)),
                     ("material_type", (n,)), ("DIM_root_of_damage_tensile", (n,)), ("deviatoric_stress", (n, 9))):
        if k in arr and arr[k].shape != shape:
            raise InitialConditionError(f"{path}: /{k} has shape {arr[k].shape}, expected {shape}")
    for k in ("x", "v", "m", "rho", "sml", "e", "deviatoric_stress", "DIM_root_of_damage_tensile"):
        if k in arr:
            a = np.asarray(arr[k], np.float64).reshape(n, -1)
            bad = ~np.isfinite(a).all(axis=1)
            if bad.any():
                raise InitialConditionError(f"{path}: /{k} is not finite at particle {int(np.argmax(bad))} "
                                            f"({int(bad.sum())} particles)")
    for k in ("m", "rho", "sml"):
        bad = ~(arr[k] > 0)
        if bad.any():
            i = int(np.argmax(bad))
            raise InitialConditionError(f"{path}: /{k} = {float(arr[k][i])!r} at particle {i}: must be > 0")
    out["v"] = arr["v"].astype(np.float64)
    out["m"] = arr["m"].astype(np.float64)
    out["rho"] = arr["rho"].astype(np.float64)
    out["h"] = arr["sml"].astype(np.float64) * (1.0 if jaxsph_file else 0.5)
    out["e"] = arr["e"].astype(np.float64) if "e" in arr else np.zeros(n)
    out["material_type"] = arr["material_type"].astype(np.int64) if "material_type" in arr else np.zeros(n, np.int64)
    if np.any(out["material_type"] < 0):
        i = int(np.argmax(out["material_type"] < 0))
        raise InitialConditionError(f"{path}: /material_type = {int(out['material_type'][i])} at particle {i} "
                                    f"(miluphcuda's EOS_TYPE_IGNORE, a particle it leaves out): remove such "
                                    f"particles from the file")
    if "deviatoric_stress" in arr:
        out["S"] = arr["deviatoric_stress"].astype(np.float64).reshape(n, 3, 3)
    if "DIM_root_of_damage_tensile" in arr:
        d = arr["DIM_root_of_damage_tensile"].astype(np.float64)
        if np.any((d < 0) | (d > 1)):
            i = int(np.argmax((d < 0) | (d > 1)))
            raise InitialConditionError(f"{path}: /DIM_root_of_damage_tensile = {d[i]!r} at particle {i}: "
                                        f"must lie in [0, 1]")
        out["damage"] = d
    return out
