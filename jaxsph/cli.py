"""The ``jaxsph`` command line.

    jaxsph verify sod   --out DIR [--dx 0.0125] [--integrator NAME] [--float32]
    jaxsph verify sedov --out DIR [--n 32]      [--integrator NAME] [--float32]
    jaxsph verify rod      --out DIR [--n 40]           elastic P-wave speed in a bar
    jaxsph verify rotation --out DIR [--turns 2]        spinning elastic sphere
    jaxsph verify rings    --out DIR [--dx 0.1] [--t-end 180] [--slab]   colliding rubber rings (2-D)
    jaxsph verify bar      --out DIR                    brittle bar pulled apart (fracture)
    jaxsph run CONFIG.toml --out DIR           an impact (fragmentation phase) from a config
    jaxsph run --preset seed-1km --out DIR [--particles N] [--analyze]
    jaxsph run --resume DIR [CONFIG.toml]      continue a run from its last snapshot
    jaxsph preset seed-1km > my.toml           a preset as a complete, commented config
    jaxsph reaccumulate FILE.ss --out DIR      the N-body phase from a pkdgrav .ss file (or NAME.handoff.h5)
    jaxsph convert IN OUT                      HDF5 <-> pkdgrav .ss <-> CSV; DIR DIR/NAME.xdmf rewrites the XDMF
    jaxsph analyze DIR [--time T]              fragments.csv, summary.json and PNG figures
    jaxsph calibrate CONFIG.toml --out DIR     fit parameters to reference observables (optax)
    jaxsph calibrate --resume DIR              continue an interrupted calibration
    jaxsph ensemble --preset seed-1km --particles 2000 --angles 15,45,75 --seeds 3 --out DIR   whole impacts
    jaxsph ensemble --resume DIR               continue a sweep: only its unfinished members run
    jaxsph ensemble --preset seed-1km --particles 500 --angles 15,30,45 --phase experiment --end-time 0.1 --out DIR
    jaxsph qstar --material basalt --radii 0.1,10,1000 --speeds 5000 --out DIR   Q*_D by bisection
    jaxsph materials            list the material library (SI units, sources)
    jaxsph --version

Compiled programs are kept in ~/.cache/jaxsph/xla (``JAXSPH_CACHE_DIR`` elsewhere, ``off`` for none), so
a second run of the same preset and size starts without recompiling (jaxsph.compile_cache).
"""

from __future__ import annotations

import argparse
import json
import sys

from jaxsph import __version__, compile_cache

