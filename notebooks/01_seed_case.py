# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # The seed case, step by step
#
# This notebook walks through one impact run of jaxsph from the configuration to the fragment
# analysis: the *seed case*, a basalt target of diameter 1 km hit by a basalt projectile of
# diameter 74 m at 5 km/s and 45° from the surface normal, an energy of about ten times the
# catastrophic-disruption threshold (Q/Q*_D ≈ 9.8).
#
# It does so at a deliberately tiny resolution, 500 target particles, over the first 0.3 s
# only, so that the whole notebook runs in about a minute on two CPU cores. The numbers are
# therefore an illustration of the pipeline, not converged physics: the full fragmentation
# phase of the seed case (20 000 particles, 1.25 s) is `jaxsph impact` / `jaxsph run` with the
# preset as it is (several minutes), and convergence needs more particles still.
#
# What you will see:
#
# 1. a run configuration (TOML text, SI units) built from the `seed-1km` preset,
# 2. the energetics the run reports before it starts (Q, Q*_D, escape speed, crossing time),
# 3. the run itself (`jaxsph.impact.runner.run`): snapshots, diagnostics, conservation,
# 4. the analysis (`jaxsph.post.analysis.analyze_run`): fragments, bound mass, figures,
# 5. our own plots from the snapshots: damage in a slice, the size-frequency distribution
#    (SFD) and the speeds.
#
# Units are SI throughout: m, kg, s, m/s, Pa, J/kg.

# %%
import jax

# float64 first, before any array exists: damage starts from tiny values and the energy
# budget is compared to ~1e-4 below, which float32 round-off would blur.
jax.config.update("jax_enable_x64", True)

import pathlib
import shutil
import time

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, display

from jaxsph.post import analysis, fragments
from jaxsph.impact import config, runner
from jaxsph.impact import model as impact_model
from jaxsph import io

# %% [markdown]
# ## 1. The configuration
#
# A run is described by a TOML configuration; `config.preset` returns the seed case as a plain
# (not yet validated) dict, and `particles=` overrides the target's particle count. The
# projectile gets the target's lattice spacing: at 500 target particles that spacing is about
# 114 m, more than the projectile's diameter, so the projectile is **a single particle** here.
# Its mass is still right (the particle carries the projectile's mass), which is what sets the
# impact energy, but its shape is not resolved.
#
# The preset ends the fragmentation phase automatically (`end_time = "auto"`: once damage has
# settled, at the latest at `t_max`). We shorten it to a fixed 0.3 s with an output every
# 0.1 s: four snapshots (t = 0, 0.1, 0.2, 0.3 s). The keys and their units are in `config.RUN`.

# %%
cfg_raw = config.preset("seed-1km", particles=500)
cfg_raw["run"].update({"end_time": 0.3, "output_interval": 0.1})   # s; keeps the run's name
text = config.to_text(cfg_raw, "seed-1km at 500 target particles, first 0.3 s")

# the text lists every key with its unit and default; show the sections and a few keys
keep = ("[", "name =", "end_time", "output_interval", "material", "radius", "particles", "speed", "angle")
print("\n".join(line for line in text.splitlines() if line.startswith(keep)))

# %% [markdown]
# The text, not the dict, is the source of truth: we parse it back with `config.loads`
# (validation fills in every default and names any bad key), exactly as `jaxsph run FILE.toml`
# would, and the run directory keeps it as `config.toml` (the check that a `--resume`
# continues the same run).
#
# `impact_model.plan` derives everything that needs no computation. The two numbers to look at:
# **Q/Q*_D**, the specific impact energy over the Benz & Asphaug (1999) disruption threshold
# (above 1: more than half of the target's mass is dispersed in the end), and the target's
# **escape speed**, about 0.6 m/s for a 1 km body: fragments faster than that relative to the
# remnant will not come back. The **sound-crossing time** 2R/c_L says how long a stress wave
# needs to cross the target; our 0.3 s is a bit more than one crossing.

