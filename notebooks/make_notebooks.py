"""Build the tutorial notebooks of jaxsph from this script (the single source of truth).

    python notebooks/make_notebooks.py            # writes notebooks/*.ipynb
    python notebooks/make_notebooks.py OUT_DIR    # writes them into OUT_DIR instead

The notebooks are written with nbformat, without outputs or execution counts and with
fixed cell ids, so running this script twice gives byte-identical files and a diff of a
notebook in git is a diff of its source.  Edit the cells here, never the .ipynb files;
``tests/test_notebooks.py`` checks that the committed files match this script and
executes each notebook (slow tests).

Every notebook runs on 2 CPU cores in about 1-4 minutes (most of it XLA compilation),
works in SI units and enables float64 before anything else touches JAX.
"""

from __future__ import annotations

import os
import sys
import textwrap

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = os.path.dirname(os.path.abspath(__file__))


def _cells(prefix: str, items: list[tuple[str, str]]) -> list:
    cells = []
    for i, (kind, src) in enumerate(items):
        src = textwrap.dedent(src).strip("\n")
        cell = new_markdown_cell(src) if kind == "md" else new_code_cell(src)
        cell["id"] = f"{prefix}-{i:02d}"  # fixed ids: reproducible files
        cells.append(cell)
    return cells


def _notebook(prefix: str, items: list[tuple[str, str]]):
    nb = new_notebook(cells=_cells(prefix, items))
    nb.metadata = {
        "kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
        "language_info": {"name": "python"},
    }
    return nb


def md(s: str) -> tuple[str, str]:
    return ("md", s)


def code(s: str) -> tuple[str, str]:
    return ("code", s)


# --------------------------------------------------------------------------------------------
# 01: the seed case, step by step
# --------------------------------------------------------------------------------------------