def _verify(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    from jaxsph import verify
    from jaxsph.verify import verdicts

    print(f"jaxsph {__version__}: verification problem '{args.problem}', "
          f"{'float32' if args.float32 else 'float64'}, integrator {args.integrator}", file=sys.stderr)
    show = not args.quiet
    if args.problem == "sod":
        dx = args.dx or verdicts.SOD_DX
        r = verify.run_sod(dx, args.out, args.integrator, progress=show)
        ok, lines = verdicts.sod(r, dx)
    elif args.problem == "sedov":
        r = verify.run_sedov(args.n or 32, args.out, args.integrator, progress=show)
        ok, lines = verdicts.sedov(r)
    elif args.problem == "rod":
        r = verify.run_rod(args.n or 40, args.out, args.integrator, progress=show)
        ok, lines = verdicts.rod(r)
    elif args.problem == "rotation":
        turns = args.turns or 2.0
        r = verify.run_rotation(turns, args.out, args.integrator, progress=show)
        ok, lines = verdicts.rotation(r, turns)
    elif args.problem == "bar":
        r = verify.run_bar(args.out, args.integrator, progress=show)
        ok, lines = verdicts.bar(r)
    else:
        r = verify.run_rings(args.dx or 0.1, args.t_end or 180.0, args.out, args.integrator, progress=show,
                             dim=3 if args.slab else 2)
        ok, lines = verdicts.rings(r)
    print("\n".join(lines))
    if args.out:
        print(f"  snapshots: {', '.join(r['snapshots'])}")
        print(f"  figure and figures as JSON in {args.out}")
    return 0 if ok else 1


def _materials(args) -> int:
    from jaxsph.materials.library import library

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
                print(f"  {group}: " + ", ".join(f"{k} = {v}" for k, v in entry[group].items() if k != "sets"))
        for set_name, ws in entry.get("fracture", {}).get("sets", {}).items():
            print(f"    Weibull set {set_name!r}: k = {ws['weibull_k']:g} m^-3, m = {ws['weibull_m']:g}; {ws['fit']}")
        print(f"  source: {entry['source']}")
    return 0


def _run(args) -> int:
    from jaxsph.impact import config, runner

    if args.resume:
        if args.preset or args.particles or args.out:
            raise config.ConfigError("--resume DIR takes no --preset, --particles or --out (the run's own "
                                     "config.toml is used; a CONFIG given beside it must be the same)")
        cfg = config.load(args.config)[0] if args.config else None
        result = runner.run(cfg, None, args.resume, resume=True, progress=not args.quiet)
    else:
        if not args.out:
            raise config.ConfigError("give --out DIR")
        cfg, text = _config_text(args)
        result = runner.run(cfg, text, args.out, progress=not args.quiet)
    out = {"out": result["out"], "t": result["t"], "steps": result["steps"], "stop": result["stop"],
           "snapshots": len(result["snapshots"])}
    if args.analyze:
        from jaxsph.impact.model import run_inputs
        from jaxsph.post import analysis

        summary = analysis.analyze_run(result["out"], **run_inputs(result["out"]))
        out.update({k: summary[k] for k in ("n_fragments", "largest_remnant_fof_fraction", "bound_mass_fraction",
                                            "mass_fraction_above_v_esc", "Q_over_QstarD", "M_LR_ls2012")
                    if k in summary})
        out["analysis"] = "fragments.csv, summary.json, sfd.png, velocities.png, damage.png, conservation.png"
    print(json.dumps(out, indent=2))
    return 0


def _config_text(args) -> tuple[dict, str]:
    from jaxsph.impact import config

    if bool(args.preset) == bool(args.config):
        raise config.ConfigError("give either CONFIG.toml or --preset NAME")
    if args.preset:
        text = config.preset_text(args.preset, args.particles)
    else:
        if args.particles:
            raise config.ConfigError("--particles applies to --preset; edit the config's [[bodies]] instead")
        with open(args.config, encoding="utf-8") as f:
            text = f.read()
    try:
        return config.loads(text), text
    except config.ConfigError as e:
        raise config.ConfigError(f"{args.config or args.preset}: {e}") from None


def _impact(args) -> int:
    from jaxsph.impact import config, pipeline

    if not args.out:
        raise config.ConfigError("give --out DIR")
    cfg, text = _config_text(args)
    cfg = config.with_nbody_end_time(cfg, args.end_time)
    out = pipeline.impact(cfg, text, args.out, progress=not args.quiet)
    keep = ("M_LR_over_M_tot", "M_LF_over_M_tot", "bodies", "Q_over_QstarD", "M_LR_ls2012", "handoff_time_s",
            "sph_wall_s", "nbody_wall_s", "total_wall_s")
    print(json.dumps({"out": args.out, **{k: out[k] for k in keep if k in out},
                      "figures": "sfd_final.png, velocities_final.png, remnant_law.png (and the fragmentation "
                                 "phase's sfd.png, velocities.png, damage.png, conservation.png)"}, indent=2,
                     default=float))
    return 0


def _reaccumulate(args) -> int:
    from jaxsph.impact import config, pipeline

    cfg, text = (config.load(args.config) if args.config else (None, None))
    out = pipeline.reaccumulate_file(args.snapshot, args.out, cfg, text, progress=not args.quiet,
                                     end_time=args.end_time)
    print(json.dumps(out, indent=2, default=float))
    return 0


def _convert(args) -> int:
    from jaxsph.formats import convert

    print(json.dumps(convert.convert(args.input, args.output, overwrite=args.force), indent=2, default=float))
    return 0


def _preset(args) -> int:
    from jaxsph.impact import config

    sys.stdout.write(config.preset_text(args.name, args.particles))
    return 0


def _analyze(args) -> int:
    from jaxsph.impact.model import run_inputs
    from jaxsph.post import analysis

    summary = analysis.analyze_run(args.dir, **run_inputs(args.dir), time=args.time, link=args.link,
                                   damage_threshold=args.damage_threshold,
                                   plots=not args.no_plots)
    print(json.dumps(summary, indent=2, default=float))
    return 0


def _calibrate(args) -> int:
    from jaxsph.fit import calibrate
    from jaxsph.impact import config

    if args.resume:
        cfg = calibrate.load(args.config)[0] if args.config else None
        text = calibrate.load(args.config)[1] if args.config else None
        res = calibrate.calibrate(cfg, text, args.resume, resume=True, progress=not args.quiet)
    else:
        if not (args.config and args.out):
            raise config.ConfigError("give CONFIG.toml and --out DIR (or --resume DIR)")
        cfg, text = calibrate.load(args.config)
        res = calibrate.calibrate(cfg, text, args.out, progress=not args.quiet)
    print(json.dumps({"out": args.out or args.resume, "stop": res["stop"], "iterations": res["iterations"],
                      "best_loss": res["best_loss"], "parameters": res["params"], "truth": res["truth"],
                      "files": "trajectory.csv, result.json, " + ("law_reference.csv" if "law" in res else
                                                                   "reference.csv")
                               + ", checkpoint.eqx, loss.png, parameters.png, fit.png"}, indent=2, default=float))
    return 0


DEFAULT_ANGLES = "0,15,30,45,60,75"  # deg; jaxsph ensemble's angles when none are given


def _ensemble(args) -> int:
    from jaxsph.impact import config, sweep

    _join_processes(args)
    if args.resume:
        given = [f for f, v in (("CONFIG", args.config), ("--preset", args.preset), ("--out", args.out),
                                ("--particles", args.particles), ("--speeds", args.speeds), ("--seeds", args.seeds),
                                ("--end-time", args.end_time), ("--nbody-end-time", args.nbody_end_time),
                                ("--sfd-diameters", args.sfd_diameters), ("--angles", args.angles),
                                ("--phase", args.phase), ("--devices", args.devices)) if v is not None]
        if given:
            raise config.ConfigError(f"--resume DIR takes no {', '.join(given)}: the sweep's own config.toml and "
                                     f"sweep.json define it")
        res = sweep.resume(args.resume, progress=not args.quiet, batch=_batch(args.batch))
        out = args.resume
    else:
        if not args.out:
            raise config.ConfigError("give --out DIR (or --resume DIR)")
        cfg, text = _config_text(args)
        angles = _floats(args.angles or DEFAULT_ANGLES, "--angles")
        speeds = _floats(args.speeds, "--speeds") if args.speeds else None
        phase = args.phase or "all"
        if phase == "experiment":
            return _ensemble_experiment(args, cfg, angles, speeds)
        if args.end_time is not None or args.devices is not None:
            raise config.ConfigError("--end-time and --devices apply to --phase experiment; members of --phase "
                                     f"{phase} end at their own auto end (set [run] end_time in the config)")
        diameters = _floats(args.sfd_diameters, "--sfd-diameters") if args.sfd_diameters else None
        res = sweep.sweep(text, args.out, angles=angles, speeds=speeds,
                          seeds=1 if args.seeds is None else args.seeds, phase=phase, diameters=diameters,
                          nbody_end_time=args.nbody_end_time, progress=not args.quiet, batch=_batch(args.batch))
        out = args.out
    print(json.dumps({"out": out, "members": len(res["rows"]), "wall_s": res["wall_s"],
                      "files": "ensemble.csv, ensemble.json, ensemble.png, sfds.png, members/NNN/"}, indent=2))
    return 0


def _batch(value: str | None):
    """--batch: None or "auto", else the members per lockstep batch."""
    from jaxsph.impact import config

    if value is None or value == "auto":
        return value
    try:
        return int(value)
    except ValueError:
        raise config.ConfigError(f"--batch = {value!r}: give the members per lockstep batch, an integer >= 1, "
                                 f"or auto") from None


def _join_processes(args) -> None:
    """``jax.distributed.initialize`` before anything starts a JAX backend: with --distributed alone from
    the environment (SLURM, Open MPI), else from --coordinator, --num-processes and --process-id."""
    from jaxsph.impact import config

    given = {"--coordinator": args.coordinator, "--num-processes": args.num_processes,
             "--process-id": args.process_id}
    if not args.distributed and all(v is None for v in given.values()):
        return
    import jax

    if any(v is not None for v in given.values()):
        missing = [k for k, v in given.items() if v is None]
        if missing:
            raise config.ConfigError(f"{', '.join(missing)}: give --coordinator HOST:PORT, --num-processes N and "
                                     f"--process-id I together (or --distributed alone on SLURM / Open MPI)")
        if not 0 <= args.process_id < args.num_processes:
            raise config.ConfigError(f"--process-id = {args.process_id}: must lie in [0, --num-processes = "
                                     f"{args.num_processes})")
        jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                                   process_id=args.process_id)
    else:
        jax.distributed.initialize()


