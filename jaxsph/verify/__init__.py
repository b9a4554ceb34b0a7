"""Verification problems with exact or published reference solutions.

Each problem module has ``setup`` (model and initial state), the reference
solution and the error norm; :func:`run_sod` and :func:`run_sedov` run them
end to end, write snapshots and a figure, and return the error figures.
"""

from __future__ import annotations

import json
import os

import numpy as np

from ..integrate import make_stepper
from ..io import SnapshotWriter
from ..simulate import simulate


def _run(model, state, t_end, out_dir, name, integrator, progress, n_outputs=2):
    writer = SnapshotWriter(out_dir, name, model, config=f"verify {name}") if out_dir else None
    times = np.linspace(0.0, t_end, n_outputs)
    final, info = simulate(model, make_stepper(integrator), state, t_end, output_times=times,
                           on_output=writer, progress=progress)
    return final, info, (writer.paths if writer else [])


def _finish(out_dir, name, result, fig):
    if out_dir:
        fig.savefig(os.path.join(out_dir, f"{name}.png"), dpi=120)
        with open(os.path.join(out_dir, f"{name}.json"), "w") as f:
            json.dump(result, f, indent=2)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return result


def run_sod(dx: float = 1 / 80, out_dir: str | None = None, integrator: str = "predictor_corrector",
            progress: bool = True) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from . import sod

    model, state = sod.setup(dx)
    final, info, paths = _run(model, state, sod.T_END, out_dir, "sod", integrator, progress)
    err = sod.l1_error(final)
    result = {"problem": "sod", "dx": dx, "n": state.n, "steps": info["steps"], "wall_s": info["wall"],
              "L1_density": err, "window": [-0.4, 0.4], "snapshots": paths}
    x = np.asarray(final.x[:, 0])
    o = np.argsort(x)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(x[o], np.asarray(final.rho)[o], ".", ms=2, label=f"jaxsph, dx = {dx:g} ({state.n} particles)")
    xs = np.linspace(-1, 1, 2001)
    ax.plot(xs, sod.exact_density(xs), "k-", lw=1, label="exact Riemann solution")
    ax.axvspan(-0.4, 0.4, color="0.9", zorder=-1, label="L1 window")
    ax.set(xlabel="x", ylabel="density", title=f"Sod shock tube, t = {sod.T_END}, L1 = {err:.4f}")
    ax.legend(fontsize=8)
    return _finish(out_dir, "sod", result, fig)


def run_sedov(n: int = 32, out_dir: str | None = None, integrator: str = "predictor_corrector",
              progress: bool = True) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from . import sedov, sedov_solution

    model, state = sedov.setup(n)
    final, info, paths = _run(model, state, sedov.T_END, out_dir, "sedov", integrator, progress)
    front, peak_r, peak_rho = sedov.measured_radius(final, n)
    exact = sedov.exact_radius()
    result = {"problem": "sedov", "n_per_axis": n, "n": state.n, "steps": info["steps"], "wall_s": info["wall"],
              "t": sedov.T_END, "R_exact": exact, "R_front": front, "R_peak": peak_r, "peak_density": peak_rho,
              "rel_error_front": (front - exact) / exact, "rel_error_peak": (peak_r - exact) / exact,
              "xi0": sedov_solution.xi0(sedov.GAMMA), "snapshots": paths}
    r, rho = sedov.radial_profile(final, n)
    xi, G, _, _ = sedov_solution.profile(sedov.GAMMA)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(np.linalg.norm(np.asarray(final.x), axis=1), np.asarray(final.rho), ".", ms=1, alpha=0.3,
            color="0.6", label="particles")
    ax.plot(r, rho, "b-", label="shell mean")
    ax.plot(xi * exact, G * sedov.RHO0, "k-", lw=1, label="similarity solution")
    ax.axvline(front, color="b", ls=":", label=f"measured front {front:.3f}")
    ax.set(xlabel="r", ylabel="density", xlim=(0, 0.5),
           title=f"Sedov-Taylor, n = {n}^3, t = {sedov.T_END}: R_exact = {exact:.3f}")
    ax.legend(fontsize=8)
    return _finish(out_dir, "sedov", result, fig)
