"""The seed case's early outcome, for measuring what one change of the physics moves.

Runs the seed preset (``jaxsph run``'s engine) at a given particle count to ``--end-time``
(default 0.25 s, the end of crack growth in the seed case) and prints one JSON line:

* ``bound_mass_fraction``: Benz & Asphaug's iterated gravitationally bound mass around the
  largest friends-of-friends body, over the total mass (the M_LR estimate of the
  fragmentation phase, ``jaxsph analyze``);
* ``median_ejecta_speed_m_s``: median speed, relative to the bound clump, of the particles
  outside it;
* ``mean_damage``: mass-weighted mean D;
* ``steps``, ``wall_s``.

Used to re-measure each defect fix of issue 14 on the same case: run it once per commit
(``PYTHONPATH=<worktree of that commit> python benchmarks/defect_effects.py``), same
arguments, and compare.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

import jax
import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=2000)
    ap.add_argument("--end-time", type=float, default=0.25)
    ap.add_argument("--preset", default="seed-1km")
    ap.add_argument("--label", default="")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    import jaxsph
    from jaxsph.post import analysis, fragments
    from jaxsph import io
    from jaxsph.impact import config, runner
    from jaxsph.impact import model as impact_model

    raw = config.preset(args.preset, args.particles)
    raw["run"].update({"end_time": args.end_time, "output_interval": args.end_time})
    cfg = config.validate(raw)
    text = config.to_text(raw)
    with tempfile.TemporaryDirectory() as out:
        wall = time.perf_counter()
        res = runner.run(cfg, text, out, progress=False)
        wall = time.perf_counter() - wall
        last = io.snapshots(out)[-1]
        a = analysis.analyze_snapshot(last, **impact_model.snapshot_inputs(last))
    st = a["state"]
    act = st["active"]
    m = st["m"][act]
    D = st["damage"][act] if st["damage"] is not None else np.zeros_like(m)
    total = m.sum()
    x, v = st["x"][act], st["v"][act]
    bound, _, _ = fragments.bound_mass(x, v, m, a["labels"][act] == 0)
    speeds = a["particle_speeds"]
    ejecta = ~np.asarray(bound, bool)
    out = {"label": args.label, "version": jaxsph.__version__, "particles": int(act.sum()), "t": a["time"],
           "bound_mass_fraction": a["bound_mass_fraction"],
           "median_ejecta_speed_m_s": float(np.median(speeds[ejecta])) if ejecta.any() else float("nan"),
           "mean_damage": float(np.sum(m * D) / total), "steps": int(res.get("steps", -1)), "wall_s": wall}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