def _ensemble_experiment(args, cfg, angles, speeds) -> int:
    from jaxsph.impact import config
    from jaxsph.fit import ensemble

    if args.end_time is None:
        raise config.ConfigError("--phase experiment: give --end-time T (the fixed simulated time of every member)")
    if args.seeds not in (None, 1) or args.nbody_end_time is not None or args.sfd_diameters or args.batch:
        raise config.ConfigError("--seeds, --nbody-end-time, --sfd-diameters and --batch apply to --phase all or sph "
                                 "(the experiment is one vmapped batch already)")
    res = ensemble.sweep(cfg, args.out, angles=angles, speeds=speeds, end_time=args.end_time,
                         devices=args.devices, progress=not args.quiet)
    print(json.dumps({"out": args.out, "members": len(res["rows"]), "devices": res["devices"],
                      "wall_s": res["wall_s"], "files": "ensemble.csv, ensemble.json, ensemble.png"}, indent=2))
    return 0


QSTAR_DEFAULTS = {"material": "basalt", "radii": "0.01,0.1,1,10,100,1000,10000", "speeds": "5000", "angle": 45.0,
                  "particles": 2000, "projectile_particles": 30, "bracket": "0.3,3", "iterations": 4, "seed": 0}


def _qstar(args) -> int:
    import logging

    import jax

    from jaxsph.impact import config
    from jaxsph.fit import qstar

    _join_processes(args)
    jax.config.update("jax_enable_x64", True)
    if not args.quiet:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    if args.resume:
        given = [f"--{k.replace('_', '-')}" for k in (*QSTAR_DEFAULTS, "trials_per_round", "out")
                 if getattr(args, k) is not None]
        if given:
            raise config.ConfigError(f"--resume DIR takes no {', '.join(given)}: the search's own request.json "
                                     f"defines it")
        res = qstar.resume(args.resume, batch=_batch(args.batch))
    else:
        if not args.out:
            raise config.ConfigError("give --out DIR (or --resume DIR)")
        a = {k: d if getattr(args, k) is None else getattr(args, k) for k, d in QSTAR_DEFAULTS.items()}
        radii, speeds = _floats(a["radii"], "--radii"), _floats(a["speeds"], "--speeds")
        bracket = _floats(a["bracket"], "--bracket")
        if len(bracket) != 2:
            raise config.ConfigError(f"--bracket = {a['bracket']!r}: give two numbers q_lo,q_hi")
        res = qstar.sweep(a["material"], radii, speeds, args.out, angle=a["angle"], particles=a["particles"],
                          projectile_particles=a["projectile_particles"], bracket=bracket,
                          iterations=a["iterations"], seed=a["seed"], trials_per_round=args.trials_per_round,
                          batch=_batch(args.batch))
    print(json.dumps([{k: r[k] for k in ("radius_m", "speed_m_s", "regime", "QstarD_J_per_kg", "QstarD_ba99_J_per_kg",
                                         "ratio_to_ba99")} for r in res], indent=2))
    return 0


