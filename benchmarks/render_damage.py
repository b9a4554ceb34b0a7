"""The damage field at the end of the fragmentation phase, drawn from a run directory's XDMF file.

    python benchmarks/render_damage.py RUN_DIR [--out damage.png] [--slab 1.0]

Reads ``RUN_DIR/NAME.xdmf`` (jaxsph.formats.xdmf) the way a visualisation tool does: with ParaView when
the ``paraview`` module imports (run it under ``pvbatch``; Debian's build needs an X server:
``xvfb-run -a pvbatch benchmarks/render_damage.py RUN_DIR``), otherwise through meshio's XDMF parser and
matplotlib.  Each panel is one particle grid of the collection (``--times``; default the last, the end
of the fragmentation phase): the slab |z| < ``slab`` x the median smoothing length through the impact
plane z = 0, particles coloured by damage D (0 intact, 1 fully damaged).

The README's figure (docs/damage-seed-1km.png) is this script's output for
``jaxsph run --preset seed-1km --out runs/seed-sph`` with ``--times 0,end``.
"""

from __future__ import annotations

import argparse
import glob
import os

import numpy as np


def particle_grids(xdmf_path: str):
    """[(time [s], points (N, 3) [m], point data)] of every particle grid of a jaxsph XDMF file (the
    fragmentation phase; sphere grids have a radius instead of a smoothing length)."""
    from jaxsph.formats import xdmf

    out = [g for g in xdmf.read_grids(xdmf_path) if "damage" in g[2] and "smoothing_length" in g[2]]
    if not out:
        raise SystemExit(f"{xdmf_path}: no particle grid with a damage attribute")
    return out


def render(xdmf_path: str, out: str, slab: float, times) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grids = particle_grids(xdmf_path)
    chosen = [grids[-1] if t == "end" else min(grids, key=lambda g: abs(g[0] - float(t))) for t in times]
    km = 1e-3
    fig, axes = plt.subplots(1, len(chosen), figsize=(4.6 * len(chosen) + 1.0, 4.6), constrained_layout=True,
                             squeeze=False)
    # the view: the bulk of the particles (1st to 99th percentile box of the last grid, widened); the few
    # outside it (fast ejecta, the projectile before contact) are counted in the title
    x_end = chosen[-1][1]
    lo, hi = np.percentile(x_end[:, :2], 1, axis=0), np.percentile(x_end[:, :2], 99, axis=0)
    centre, half = (lo + hi) / 2, 0.6 * np.max(hi - lo)
    for ax, (t, x, data) in zip(axes[0], chosen):
        D, h = np.asarray(data["damage"], np.float64), np.asarray(data["smoothing_length"], np.float64)
        sel = np.abs(x[:, 2]) < slab * np.median(h)
        inside = np.all(np.abs(x[:, :2] - centre) < half, axis=1)
        order = np.argsort(D[sel])  # damaged particles drawn last, on top
        sc = ax.scatter(x[sel, 0][order] * km, x[sel, 1][order] * km, c=D[sel][order], s=3.0, cmap="inferno",
                        vmin=0.0, vmax=1.0, linewidths=0)
        ax.set_xlim((centre[0] - half) * km, (centre[0] + half) * km)
        ax.set_ylim((centre[1] - half) * km, (centre[1] + half) * km)
        ax.set_aspect("equal")
        ax.set_facecolor("0.8")  # both ends of the colour map stand out on grey
        ax.set(xlabel="x [km]", ylabel="y [km]",
               title=f"t = {t:.3g} s: {100 * np.mean(D >= 0.999):.0f} % fully damaged\n"
                     f"({int(np.sum(~inside))} particles outside the view)")
    fig.colorbar(sc, ax=axes[0], label="damage D", shrink=0.85)
    name = os.path.splitext(os.path.basename(xdmf_path))[0]
    fig.suptitle(f"{name}: damage in the slab |z| < {slab:g} h through the impact plane, {len(x_end)} particles")
    fig.savefig(out, dpi=90)
    return out


def render_paraview(xdmf_path: str, out: str) -> str:
    """The last particle step coloured by damage D, seen along z, with ParaView (run under ``pvbatch``;
    Debian's build needs an X server: ``xvfb-run -a pvbatch benchmarks/render_damage.py RUN_DIR``)."""
    from paraview import servermanager, simple as pv

    reader = pv.Xdmf3ReaderT(FileName=[xdmf_path])
    reader.UpdatePipelineInformation()
    last = None
    for t in reader.TimestepValues:  # the last step with particles (the spheres after the handoff have no D)
        reader.UpdatePipeline(t)
        if servermanager.Fetch(reader).GetPointData().GetArray("damage") is not None:
            last = t
    view = pv.CreateView("RenderView")
    view.ViewTime = last
    display = pv.Show(reader, view)
    display.Representation = "Points"
    display.PointSize = 2.0
    pv.ColorBy(display, ("POINTS", "damage"))
    lut = pv.GetColorTransferFunction("damage")
    lut.ApplyPreset("Inferno (matplotlib)", True)
    lut.RescaleTransferFunction(0.0, 1.0)
    display.SetScalarBarVisibility(view, True)
    view.ViewSize = [1000, 800]
    view.CameraPosition, view.CameraFocalPoint, view.CameraViewUp = [0, 0, 1], [0, 0, 0], [0, 1, 0]
    view.ResetCamera()
    pv.SaveScreenshot(out, view)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir")
    ap.add_argument("--out", default="damage.png")
    ap.add_argument("--slab", type=float, default=1.0, help="slab half-thickness in median smoothing lengths")
    ap.add_argument("--times", default="end", help="comma-separated output times [s] to draw, \"end\" for the last "
                                                   "particle grid (default end)")
    args = ap.parse_args(argv)
    paths = sorted(glob.glob(os.path.join(args.run_dir, "*.xdmf")))
    if not paths:
        raise SystemExit(f"{args.run_dir}: no NAME.xdmf (regenerate it: jaxsph convert {args.run_dir} "
                         f"{args.run_dir}/NAME.xdmf)")
    try:
        import paraview
    except ImportError:
        paraview = None
    if paraview is None:
        print(render(paths[0], args.out, args.slab, args.times.split(",")), "(meshio + matplotlib)")
    else:
        print(render_paraview(paths[0], args.out), f"(ParaView {getattr(paraview, '__version__', '')})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