SEED = [
    md(r"""
    # The seed case, step by step

    This notebook walks through one impact run of jaxsph from the configuration to the fragment
    analysis: the *seed case*, a basalt target of diameter 1 km hit by a basalt projectile of
    diameter 74 m at 5 km/s and 45° from the surface normal, an energy of about ten times the
    catastrophic-disruption threshold (Q/Q*_D ≈ 9.8).

    It does so at a deliberately tiny resolution, 500 target particles, over the first 0.3 s
    only, so that the whole notebook runs in about a minute on two CPU cores. The numbers are
    therefore an illustration of the pipeline, not converged physics: the full fragmentation
    phase of the seed case (20 000 particles, 1.25 s) is `jaxsph impact` / `jaxsph run` with the
    preset as it is (several minutes), and convergence needs more particles still.

    What you will see:

    1. a run configuration (TOML text, SI units) built from the `seed-1km` preset,
    2. the energetics the run reports before it starts (Q, Q*_D, escape speed, crossing time),
    3. the run itself (`runner.run`): snapshots, diagnostics, conservation,
    4. the analysis (`analysis.analyze_run`): fragments, bound mass, figures,
    5. our own plots from the snapshots: damage in a slice, the size-frequency distribution
       (SFD) and the speeds.

    Units are SI throughout: m, kg, s, m/s, Pa, J/kg.
    """),
    code(r"""
    import jax

    # float64 first, before any array exists: damage starts from tiny values and the energy
    # budget is compared to ~1e-4 below, which float32 round-off would blur.
    jax.config.update("jax_enable_x64", True)

    import json
    import pathlib
    import shutil
    import time

    import matplotlib.pyplot as plt
    import numpy as np
    from IPython.display import Image, display

    from jaxsph import analysis, config, fragments, io, runner
    """),
    md(r"""
    ## 1. The configuration

    A run is described by a TOML configuration; `config.preset` returns the seed case as a plain
    (not yet validated) dict, and `particles=` overrides the target's particle count. The
    projectile gets the target's lattice spacing: at 500 target particles that spacing is about
    114 m, more than the projectile's diameter, so the projectile is **a single particle** here.
    Its mass is still right (the particle carries the projectile's mass), which is what sets the
    impact energy, but its shape is not resolved.

    The preset ends the fragmentation phase automatically (`end_time = "auto"`: once damage has
    settled, at the latest at `t_max`). We shorten it to a fixed 0.3 s with an output every
    0.1 s: four snapshots (t = 0, 0.1, 0.2, 0.3 s). The keys and their units are in `config.RUN`.
    """),
    code(r"""
    cfg_raw = config.preset("seed-1km", particles=500)
    cfg_raw["run"].update({"end_time": 0.3, "output_interval": 0.1})   # s; keeps the run's name
    text = config.to_text(cfg_raw, "seed-1km at 500 target particles, first 0.3 s")

    # the text lists every key with its unit and default; show the sections and a few keys
    keep = ("[", "name =", "end_time", "output_interval", "material", "radius", "particles", "speed", "angle")
    print("\n".join(line for line in text.splitlines() if line.startswith(keep)))
    """),
    md(r"""
    The text, not the dict, is the source of truth: we parse it back with `config.loads`
    (validation fills in every default and names any bad key), exactly as `jaxsph run FILE.toml`
    would, and the run directory keeps it as `config.toml` (the check that a `--resume`
    continues the same run).

    `runner.plan` derives everything that needs no computation. The two numbers to look at:
    **Q/Q*_D**, the specific impact energy over the Benz & Asphaug (1999) disruption threshold
    (above 1: more than half of the target's mass is dispersed in the end), and the target's
    **escape speed**, about 0.6 m/s for a 1 km body: fragments faster than that relative to the
    remnant will not come back. The **sound-crossing time** 2R/c_L says how long a stress wave
    needs to cross the target; our 0.3 s is a bit more than one crossing.
    """),
    code(r"""
    cfg = config.loads(text)
    plan = runner.plan(cfg, text)
    e = plan.energetics
    print(f"Q        = {e['Q']:.4g} J/kg (specific impact energy)")
    print(f"Q*_D     = {e['QstarD']:.4g} J/kg  [{e['QstarD_law'].split(' (')[0]}]")
    print(f"Q/Q*_D   = {e['Q_over_QstarD']:.3f}")
    print(f"v_esc    = {e['v_esc_target']:.3f} m/s (target)")
    print(f"2R/c_L   = {plan.crossing:.3f} s (sound-crossing time)")
    print(f"outputs  = {plan.output_times} s")
    """),
    md(r"""
    ## 2. The run

    `runner.run` builds the particles (hexagonal close-packed lattice, Weibull flaws dealt from
    the config's seed), places the projectile just before contact, and integrates the solid-body
    SPH equations (elastic-plastic strength, Grady-Kipp fracture) with adaptive time steps,
    writing a snapshot and a diagnostics row at every output time. The first call also compiles
    the step with XLA, which is most of the ~30 s it takes here.

    The output directory must not hold a run already (runs are never overwritten; continue one
    with `resume=True`), so a rerun of this notebook starts from a clean directory.
    """),
    code(r"""
    out_dir = pathlib.Path("runs") / "seed-1km-500"
    shutil.rmtree(out_dir, ignore_errors=True)   # a rerun of the notebook starts afresh

    t0 = time.perf_counter()
    res = runner.run(cfg, text, str(out_dir), progress=False)
    print(f"{res['steps']} steps to t = {res['t']:g} s in {time.perf_counter() - t0:.1f} s; stop: {res['stop']}")
    print("particles per body:", res["info"]["particles_per_body"])
    print("snapshots:", [pathlib.Path(p).name for p in res["snapshots"]])
    """),
    md(r"""
    ### Diagnostics: is the run healthy, and what happens when?

    Every output adds a row to `diagnostics.csv` (also returned as `res["history"]`). Two things
    to check before believing any fragment: the total energy (kinetic + internal) and the
    momentum are conserved to round-off and time-integration error, and the time step did not
    collapse. Then the physics: the kinetic energy of the projectile turns into internal energy
    and into the motion of the target, while the **mass-weighted mean damage** D (0 intact,
    1 fully fractured) rises as the stress waves sweep through the target. At this resolution
    damage spreads through most of the target within one crossing time.
    """),
    code(r"""
    hist = res["history"]
    t = np.array([r["time"] for r in hist])
    E = np.array([r["E_tot"] for r in hist])
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.4))
    ax[0].plot(t, [r["E_kin"] for r in hist], "o-", label="kinetic")
    ax[0].plot(t, [r["E_int"] for r in hist], "s-", label="internal")
    ax[0].set(xlabel="t [s]", ylabel="energy [J]", title="energy budget")
    ax[0].legend()
    ax[1].semilogy(t[1:], np.abs(E[1:] / E[0] - 1), "o-")
    ax[1].set(xlabel="t [s]", ylabel="|E/E0 - 1|", title="total-energy drift")
    ax[2].plot(t, [r["mean_damage"] for r in hist], "o-", label="mean damage D")
    ax[2].plot(t, [r["damaged_fraction"] for r in hist], "s-", label="mass fraction with D > 0.999")
    ax[2].set(xlabel="t [s]", ylabel="fraction", title="damage")
    ax[2].legend()
    fig.tight_layout()
    plt.show()
    for r in hist:
        print(f"t = {r['time']:.2f} s  step {r['step']:4d}  dt = {r['dt']:.2e} s  mean D = {r['mean_damage']:.4f}")
    """),
    md(r"""
    ## 3. The analysis

    `analysis.analyze_run` takes the last snapshot, finds fragments by friends-of-friends
    (particles closer than the kernel support 2h are linked; a fragment is a connected
    component), estimates the gravitationally bound mass (Benz & Asphaug 1999: iterate the
    clump of particles slower than the clump's escape speed), writes `fragments.csv`,
    `summary.json` and figures, and returns the summary.

    Read the numbers with the time in mind. At 0.3 s the shattered target still touches, so
    geometric friends-of-friends sees it as one body (`largest_remnant_fof_fraction` ≈ 1), while
    most particles still move faster than the 0.6 m/s escape speed in the ringing target (a
    small `bound_mass_fraction`). Neither is the final outcome: that needs the whole
    fragmentation phase (`end_time = "auto"`) and then the gravitational reaccumulation
    (`jaxsph impact`). The laws' predictions for the final largest remnant are listed alongside
    (`M_LR_ls2012`: Leinhardt & Stewart 2012; the linear Benz-Asphaug law is negative this far
    above Q*_D, i.e. it does not apply).
    """),
    code(r"""
    summary = analysis.analyze_run(str(out_dir))
    # jaxsph writes its figure files with matplotlib's non-interactive Agg backend and switches to
    # it; switch the notebook back to inline figures for our own plots below
    %matplotlib inline
    for k, v in summary.items():
        if k != "figures":
            print(f"{k:32s} {v}")
    print(sorted(p.name for p in out_dir.iterdir() if p.suffix in (".csv", ".json", ".png")))
    """),
    md(r"""
    `fragments.csv` has one row per fragment, largest first, in SI units (mass in kg, diameter in
    m, centre-of-mass position and velocity, spin in rad/s, mean damage). Here: the target and
    the projectile particle, which flies on at kilometres per second.
    """),
    code(r"""
    print((out_dir / "fragments.csv").read_text())
    """),
    md(r"""
    ## 4. Looking at the snapshots ourselves

    The snapshots are HDF5 files; `io.read_arrays` gives every dataset as a numpy array plus the
    attributes (time, step, the config text). The damage is stored as its cube root,
    `DIM_root_of_damage_tensile` = d with D = d³ (the variable the Grady-Kipp crack-growth
    equation evolves). We plot D in a thin slice |z| < h through the impact plane at the three
    output times: damage starts where the projectile hits (upper right, the projectile comes in
    along -x) and spreads with the stress waves.
    """),
    code(r"""
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.4), sharey=True)
    for ax, path in zip(axes, res["snapshots"][1:]):
        arr, attrs = io.read_arrays(path)
        x, h = arr["x"], arr["sml"]
        D = arr["DIM_root_of_damage_tensile"] ** 3
        sl = np.abs(x[:, 2]) < np.median(h)                       # a slice one smoothing length thick
        sc = ax.scatter(x[sl, 0], x[sl, 1], c=D[sl], s=40, cmap="inferno", vmin=0, vmax=1)
        ax.set(aspect="equal", xlim=(-700, 700), ylim=(-700, 700), xlabel="x [m]",
               title=f"t = {float(attrs['time']):.2f} s, {sl.sum()} particles in |z| < h")
    axes[0].set_ylabel("y [m]")
    fig.colorbar(sc, ax=axes, label="damage D = d³", shrink=0.9)
    plt.show()
    """),
    md(r"""
    ### The size-frequency distribution: why the damage matters for "what is a fragment"

    `fragments.cumulative_sfd` turns fragment diameters into the cumulative distribution N(>D),
    the quantity usually compared with asteroid families. Geometric friends-of-friends at 0.3 s
    gives two bodies. But fully fractured rock has no strength: it is rubble that merely touches.
    With `damage_threshold` only particles with D below the threshold link, so the intact pieces
    become the fragments and the rubble falls apart into single particles (each of them the
    smallest resolvable fragment, one particle of ~125 m: the resolution floor of the SFD).
    """),
    code(r"""
    last = res["snapshots"][-1]
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for thr, style in ((None, "k.-"), (0.5, "C0-"), (0.99, "C1-")):
        a = analysis.analyze_snapshot(last, damage_threshold=thr)
        d, n = fragments.cumulative_sfd(a["fragments"].diameter)
        label = "geometric" if thr is None else f"links only where D < {thr}"
        ax.loglog(d, n, style, drawstyle="steps-post", label=f"{label}: {a['n_fragments']} fragments")
    ax.set(xlabel="fragment diameter D [m]", ylabel="N(>D)", title=f"cumulative SFD at t = {a['time']:.2f} s")
    ax.legend(fontsize=8)
    plt.show()
    """),
    md(r"""
    ### Speeds relative to the remnant

    Whether a piece escapes depends on its speed relative to the remnant compared with the
    escape speed (0.61 m/s). The histogram shows the mass fraction of particles per speed bin
    at 0.3 s: a wide spread from below 1 m/s (the bulk of the target, moving with the ringing
    stress waves) to km/s (the projectile and the first ejecta). The fraction above v_esc is
    large at this moment, but it is not the ejected mass: the target is still ringing one
    crossing time after contact. That is why a run normally goes on until the damage and the
    flow have settled (`end_time = "auto"`) before anyone counts escaping mass.
    """),
    code(r"""
    a = analysis.analyze_snapshot(last, v_esc=e["v_esc_target"])
    s = a["particle_speeds"]                                           # m/s, relative to the bound clump
    m = a["state"]["m"][a["state"]["active"]]
    bins = np.logspace(-2, 4, 37)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.hist(s, bins=bins, weights=m / m.sum(), histtype="step", color="k")
    ax.axvline(e["v_esc_target"], color="C3", ls="--", label=f"v_esc = {e['v_esc_target']:.2f} m/s")
    ax.set(xscale="log", yscale="log", xlabel="particle speed relative to the bound clump [m/s]",
           ylabel="mass fraction per bin", title=f"t = {a['time']:.2f} s")
    ax.legend()
    plt.show()
    print(f"mass fraction faster than v_esc: {a['mass_fraction_above_v_esc']:.3f}")
    """),
    md(r"""
    ## 5. The figures `analyze_run` wrote

    The same analysis as files, for scripts and the command line (`jaxsph analyze DIR`): damage
    in the impact plane, SFD with the bound mass, speeds in units of v_esc, and conservation.
    """),
    code(r"""
    for name in ("damage.png", "sfd.png", "velocities.png", "conservation.png"):
        display(Image(filename=str(out_dir / name), width=420))
    """),
    md(r"""
    ## Where to go from here

    * The full seed case: `jaxsph run` with the preset as it is (`jaxsph preset seed-1km` prints
      the config), or `jaxsph impact` for the fragmentation phase plus reaccumulation.
    * `02_calibration.ipynb`: the impact as a differentiable function of material parameters,
      and fitting them.
    * `03_angle_ensemble.ipynb`: one vmapped batch of impacts over the impact angle.
    """),
]