def _floats(text: str, flag: str) -> list[float]:
    from jaxsph.impact import config

    try:
        vals = [float(a) for a in text.split(",") if a.strip()]
    except ValueError:
        raise config.ConfigError(f"{flag} = {text!r}: give comma-separated numbers, e.g. 15,30,45") from None
    if not vals:
        raise config.ConfigError(f"{flag}: give at least one value")
    return vals


def _distributed_flags(parser, split: str) -> None:
    parser.add_argument("--distributed", action="store_true",
                        help="one process of a jax.distributed run (SLURM / Open MPI: rank and coordinator from "
                             f"the environment); {split}, DIR must be on a shared file system")
    parser.add_argument("--coordinator", metavar="HOST:PORT",
                        help="jax.distributed coordinator (process 0's address)")
    parser.add_argument("--num-processes", type=int, dest="num_processes",
                        help="jax.distributed: number of processes")
    parser.add_argument("--process-id", type=int, dest="process_id", help="jax.distributed: this process's rank")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="jaxsph", description="Differentiable SPH for solid-body collisions.",
                                 epilog="Compiled programs are cached in ~/.cache/jaxsph/xla (JAXSPH_CACHE_DIR=PATH or off).")
    ap.add_argument("--version", action="version", version=f"jaxsph {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    v = sub.add_parser("verify", help="run a verification problem against its exact solution")
    v.add_argument("problem", choices=["sod", "sedov", "rod", "rotation", "rings", "bar"])
    v.add_argument("--out", metavar="DIR", help="write HDF5 snapshots, a PNG figure and a JSON summary here")
    v.add_argument("--dx", type=float, help="Sod: left-state particle spacing (default 1/80; 1/(2k)); "
                   "rings: lattice spacing (default 0.1)")
    v.add_argument("--n", type=int, help="Sedov: particles per axis (default 32); rod: per wavelength (40)")
    v.add_argument("--turns", type=float, help="rotation: number of turns (default 2)")
    v.add_argument("--t-end", type=float, dest="t_end", help="rings: end time (default 180)")
    v.add_argument("--slab", action="store_true", help="rings: run as a z-periodic 3-D slab instead of 2-D")
    v.add_argument("--integrator", default="predictor_corrector",
                   help="euler, predictor_corrector, leapfrog, heun, bosh3, tsit5, dopri5")
    v.add_argument("--float32", action="store_true", help="single precision (default float64)")
    v.add_argument("--quiet", action="store_true", help="no progress lines")
    v.set_defaults(func=_verify)

    r = sub.add_parser("run", help="run an impact's fragmentation phase (config file or preset)")
    r.add_argument("config", nargs="?", help="CONFIG.toml (see `jaxsph preset seed-1km`)")
    r.add_argument("--out", metavar="DIR", help="output directory (must not hold another run)")
    r.add_argument("--preset", help="built-in scenario instead of a config (seed-1km)")
    r.add_argument("--particles", type=int, help="with --preset: particles in the target (default 20000)")
    r.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last snapshot")
    r.add_argument("--quiet", action="store_true", help="no progress lines on stderr (the log file still gets them)")
    r.add_argument("--analyze", action="store_true", help="afterwards run `jaxsph analyze` on the output directory")
    r.set_defaults(func=_run)

    im = sub.add_parser("impact", help="the whole chain: fragmentation, handoff, reaccumulation (N-body), analysis")
    im.add_argument("config", nargs="?", help="CONFIG.toml (see `jaxsph preset seed-1km`)")
    im.add_argument("--out", metavar="DIR", help="output directory (must not hold another run)")
    im.add_argument("--preset", help="built-in scenario instead of a config: seed-1km, qstar-1km, seed-100km")
    im.add_argument("--particles", type=int, help="with --preset: particles in the target (default 20000)")
    im.add_argument("--nbody-end-time", type=float, dest="end_time",
                    help="override [reaccumulation] end_time [s after the handoff]")
    im.add_argument("--quiet", action="store_true", help="no progress lines on stderr (run.log still gets them)")
    im.set_defaults(func=_impact)

    ra = sub.add_parser("reaccumulate", help="the N-body phase alone from a handoff (sphere) snapshot or a pkdgrav "
                                             ".ss file")
    ra.add_argument("snapshot", help="NAME.handoff.h5 (or any sphere snapshot), or FILE.ss (pkdgrav)")
    ra.add_argument("--out", metavar="DIR", required=True, help="new output directory")
    ra.add_argument("--config", help="CONFIG.toml whose [run] and [reaccumulation] to use (default: the snapshot's "
                                     "own; for a .ss file, the defaults)")
    ra.add_argument("--nbody-end-time", type=float, dest="end_time",
                    help="length of the N-body phase [s] (default: the config's reaccumulation.end_time)")
    ra.add_argument("--quiet", action="store_true")
    ra.set_defaults(func=_reaccumulate)

    cv = sub.add_parser("convert", help="between jaxsph HDF5, pkdgrav .ss and CSV; DIR DIR/NAME.xdmf rewrites a "
                                        "run's XDMF",
                        description="IN -> OUT by their kinds: particle snapshot -> .csv; sphere snapshot (handoff, "
                                    "N-body) -> .ss/.csv; .ss -> .h5/.csv; sphere .csv -> .h5/.ss; particle .csv -> "
                                    ".h5; run directory -> DIR/NAME.xdmf.  SI units except .ss (pkdgrav's G = 1: AU, "
                                    "solar mass, yr/2pi).  README.md, \"Formats\".")
    cv.add_argument("input", help="a .h5 snapshot, a .ss file, a .csv table or a run directory")
    cv.add_argument("output", help="the file to write (.csv, .ss, .h5, or DIR/NAME.xdmf)")
    cv.add_argument("--force", action="store_true", help="overwrite OUTPUT if it exists")
    cv.set_defaults(func=_convert)

    pr = sub.add_parser("preset", help="print a preset as a complete, commented TOML config")
    pr.add_argument("name", help="seed-1km, qstar-1km or seed-100km")
    pr.add_argument("--particles", type=int, help="particles in the target")
    pr.set_defaults(func=_preset)

    an = sub.add_parser("analyze", help="fragments, size-frequency distribution and velocity histograms of a run")
    an.add_argument("dir", help="run directory")
    an.add_argument("--time", type=float, help="analyse the snapshot nearest this time [s] (default: the last)")
    an.add_argument("--link", type=float, default=1.0, help="friends-of-friends link in units of h_i + h_j "
                    "(default 1: the kernel support)")
    an.add_argument("--damage-threshold", type=float, dest="damage_threshold",
                    help="damage-aware: only particles with D below this link")
    an.add_argument("--no-plots", action="store_true", dest="no_plots")
    an.set_defaults(func=_analyze)

    ca = sub.add_parser("calibrate", help="fit material/impact parameters to reference observables (optax)",
                        description="Fit material/impact parameters with optax against a twin experiment, a "
                                    "reference.csv, or a published remnant law over an ensemble of impacts "
                                    "(calibration/twin-weibull.toml, calibration/ls2012-strength.toml); reverse-"
                                    "mode or smoothed gradients. Schema: jaxsph.fit.calibrate.")
    ca.add_argument("config", nargs="?", help="a calibration config (see calibration/*.toml)")
    ca.add_argument("--out", help="output directory (trajectory, checkpoint, result, figures)")
    ca.add_argument("--resume", metavar="DIR", help="continue an interrupted calibration from its checkpoint")
    ca.add_argument("--quiet", action="store_true")
    ca.set_defaults(func=_calibrate)

    en = sub.add_parser(
        "ensemble", help="a sweep of whole impacts over angle x speed x flaw seed (fragmentation, handoff, N-body), "
                         "resumable member by member; or the differentiable experiment's vmapped batch",
        description="Every member (angle x speed x flaw seed) runs the chain of `jaxsph impact` (--phase all) or "
                    "its fragmentation phase (--phase sph) in DIR/members/NNN/, one after the other or, with --batch "
                    "(the default on a GPU), their fragmentation phases in lockstep batches; "
                    "DIR/ensemble.csv, ensemble.json, ensemble.png, sfds.png summarise them "
                    "(jaxsph.impact.sweep). --phase experiment runs instead the fixed-step differentiable "
                    "experiment of `calibrate` as one vmapped batch to --end-time, sharded over devices "
                    "(jaxsph.fit.ensemble).")
    en.add_argument("config", nargs="?", help="run config (TOML)")
    en.add_argument("--preset", help="a built-in preset instead of a config")
    en.add_argument("--particles", type=int, help="with --preset: target particle count")
    en.add_argument("--angles", help=f"impact angles [deg], comma-separated (default {DEFAULT_ANGLES})")
    en.add_argument("--speeds", help="impact speeds [m/s], comma-separated (default: the config's); the sweep "
                                     "is every angle x speed x seed")
    en.add_argument("--seeds", type=int, help="number of flaw realisations per (angle, speed): seeds run.seed, "
                                              "run.seed + 1, ... (default 1)")
    en.add_argument("--phase", choices=["all", "sph", "experiment"],
                    help="all: the whole chain (default); sph: the fragmentation phase to its auto end; "
                         "experiment: the vmapped differentiable experiment to --end-time")
    en.add_argument("--nbody-end-time", type=float, dest="nbody_end_time",
                    help="--phase all: override [reaccumulation] end_time [s after the handoff]")
    en.add_argument("--sfd-diameters", dest="sfd_diameters",
                    help="diameters D [m] of the N(>D) columns, comma-separated (default 5, 10, 20 %% of the "
                         "target's diameter)")
    en.add_argument("--end-time", type=float, help="--phase experiment: simulated time of every member [s]")
    en.add_argument("--devices", type=int, help="--phase experiment: shard over this many devices (default: all)")
    en.add_argument("--batch", help="--phase all or sph: members whose fragmentation phases step together in one "
                                    "lockstep batch (engine.Lockstep, sharded over the process's devices); "
                                    "auto (default): 1, one after the other, on a CPU, where a batch is slower, "
                                    "and every member of the process on a GPU; may differ on --resume")
    en.add_argument("--out", help="output directory (new or empty)")
    en.add_argument("--resume", metavar="DIR", help="continue the sweep in DIR: only unfinished members run")
    _distributed_flags(en, "members are split over the processes")
    en.add_argument("--quiet", action="store_true")
    en.set_defaults(func=_ensemble)

    qs = sub.add_parser("qstar", help="Q*_D (M_LR/M_tot = 0.5) by bisection over the projectile size, against "
                                      "Benz & Asphaug 1999", description="Q*_D by bisection (jaxsph.fit.qstar): strength "
                                      "regime by the largest intact fragment, gravity regime by the bound mass. "
                                      "Each round of trials is a sweep of whole impacts (DIR/vV_RR/roundNN/, "
                                      "the layout of `jaxsph ensemble`); --resume DIR continues a killed search.")
    d = QSTAR_DEFAULTS
    qs.add_argument("--material", help=f"library material with a BA99 law (basalt, ice; default {d['material']})")
    qs.add_argument("--radii", help=f"target radii [m], comma-separated (default {d['radii']})")
    qs.add_argument("--speeds", help=f"impact speeds [m/s], comma-separated (default {d['speeds']})")
    qs.add_argument("--angle", type=float, help=f"impact angle [deg] (default {d['angle']:g}, as BA99)")
    qs.add_argument("--particles", type=int, help=f"target particles per trial (default {d['particles']})")
    qs.add_argument("--projectile-particles", type=int, dest="projectile_particles",
                    help=f"projectile particles per trial (default {d['projectile_particles']})")
    qs.add_argument("--bracket", help=f"q_lo,q_hi: the bracket of Q / Q*_D,BA99 (default {d['bracket']})")
    qs.add_argument("--iterations", type=int, help=f"rounds after the two bracket ends (default {d['iterations']})")
    qs.add_argument("--trials-per-round", type=int, dest="trials_per_round",
                    help="trials per round, equally spaced in ln q inside the bracket (default: the number of "
                         "jax.distributed processes, so 1, bisection, in one process)")
    qs.add_argument("--seed", type=int, help=f"flaw and lattice seed (default {d['seed']})")
    qs.add_argument("--batch", help="trials of a round (on one process) whose fragmentation phases step together "
                                    "in one lockstep batch, as jaxsph ensemble --batch; auto (default): one after "
                                    "the other on a CPU, all on a GPU; may differ on --resume")
    qs.add_argument("--out", help="output directory (new or empty)")
    qs.add_argument("--resume", metavar="DIR", help="continue the search in DIR: finished trials are read back")
    _distributed_flags(qs, "each round's trials are split over the processes")
    qs.add_argument("--quiet", action="store_true")
    qs.set_defaults(func=_qstar)

    m = sub.add_parser("materials", help="list the material library")
    m.add_argument("--json", action="store_true")
    m.set_defaults(func=_materials)
    return ap


def main(argv=None) -> int:
    from jaxsph.fit.calibrate import CalibrationError
    from jaxsph.impact.runner import RunError
    from jaxsph.sph.simulate import SimulationError

    args = build_parser().parse_args(argv)
    compile_cache.enable()
    try:
        return args.func(args)
    except (ValueError, OSError, RunError, SimulationError, CalibrationError) as exc:
        print(f"jaxsph: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