# %%
cfg = config.loads(text)
plan = impact_model.plan(cfg, text)
e = plan.energetics
print(f"Q        = {e['Q']:.4g} J/kg (specific impact energy)")
print(f"Q*_D     = {e['QstarD']:.4g} J/kg  [{e['QstarD_law'].split(' (')[0]}]")
print(f"Q/Q*_D   = {e['Q_over_QstarD']:.3f}")
print(f"v_esc    = {e['v_esc_target']:.3f} m/s (target)")
print(f"2R/c_L   = {plan.crossing:.3f} s (sound-crossing time)")
print(f"outputs  = {plan.output_times} s")

# %% [markdown]
# ## 2. The run
#
# `runner.run` builds the particles (hexagonal close-packed lattice, Weibull flaws dealt from
# the config's seed), places the projectile just before contact, and integrates the solid-body
# SPH equations (elastic-plastic strength, Grady-Kipp fracture) with adaptive time steps,
# writing a snapshot and a diagnostics row at every output time. The first call also compiles
# the step with XLA, which is most of the ~30 s it takes here.
#
# The output directory must not hold a run already (runs are never overwritten; continue one
# with `resume=True`), so a rerun of this notebook starts from a clean directory.

# %%
out_dir = pathlib.Path("runs") / "seed-1km-500"
shutil.rmtree(out_dir, ignore_errors=True)   # a rerun of the notebook starts afresh

t0 = time.perf_counter()
res = runner.run(cfg, text, str(out_dir), progress=False)
print(f"{res['steps']} steps to t = {res['t']:g} s in {time.perf_counter() - t0:.1f} s; stop: {res['stop']}")
print("particles per body:", res["info"]["particles_per_body"])
print("snapshots:", [pathlib.Path(p).name for p in res["snapshots"]])

# %% [markdown]
# ### Diagnostics: is the run healthy, and what happens when?
#
# Every output adds a row to `diagnostics.csv` (also returned as `res["history"]`). Two things
# to check before believing any fragment: the total energy (kinetic + internal) and the
# momentum are conserved to round-off and time-integration error, and the time step did not
# collapse. Then the physics: the kinetic energy of the projectile turns into internal energy
# and into the motion of the target, while the **mass-weighted mean damage** D (0 intact,
# 1 fully fractured) rises as the stress waves sweep through the target. At this resolution
# damage spreads through most of the target within one crossing time.

# %%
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

# %% [markdown]
# ## 3. The analysis
#
# `analysis.analyze_run` takes the last snapshot, finds fragments by friends-of-friends
# (particles closer than the kernel support 2h are linked; a fragment is a connected
# component), estimates the gravitationally bound mass (Benz & Asphaug 1999: iterate the
# clump of particles slower than the clump's escape speed), writes `fragments.csv`,
# `summary.json` and figures, and returns the summary.
#
# Read the numbers with the time in mind. At 0.3 s the shattered target still touches, so
# geometric friends-of-friends sees it as one body (`largest_remnant_fof_fraction` ≈ 1), while
# most particles still move faster than the 0.6 m/s escape speed in the ringing target (a
# small `bound_mass_fraction`). Neither is the final outcome: that needs the whole
# fragmentation phase (`end_time = "auto"`) and then the gravitational reaccumulation
# (`jaxsph impact`). The laws' predictions for the final largest remnant are listed alongside
# (`M_LR_ls2012`: Leinhardt & Stewart 2012; the linear Benz-Asphaug law is negative this far
# above Q*_D, i.e. it does not apply).

# %%
# the run's materials (reference densities), eta and target name, from its config
inputs = impact_model.post_inputs(cfg)
summary = analysis.analyze_run(str(out_dir), **inputs)
# jaxsph writes its figure files with matplotlib's non-interactive Agg backend and switches to
# it; switch the notebook back to inline figures for our own plots below
# %matplotlib inline
for k, v in summary.items():
    if k != "figures":
        print(f"{k:32s} {v}")