# --------------------------------------------------------------------------------------------
# 02: calibration
# --------------------------------------------------------------------------------------------

CALIB = [
    md(r"""
    # Calibration: a twin experiment

    Material parameters of asteroids (Weibull flaw statistics, moduli, strength) are poorly
    known; jaxsph can fit them to observed outcomes because the impact is a *differentiable*
    function of its parameters. This notebook shows the pieces and a short fit, on the
    **twin-experiment** idea: generate the "observations" with the model itself at known
    parameter values (the *truth*), start a fit somewhere else, and see whether it finds the
    truth again. A twin tests the machinery (differentiable forward run, smooth observables,
    loss, optimiser) and whether the observables constrain the parameter at all, without the
    question of whether the model is right.

    The parameter here is the **Weibull exponent m** of the basalt's flaw distribution: the
    number of flaws per m³ that activate below a tensile strain ε is n(ε) = k ε^m (k = 4e35 m⁻³,
    m = 9 for Benz & Asphaug's basalt). Strains are far below 1, so a smaller m means many more
    flaws at a given strain: earlier cracking, more damage.

    **Physics caveat: gradients are meaningful only over the early part of the impact.** At 500
    particles, gradients of damage and velocity observables agree with finite differences up to
    about 0.08-0.1 s after contact. Later, the damage dynamics are chaotic (every activated flaw
    makes the crack-growth rate jump, which feeds back through the stress): two runs with
    parameters differing by 1e-6 end up measurably different, single-trajectory gradients grow
    to 1e4-1e15 and stop meaning anything. So we simulate only the first **0.08 s**, and a
    calibration fits that early phase (README, "Where gradients stop meaning anything").

    Run time: about 3-4 minutes on two CPU cores, mostly XLA compiling the forward and the
    reverse (gradient) programs. Units: SI.
    """),
    code(r"""
    import jax

    jax.config.update("jax_enable_x64", True)   # first: gradients through ~60 steps want float64

    import csv
    import pathlib
    import shutil
    import time

    import equinox as eqx
    import jax.numpy as jnp
    import matplotlib.pyplot as plt
    import numpy as np
    from IPython.display import Image, display

    from jaxsph import calibrate, config, objectives
    from jaxsph.experiment import Experiment, make_experiment

    f64 = lambda v: jnp.asarray(v, jnp.float64)   # see the note on weak types below

    # keep compiled XLA programs on disk: a rerun of this notebook skips most of its compilation,
    # and the fit in section 5 can load the gradient program compiled in section 4
    jax.config.update("jax_compilation_cache_dir", str(pathlib.Path("jax-cache").resolve()))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    """),
    md(r"""
    ## 1. Freezing the impact into a pure function

    An adaptive SPH run makes discrete decisions: how many particles, which flaws each one gets,
    how many neighbours fit in the list, how many time steps. None of these can be
    differentiated. `make_experiment` fixes them all once, from an adaptive run at the config's
    values, and returns an `Experiment`: `Experiment.run(params)` maps a dict of continuous
    parameters (here `weibull_m`; also moduli, yield stress, Weibull k, Tillotson A and B, impact
    speed and angle) to the state at `end_time`, as a fixed-length `lax.scan` that JAX can
    compile, vmap and differentiate in reverse mode.

    * `margin=1.5`: other parameters may need more steps than the config's values; the scan gets
      1.5× the adaptive step count as capacity (later steps are no-ops once `end_time` is
      reached, and `run` reports `shortened` if it was not).
    * `check=[...]`: parameter points at which the capacities must also suffice; we pass the
      ends of the scan below, so that every run in this notebook is valid.

    Why 500 particles and not fewer: with 300 particles the lattice is coarser and contact
    happens later; at 0.08 s the damage is still exactly zero and every observable is flat in m
    (nothing to fit). We check below that damage has started.
    """),
    code(r"""
    END = 0.08   # s: the early, non-chaotic part of the impact
    cfg = config.validate(config.preset("seed-1km", particles=500))
    t0 = time.perf_counter()
    exp = make_experiment(cfg, end_time=END, margin=1.5, check=[{"weibull_m": 6.5}, {"weibull_m": 12.0}],
                          log=print)
    print(f"built in {time.perf_counter() - t0:.0f} s; target radius {exp.target_radius:g} m; "
          f"config values: weibull_m = {exp.defaults['weibull_m']:g}, weibull_k = {exp.defaults['weibull_k']:.3g} m^-3")
    obs = objectives.default_observation(exp.target_radius)
    """),
    md(r"""
    ## 2. One forward run and its observables

    `Experiment.observe` reduces the final state to the observables a fit compares, each a
    *smooth* relaxation of a discrete quantity, because a gradient needs a function that changes
    continuously with the state:

    * `damage`: mass fraction per damage bin; the bin edges are blurred by sigmoids of width
      0.02 in D. (So undamaged material, D = 0, puts ~38 % of its mass into the bin starting at
      D = 0.01: the histogram is a blurred one. Reference and prediction are blurred the same
      way, so they remain comparable.)
    * `speeds`: mass fraction of the material not bound to the remnant, per speed bin [m/s]
      relative to the remnant (edges blurred in ln s);
    * `sfd`: the cumulative number N(>D) of intact fragments (friends-of-friends among particles
      with D < 0.5, each weighted by a smooth "intact" weight) at diameters D [m];
    * `largest_remnant` (smooth bound mass / total mass), `mean_damage`, and `fragments` (a plain
      count, for reports: not differentiable).

    A note on **weak types**: `jnp.asarray(9.0)` is a *weakly typed* float64, `jnp.asarray(9.0,
    jnp.float64)` a strongly typed one, and JAX compiles a separate program for each. We pass
    strongly typed values (`f64`) throughout, so the programs `make_experiment` compiled are
    reused.
    """),
    code(r"""
    run = eqx.filter_jit(Experiment.run)
    look = eqx.filter_jit(Experiment.observe)

    M_TRUE = 9.0
    state, diag = run(exp, {"weibull_m": f64(M_TRUE)})
    ref = look(exp, state, obs)
    print({k: bool(v) for k, v in diag.items() if k != "t"}, f"t = {float(diag['t']):g} s")
    print(f"mean damage {float(ref['mean_damage']):.3g}, largest remnant {float(ref['largest_remnant']):.4f}, "
          f"intact fragments {int(ref['fragments'])}")
    assert not bool(diag["bad"]) and not bool(diag["shortened"])
    assert float(ref["mean_damage"]) > 0, "no damage yet at END: use more particles or a later END"

    fig, ax = plt.subplots(1, 3, figsize=(14, 3.6))
    de = np.asarray(obs.damage_edges)   # the outer edges (-0.5, 1.5) only close the end bins
    labels = [f"<{de[1]:g}"] + [f"{a:g}-{b:g}" for a, b in zip(de[1:-2], de[2:-1])] + [f">{de[-2]:g}"]
    ax[0].bar(range(len(de) - 1), np.asarray(ref["damage"]), tick_label=labels)
    ax[0].set(yscale="log", ylim=(1e-8, 2), xlabel="damage bin D", ylabel="mass fraction", title="damage")
    se = np.asarray(obs.speed_edges)
    ax[1].stairs(np.asarray(ref["speeds"]) + 1e-12, se)
    ax[1].set(xscale="log", yscale="log", ylim=(1e-8, 1), xlabel="speed relative to the remnant [m/s]",
              ylabel="mass fraction (unbound)", title="speeds")
    ax[2].semilogx(np.asarray(obs.sfd_diameters), np.asarray(ref["sfd"]), "o-")
    ax[2].set(xlabel="fragment diameter D [m]", ylabel="N(>D)", title="intact fragments (smooth SFD)")
    fig.suptitle(f"observables at weibull_m = {M_TRUE:g}, t = {END:g} s", fontsize=10)
    fig.tight_layout()
    plt.show()
    """),
    md(r"""
    ## 3. The loss as a function of m

    The observables at m = 9 are our twin "observations". `objectives.loss_terms` gives one
    dimensionless squared misfit per observable: for the histograms the mean over bins of
    (ln(h + 1e-4) - ln(h_ref + 1e-4))², i.e. relative misfits, saturating below 1e-4 of the mass;
    for the SFD the mean of (ln(1 + N) - ln(1 + N_ref))². As in `calibration/twin-weibull.toml`
    the loss is the sum of the sfd, speeds and damage terms (the largest-remnant term gets weight
    0).

    A scan over m shows what any optimiser will face. Each point is one forward run of the
    already compiled program (about a second). A run is only usable when it did not report
    `bad`: the step count and the neighbour list are frozen, and if some step moves particles
    farther than the list's skin covers (or a list overflows), the result is flagged; such
    points are left out (and a fit stops at one with an error).
    """),
    code(r"""
    WEIGHTS = {"sfd": 1.0, "speeds": 1.0, "damage": 1.0}
    REF = {k: ref[k] for k in WEIGHTS}

    def terms(m):
        s, diag = exp.run({"weibull_m": m})
        pred = exp.observe(s, obs)
        return objectives.loss_terms(pred, REF), pred["mean_damage"], diag["bad"] | pred["overflow"]

    terms_jit = eqx.filter_jit(terms)
    grid = np.arange(6.5, 12.01, 0.5)
    t0 = time.perf_counter()
    scan = [terms_jit(f64(m)) for m in grid]
    print(f"{len(grid)} runs in {time.perf_counter() - t0:.0f} s (including one compilation)")
    ok = np.array([not bool(b) for _, _, b in scan])
    if not ok.all():
        print("left out, the run was flagged bad (neighbour list overflowed or went stale):", grid[~ok])
    ms = grid[ok]
    scan = [r for r, good in zip(scan, ok) if good]

    fig, ax = plt.subplots(1, 2, figsize=(12, 3.8))
    total = np.array([sum(float(t[k]) for k in WEIGHTS) for t, _, _ in scan])
    ax[0].semilogy(ms, total + 1e-20, "ko-", label="total")
    for k in WEIGHTS:
        ax[0].semilogy(ms, [float(t[k]) + 1e-20 for t, _, _ in scan], ".--", label=k)
    ax[0].axvline(M_TRUE, color="C3", lw=0.8)
    ax[0].set(xlabel="weibull_m", ylabel="loss (+1e-20)", title="misfit against the twin at m = 9")
    ax[0].legend(fontsize=8)
    ax[1].semilogy(ms, [float(d) for _, d, _ in scan], "o-")
    ax[1].axvline(M_TRUE, color="C3", lw=0.8)
    ax[1].set(xlabel="weibull_m", ylabel="mean damage D", title=f"mass-weighted mean damage at t = {END:g} s")
    fig.tight_layout()
    plt.show()
    """),
    md(r"""
    What the scan says:

    * The loss is exactly zero at the truth and rises steeply below it: fewer flaws activate as m
      grows, so the mean damage at 0.08 s falls by orders of magnitude between m = 6.5 and 12.
    * Above m ≈ 9.5 the loss **flattens**: the damage (right) becomes so small that it no longer
      changes any observable by more than the misfit's floor, and the loss stays at the misfit
      of "no damage" against the twin's small but finite damage. A fit started there sees almost
      no gradient.
    * So the observables do constrain m near the truth, and a short fit should start within
      reach of it, from below. The full twin fit (`calibration/twin-weibull.toml`) starts 30 %
      off in two parameters and takes 40 iterations.

    ## 4. The gradient, checked against finite differences

    `jax.grad` differentiates the whole scan of ~60 SPH steps in reverse mode (with
    checkpointing, so memory stays bounded). Before trusting a fit, compare it with central
    differences at a few step sizes: agreement means both that the smooth model is
    differentiated correctly and that we are still in the non-chaotic regime, where the
    difference quotient does not depend on its step. (Past ~0.15 s it would: the README lists
    finite differences of -16 at a step of 1e-5 and 0.4 at 1e-3 while the gradient is ~1e4 or
    more.)

    We differentiate exactly the objective the fit in section 5 minimises, built from its
    configuration (a TOML text, the schema of `calibration/twin-weibull.toml`):

    * `calibrate.make_transform`: the optimisation variable θ = ln m (positive parameters are
      fitted in log space, so steps are relative and m stays positive), bounds in θ;
    * the reference goes through `reference.csv`, the file format real observations come in
      (one row per bin, SI units named per row), written and read back by `calibrate`;
    * `calibrate.make_loss`: θ -> weighted sum of `loss_terms`, with the observables and the
      run's diagnostics as auxiliary output.

    The reverse program takes ~40 s to compile; the finite differences reuse the compiled
    forward program of the scan, and dL/dm = (dL/dθ) / m.
    """),
    code(r"""
    TOML = '''
    [calibration]
    run = "seed-1km"        # the impact preset
    particles = 500         # target particles
    end_time = 0.08         # s: the early, non-chaotic part of the impact
    optimizer = "adam"
    iterations = 6
    learning_rate = 0.04    # in ln(weibull_m): ~4 % steps
    width = 0.1             # smooth flaw activation, +-10 % in strain

    [calibration.parameters.weibull_m]
    start = 8.0
    lower = 2.0
    upper = 20.0

    [calibration.objective]  # weights of the misfit terms
    sfd = 1.0
    speeds = 1.0
    damage = 1.0
    largest_remnant = 0.0

    [calibration.reference]
    kind = "twin"
    truth = { weibull_m = 9.0 }
    '''
    ccfg = calibrate.loads(TOML)
    tf = calibrate.make_transform(ccfg["parameters"])

    ref_path = pathlib.Path("runs") / "twin-reference.csv"
    ref_path.parent.mkdir(exist_ok=True)
    calibrate.write_reference(str(ref_path), obs, ref)
    print("\n".join(ref_path.read_text().splitlines()[:6]), "\n...")
    obs_file, ref_file = calibrate.read_reference(str(ref_path))

    fit_loss = calibrate.make_loss(exp, obs_file, ref_file, ccfg["objective"], tf)
    value_and_grad = eqx.filter_jit(jax.value_and_grad(fit_loss, has_aux=True))

    M0 = 8.0
    t0 = time.perf_counter()
    (L0, aux), g_theta = value_and_grad(tf.to_theta({"weibull_m": f64(M0)}))
    g = float(g_theta[0]) / M0
    print(f"\nL({M0:g}) = {float(L0):.6e}; dL/dm = {g:.6e}   (jax.grad, {time.perf_counter() - t0:.0f} s with compilation)")

    def total(m):
        t, _, bad = terms_jit(f64(m))
        assert not bool(bad)
        return sum(WEIGHTS[k] * float(t[k]) for k in WEIGHTS)

    for h in (1e-2, 1e-3, 1e-4):
        fd = (total(M0 + h) - total(M0 - h)) / (2 * h)
        print(f"central difference, step {h:g}: {fd:.6e}   relative difference {abs(fd - g) / abs(g):.1e}")
    """),
    md(r"""
    The step-size study is the point: the large step (1e-2) is off by its truncation error, the
    smaller ones converge to the gradient. That is what "the gradient means something" looks
    like; in the chaotic regime the difference quotients would not converge at all.

    ## 5. A short fit with `calibrate`

    `jaxsph.calibrate` does all of the above from the configuration: it builds the experiment,
    generates the twin reference at `truth` (into the fit's `reference.csv`), and minimises the
    loss with optax. Adam's learning rate is a step in θ = ln m, i.e. a relative step (0.04:
    about 4 % per iteration), and bounds are enforced by projection after every step.

    The configuration is `calibration/twin-weibull.toml` made small: one parameter instead of
    two, a start 11 % below the truth instead of 30 % off, 6 iterations, Adam instead of
    L-BFGS, and Benz & Asphaug's growth law at a shorter horizon. Each iteration is a forward
    plus a reverse run (a few seconds); the first one compiles the gradient program, which the
    compilation cache of the first cell may let the fit load from section 4 instead.
    """),
    code(r"""
    fit_dir = pathlib.Path("runs") / "twin-weibull-mini"
    shutil.rmtree(fit_dir, ignore_errors=True)   # calibrate never overwrites a fit

    t0 = time.perf_counter()
    result = calibrate.calibrate(ccfg, TOML, str(fit_dir), progress=False)
    print(f"fit in {time.perf_counter() - t0:.0f} s; stop: {result['stop']}; best loss {result['best_loss']:.3e}")
    print(f"result: weibull_m = {result['params']['weibull_m']:.4f} (truth {M_TRUE:g}, start {M0:g})")
    """),
    md(r"""
    `trajectory.csv` has one row per iteration: the loss, each term, the parameter, the gradient
    norm (in θ = ln m) and the wall time. Adam's steps have a roughly fixed size (the learning
    rate) and carry momentum, so near the minimum it may step past the truth before turning
    back.
    """),
    code(r"""
    with open(fit_dir / "trajectory.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    print(f"{'iter':>4s} {'loss':>11s} {'weibull_m':>10s} {'|grad|':>10s} {'wall [s]':>8s}")
    for r in rows:
        print(f"{int(r['iteration']):4d} {float(r['loss']):11.3e} {float(r['weibull_m']):10.4f} "
              f"{float(r['grad_norm']):10.3e} {float(r['wall_s']):8.1f}")
    print(sorted(p.name for p in fit_dir.iterdir()))
    """),
    md(r"""
    The figures `calibrate` writes: the loss and its terms per iteration, the parameter against
    the truth, and the fitted observables against the reference.
    """),
    code(r"""
    for name in ("loss.png", "parameters.png", "fit.png"):
        display(Image(filename=str(fit_dir / name)))
    """),
    md(r"""
    ## Where to go from here

    * The full twin fit, two parameters (m and the shear modulus) from 30 % off, 40 iterations:
      `jaxsph calibrate calibration/twin-weibull.toml --out runs/twin-weibull` (resumable with
      `--resume`).
    * Real data: `[calibration.reference] kind = "file"` with a `reference.csv` (columns
      `observable, lower, upper, unit, value`, SI units per row).
    * Fitting the *final* fragment distribution of a whole fragmentation phase is beyond a
      single-trajectory gradient (the chaos above); it needs an ensemble-averaged objective.
    """),
]


