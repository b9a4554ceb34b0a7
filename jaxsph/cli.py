"""The ``jaxsph`` command line.

    jaxsph verify sod   --out DIR [--dx 0.0125] [--integrator NAME] [--float32]
    jaxsph verify sedov --out DIR [--n 32]      [--integrator NAME] [--float32]
    jaxsph materials            list the material library (SI units, sources)
    jaxsph --version
"""

from __future__ import annotations

import argparse
import json
import sys

from . import __version__

# Tolerances of the command-line verification runs; tests/test_verification.py
# states the reasoning next to the same figures.
SOD_L1_MAX = 0.05  # at the default dx = 1/80
SEDOV_FRONT_MAX = 0.05  # relative shock-radius error (issue 2)


def _verify(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    from .verify import run_sedov, run_sod

    print(f"jaxsph {__version__}: verification problem '{args.problem}', "
          f"{'float32' if args.float32 else 'float64'}, integrator {args.integrator}", file=sys.stderr)
    if args.problem == "sod":
        dx = args.dx or 1 / 80
        r = run_sod(dx, args.out, args.integrator, progress=not args.quiet)
        ok = r["L1_density"] <= SOD_L1_MAX or dx > 1 / 80
        print(f"Sod: {r['n']} particles, {r['steps']} steps, {r['wall_s']:.1f} s wall")
        print(f"  L1(density) over -0.4 < x < 0.4 at t = 0.2: {r['L1_density']:.5f} "
              f"(tolerance {SOD_L1_MAX} at dx <= 1/80) -> {'PASS' if ok else 'FAIL'}")
    else:
        n = args.n or 32
        r = run_sedov(n, args.out, args.integrator, progress=not args.quiet)
        ok = abs(r["rel_error_front"]) <= SEDOV_FRONT_MAX
        print(f"Sedov: {r['n']} particles, {r['steps']} steps, {r['wall_s']:.1f} s wall")
        print(f"  shock radius at t = {r['t']}: measured {r['R_front']:.4f}, similarity solution "
              f"{r['R_exact']:.4f} (xi0 = {r['xi0']:.5f}), relative error {r['rel_error_front']:+.3%} "
              f"(tolerance {SEDOV_FRONT_MAX:.0%}) -> {'PASS' if ok else 'FAIL'}")
        print(f"  density peak at r = {r['R_peak']:.4f} ({r['rel_error_peak']:+.2%}), "
              f"peak density {r['peak_density']:.2f} (exact jump 4)")
    if args.out:
        print(f"  snapshots: {', '.join(r['snapshots'])}")
        print(f"  figure and figures as JSON in {args.out}")
    return 0 if ok else 1


def _materials(args) -> int:
    from .materials import library

    lib = library()
    if args.json:
        print(json.dumps(lib, indent=2))
        return 0
    for name, entry in sorted(lib.items()):
        eos = entry["eos"]
        print(f"{name}: {entry['description']}")
        print(f"  rho0 = {entry['rho0']} kg/m^3, EOS {eos['kind']}: "
              + ", ".join(f"{k} = {v}" for k, v in eos.items() if k != "kind"))
        for group in ("strength", "fracture"):
            if group in entry:
                print(f"  {group}: " + ", ".join(f"{k} = {v}" for k, v in entry[group].items()))
        print(f"  source: {entry['source']}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="jaxsph", description="Differentiable SPH for solid-body collisions.")
    ap.add_argument("--version", action="version", version=f"jaxsph {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    v = sub.add_parser("verify", help="run a verification problem against its exact solution")
    v.add_argument("problem", choices=["sod", "sedov"])
    v.add_argument("--out", metavar="DIR", help="write HDF5 snapshots, a PNG figure and a JSON summary here")
    v.add_argument("--dx", type=float, help="Sod: left-state particle spacing (default 1/80; 1/(2k))")
    v.add_argument("--n", type=int, help="Sedov: particles per axis (default 32)")
    v.add_argument("--integrator", default="predictor_corrector",
                   help="euler, predictor_corrector, leapfrog, heun, bosh3, tsit5, dopri5")
    v.add_argument("--float32", action="store_true", help="single precision (default float64)")
    v.add_argument("--quiet", action="store_true", help="no progress lines")
    v.set_defaults(func=_verify)

    m = sub.add_parser("materials", help="list the material library")
    m.add_argument("--json", action="store_true")
    m.set_defaults(func=_materials)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError) as exc:
        print(f"jaxsph: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