print(sorted(p.name for p in out_dir.iterdir() if p.suffix in (".csv", ".json", ".png")))

# %% [markdown]
# `fragments.csv` has one row per fragment, largest first, in SI units (mass in kg, diameter in
# m, centre-of-mass position and velocity, spin in rad/s, mean damage). Here: the target and
# the projectile particle, which flies on at kilometres per second.

# %%
print((out_dir / "fragments.csv").read_text())

# %% [markdown]
# ## 4. Looking at the snapshots ourselves
#
# The snapshots are HDF5 files; `io.read_arrays` gives every dataset as a numpy array plus the
# attributes (time, step, the config text). The damage is stored as its cube root,
# `DIM_root_of_damage_tensile` = d with D = d³ (the variable the Grady-Kipp crack-growth
# equation evolves). We plot D in a thin slice |z| < h through the impact plane at the three
# output times: damage starts where the projectile hits (upper right, the projectile comes in
# along -x) and spreads with the stress waves.

# %%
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

# %% [markdown]
# ### The size-frequency distribution: why the damage matters for "what is a fragment"
#
# `fragments.cumulative_sfd` turns fragment diameters into the cumulative distribution N(>D),
# the quantity usually compared with asteroid families. Geometric friends-of-friends at 0.3 s
# gives two bodies. But fully fractured rock has no strength: it is rubble that merely touches.
# With `damage_threshold` only particles with D below the threshold link, so the intact pieces
# become the fragments and the rubble falls apart into single particles (each of them the
# smallest resolvable fragment, one particle of ~125 m: the resolution floor of the SFD).

# %%
last = res["snapshots"][-1]
fig, ax = plt.subplots(figsize=(6, 4.5))
for thr, style in ((None, "k.-"), (0.5, "C0-"), (0.99, "C1-")):
    a = analysis.analyze_snapshot(last, **inputs, damage_threshold=thr)
    d, n = fragments.cumulative_sfd(a["fragments"].diameter)
    label = "geometric" if thr is None else f"links only where D < {thr}"
    ax.loglog(d, n, style, drawstyle="steps-post", label=f"{label}: {a['n_fragments']} fragments")
ax.set(xlabel="fragment diameter D [m]", ylabel="N(>D)", title=f"cumulative SFD at t = {a['time']:.2f} s")
ax.legend(fontsize=8)
plt.show()

# %% [markdown]
# ### Speeds relative to the remnant
#
# Whether a piece escapes depends on its speed relative to the remnant compared with the
# escape speed (0.61 m/s). The histogram shows the mass fraction of particles per speed bin
# at 0.3 s: a wide spread from below 1 m/s (the bulk of the target, moving with the ringing
# stress waves) to km/s (the projectile and the first ejecta). The fraction above v_esc is
# large at this moment, but it is not the ejected mass: the target is still ringing one
# crossing time after contact. That is why a run normally goes on until the damage and the
# flow have settled (`end_time = "auto"`) before anyone counts escaping mass.

# %%
a = analysis.analyze_snapshot(last, **inputs, v_esc=e["v_esc_target"])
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

# %% [markdown]
# ## 5. The figures `analyze_run` wrote
#
# The same analysis as files, for scripts and the command line (`jaxsph analyze DIR`): damage
# in the impact plane, SFD with the bound mass, speeds in units of v_esc, and conservation.

# %%
for name in ("damage.png", "sfd.png", "velocities.png", "conservation.png"):
    display(Image(filename=str(out_dir / name), width=420))

# %% [markdown]
# ## Where to go from here
#
# * The full seed case: `jaxsph run` with the preset as it is (`jaxsph preset seed-1km` prints
#   the config), or `jaxsph impact` for the fragmentation phase plus reaccumulation.
# * `02_calibration.py`: the impact as a differentiable function of material parameters,
#   and fitting them.
# * `03_angle_ensemble.py`: one vmapped batch of impacts over the impact angle.