# --------------------------------------------------------------------------------------------
# 03: angle ensemble
# --------------------------------------------------------------------------------------------

ENSEMBLE = [
    md(r"""
    # An angle ensemble: one vmapped batch of impacts

    The outcome of an impact depends strongly on its angle: a grazing projectile delivers less
    of its energy to the target than a head-on one. Because a jaxsph `Experiment` is
    a pure function of the impact speed and angle, a sweep over angles is a single `jax.vmap`:
    every member shares the particles, flaws, neighbour capacities and step count, only
    (angle, speed) differ, and the whole batch is one compiled program. On several devices the
    batch axis is sharded over them.

    This notebook runs the seed case (1 km basalt target, 74 m projectile, 5 km/s) at six angles
    from 0° (head on) to 75° from the surface normal, at 120 target particles over the first
    0.25 s, and

    1. plots damage, bound mass and intact fragments against the angle,
    2. checks that a member of the batch equals the same impact run on its own,
    3. explains the sharding, and runs the batch sharded over two (emulated) CPU devices.

    The resolution is far too coarse for converged numbers (the projectile is one particle); it
    shows the machinery in about two minutes on two CPU cores. Units: SI.
    """),
    md(r"""
    JAX fixes its device list when it starts, so the emulated devices have to be requested
    *before* `import jax`: `--xla_force_host_platform_device_count=2` splits the CPU into two
    XLA devices. Nothing below needs them (every step also works on a single device); they only
    let us show a sharded run on a laptop. Then, as always, float64 first.
    """),
    code(r"""
    import os

    os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"

    import jax

    jax.config.update("jax_enable_x64", True)

    import time

    import equinox as eqx
    import jax.numpy as jnp
    import matplotlib.pyplot as plt
    import numpy as np

    from jaxsph import config, ensemble, objectives
    from jaxsph.experiment import Experiment, make_experiment

    print(jax.devices())
    """),
    md(r"""
    ## 1. One experiment for every member

    `make_experiment` sizes the step count and the neighbour capacities from an adaptive run of
    the config's impact. All members share them, so we size the experiment at the most demanding
    member: head on (0°), where the compression and thus the number of steps are largest
    (`ensemble.sweep`, behind the CLI, does the same: smallest angle, largest speed), with a 1.5×
    step margin. The other members then finish within the capacity; `run_batch` flags any
    member that did not (`bad`, `shortened`).
    """),
    code(r"""
    raw = config.preset("seed-1km", particles=120)
    raw["impact"]["angle"] = 0.0   # deg: size the experiment at the steepest member
    cfg = config.validate(raw)
    t0 = time.perf_counter()
    exp = make_experiment(cfg, end_time=0.25, margin=1.5, log=print)
    obs = objectives.default_observation(exp.target_radius)
    print(f"built in {time.perf_counter() - t0:.0f} s")
    """),
    md(r"""
    ## 2. The batch

    `ensemble.members` makes the grid (every angle × every speed) and `ensemble.run_batch`
    vmaps `Experiment.run` + `Experiment.observe` over it. `shard=False` runs the whole batch on
    the default device (the reference for the sharded run in section 4).
    """),
    code(r"""
    angles = np.arange(0.0, 90.0, 15.0)            # deg from the surface normal: 0 .. 75
    A, S = ensemble.members(angles, [5000.0])      # m/s
    t0 = time.perf_counter()
    res = ensemble.run_batch(exp, obs, A, S, shard=False)
    print(f"{A.size} members in {time.perf_counter() - t0:.0f} s (one compilation, one run)")
    assert not res["bad"].any() and not res["shortened"].any()
    print(f"{'angle':>6s} {'speed':>7s} {'mean D':>8s} {'bound':>8s} {'ejecta':>8s} {'frags':>5s}")
    for i in range(A.size):
        print(f"{A[i]:6.0f} {S[i]:7.0f} {res['mean_damage'][i]:8.4f} {res['largest_remnant'][i]:8.4f} "
              f"{res['ejecta'][i]:8.4f} {int(res['fragments'][i]):5d}")
    """),
    md(r"""
    What the columns are, and how to read them at 0.25 s:

    * **mean damage** D, mass-weighted: how much of the target has fractured so far;
    * **bound** (`largest_remnant`): the smooth estimate of the mass fraction gravitationally
      bound to the remnant; `ejecta` = 1 - bound. At 0.25 s, about one sound-crossing time after
      contact, the stress waves still shake the whole target at speeds well above its escape
      speed (0.6 m/s), so almost nothing counts as bound *yet*. This is an early-time number, not
      the final largest remnant, which needs the whole fragmentation phase and the gravitational
      reaccumulation;
    * **fragments**: intact (D < 0.5) friends-of-friends pieces (a count, not differentiable).

    The damage is the informative column this early. Do not read a physical trend into six
    members at 120 particles, where the projectile is a single particle and the target about
    five particles across: the point here is that the whole sweep is one compiled program, and
    that the same call runs at a resolution where the trend means something.
    """),
    code(r"""
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.5))
    for a, key, label in zip(ax, ("mean_damage", "largest_remnant", "fragments"),
                             ("mean damage D", "bound mass fraction", "intact fragments")):
        a.plot(A, res[key], "o-")
        a.set(xlabel="impact angle [deg from the normal]", ylabel=label)
    fig.suptitle(f"seed case at {exp.state.n} particles, 5 km/s, t = {exp.end_time:g} s", fontsize=10)
    fig.tight_layout()
    plt.show()

    fig, ax = plt.subplots(figsize=(6, 3.8))
    de = np.asarray(obs.damage_edges)   # the outer edges (-0.5, 1.5) only close the end bins
    labels = [f"<{de[1]:g}"] + [f"{a:g}-{b:g}" for a, b in zip(de[1:-2], de[2:-1])] + [f">{de[-2]:g}"]
    for i in range(A.size):
        ax.plot(range(len(de) - 1), res["damage"][i], "o-", label=f"{A[i]:g}°")
    ax.set_xticks(range(len(de) - 1), labels)
    ax.set(yscale="log", xlabel="damage bin D", ylabel="mass fraction", title="damage histograms per angle")
    ax.legend(fontsize=7, ncol=2)
    plt.show()
    """),
    md(r"""
    ## 3. A member of the batch is the same impact run alone

    vmap must not change the physics: member 3 (45°) of the batch should equal a single
    `Experiment.run` at 45°. The batched and the single program may sum some reductions in a
    different order, a round-off difference of ~1e-16 per operation, which a few hundred steps of
    damage dynamics amplify, so we compare to a relative tolerance of 1e-6. (With XLA's CPU flag
    `--xla_cpu_experimental_ynn_fusion_type=-reduce` set before JAX starts, reductions use one
    order and the two agree to the last bit; the tests do that.)
    """),
    code(r"""
    i = int(np.nonzero(A == 45.0)[0][0])
    state, diag = eqx.filter_jit(Experiment.run)(exp, {"angle": jnp.asarray(A[i]), "speed": jnp.asarray(S[i])})
    single = eqx.filter_jit(Experiment.observe)(exp, state, obs)
    assert not bool(diag["bad"]) and not bool(diag["shortened"])
    for k in ("mean_damage", "largest_remnant", "damage", "speeds", "sfd", "fragments"):
        a, b = np.asarray(single[k], float), np.asarray(res[k][i], float)
        rel = np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-30))
        print(f"{k:16s} max relative difference {rel:.1e}")
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-12, err_msg=k)
    """),
    md(r"""
    ## 4. Sharding over devices

    How `run_batch(..., shard=True)` (the default) spreads the batch:

    * `ensemble.mesh()` makes a 1-D device mesh with the axis `"batch"` over `jax.devices()`
      (or the first `devices=N`);
    * the members are padded to a multiple of the device count (copies of the last member,
      dropped afterwards), and the angle and speed arrays are placed with
      `NamedSharding(mesh, PartitionSpec("batch"))`: each device holds a contiguous block of
      members;
    * the jitted vmap then runs as one SPMD program, each device integrating its own members;
      members never communicate, so this scales with the number of devices.

    Here, with 2 emulated CPU devices, each runs 3 of the 6 members (on a GPU machine the same
    code uses every GPU). The numbers agree with the unsharded batch up to the same kind of
    amplified round-off as above (here up to ~1e-6 relative: each device now runs a batch of 3,
    and XLA's CPU reductions sum in an order that depends on the batch size; the ynn flag above
    removes that too).

    **Several hosts:** start one process per host (or per GPU) and call, before anything else
    touches JAX, `jax.distributed.initialize(coordinator_address="HOST0:1234",
    num_processes=N, process_id=i)` (with no arguments on SLURM / Open MPI clusters).
    `jax.devices()` is then the global device list; `run_batch` builds each process's shards
    with `jax.make_array_from_callback` and gathers the results to every process
    (`multihost_utils.process_allgather`). Nothing in this notebook needs more than one device.
    """),
    code(r"""
    print(ensemble.mesh())
    if len(jax.devices()) > 1:
        t0 = time.perf_counter()
        sharded = ensemble.run_batch(exp, obs, A, S, shard=True)
        print(f"sharded over {len(jax.devices())} devices in {time.perf_counter() - t0:.0f} s (with compilation)")
        for k in ("mean_damage", "largest_remnant", "damage", "speeds", "sfd"):
            np.testing.assert_allclose(sharded[k], res[k], rtol=1e-5, atol=1e-12, err_msg=k)
            print(f"{k:16s} max |sharded - unsharded| = {np.max(np.abs(sharded[k] - res[k])):.1e}")
    else:
        print("one device: the sharded run would be the unsharded one")
    """),
    md(r"""
    ## The command line

    The same sweep, with the experiment sized at the steepest member, sharded over every device
    (`--devices N` for fewer), writing `ensemble.csv`, `ensemble.json` and `ensemble.png`:

    ```
    jaxsph ensemble --preset seed-1km --particles 200 --angles 0,15,30,45,60,75 --end-time 0.25 --out DIR
    ```

    `--speeds 4000,5000,6000` adds a speed axis (every angle × every speed). To try the sharding
    on a CPU, set `XLA_FLAGS=--xla_force_host_platform_device_count=4` in the environment first.
    """),
]


NOTEBOOKS = {
    "01_seed_case.ipynb": ("seed", SEED),
    "02_calibration.ipynb": ("calib", CALIB),
    "03_angle_ensemble.ipynb": ("ens", ENSEMBLE),
}


def build(out_dir: str = HERE) -> list[str]:
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for name, (prefix, items) in NOTEBOOKS.items():
        nb = _notebook(prefix, items)
        nbformat.validate(nb)
        path = os.path.join(out_dir, name)
        with open(path, "w", encoding="utf-8", newline="\n") as f:
            nbformat.write(nb, f)
        paths.append(path)
    return paths


if __name__ == "__main__":
    for p in build(sys.argv[1] if len(sys.argv) > 1 else HERE):
        print(p)
