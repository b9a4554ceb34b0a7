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
# # Calibration: a twin experiment
#
# Material parameters of asteroids (Weibull flaw statistics, moduli, strength) are poorly
# known; jaxsph can fit them to observed outcomes because the impact is a *differentiable*
# function of its parameters. This notebook shows the pieces and a short fit, on the
# **twin-experiment** idea: generate the "observations" with the model itself at known
# parameter values (the *truth*), start a fit somewhere else, and see whether it finds the
# truth again. A twin tests the machinery (differentiable forward run, smooth observables,
# loss, optimiser) and whether the observables constrain the parameter at all, without the
# question of whether the model is right.
#
# The parameter here is the **Weibull exponent m** of the basalt's flaw distribution: the
# number of flaws per m³ that activate below a tensile strain ε is n(ε) = k ε^m (k = 4e35 m⁻³,
# m = 9 for Benz & Asphaug's basalt). Strains are far below 1, so a smaller m means many more
# flaws at a given strain: earlier cracking, more damage.
#
# **Physics caveat: gradients are meaningful only over the early part of the impact.** At 500
# particles, gradients of damage and velocity observables agree with finite differences up to
# about 0.08-0.1 s after contact. Later, the damage dynamics are chaotic (every activated flaw
# makes the crack-growth rate jump, which feeds back through the stress): two runs with
# parameters differing by 1e-6 end up measurably different, single-trajectory gradients grow
# to 1e4-1e15 and stop meaning anything. So we simulate only the first **0.08 s**, and a
# calibration fits that early phase (README, "Where gradients stop meaning anything").
#
# Run time: about 3-4 minutes on two CPU cores, mostly XLA compiling the forward and the
# reverse (gradient) programs. Units: SI.

# %%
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

from jaxsph.fit import calibrate, objectives
from jaxsph.impact import config
from jaxsph.fit.experiment import Experiment, make_experiment

f64 = lambda v: jnp.asarray(v, jnp.float64)   # see the note on weak types below

# keep compiled XLA programs on disk: a rerun of this notebook skips most of its compilation,
# and the fit in section 5 can load the gradient program compiled in section 4
jax.config.update("jax_compilation_cache_dir", str(pathlib.Path("jax-cache").resolve()))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

# %% [markdown]
# ## 1. Freezing the impact into a pure function
#
# An adaptive SPH run makes discrete decisions: how many particles, which flaws each one gets,
# how many neighbours fit in the list, how many time steps. None of these can be
# differentiated. `make_experiment` fixes them all once, from an adaptive run at the config's
# values, and returns an `Experiment`: `Experiment.run(params)` maps a dict of continuous
# parameters (here `weibull_m`; also moduli, yield stress, Weibull k, Tillotson A and B, impact
# speed and angle) to the state at `end_time`, as a fixed-length `lax.scan` that JAX can
# compile, vmap and differentiate in reverse mode.
#
# * `margin=1.5`: other parameters may need more steps than the config's values; the scan gets
#   1.5× the adaptive step count as capacity (later steps are no-ops once `end_time` is
#   reached, and `run` reports `shortened` if it was not).
# * `check=[...]`: parameter points at which the capacities must also suffice; we pass the
#   ends of the scan below, so that every run in this notebook is valid.
#
# Why 500 particles and not fewer: with 300 particles the lattice is coarser and contact
# happens later; at 0.08 s the damage is still exactly zero and every observable is flat in m
# (nothing to fit). We check below that damage has started.

# %%
END = 0.08   # s: the early, non-chaotic part of the impact
cfg = config.validate(config.preset("seed-1km", particles=500))
t0 = time.perf_counter()
exp = make_experiment(cfg, end_time=END, margin=1.5, check=[{"weibull_m": 6.5}, {"weibull_m": 12.0}],
                      log=print)
print(f"built in {time.perf_counter() - t0:.0f} s; target radius {exp.target_radius:g} m; "
      f"config values: weibull_m = {exp.defaults['weibull_m']:g}, weibull_k = {exp.defaults['weibull_k']:.3g} m^-3")
obs = objectives.default_observation(exp.target_radius)

# %% [markdown]
# ## 2. One forward run and its observables
#
# `Experiment.observe` reduces the final state to the observables a fit compares, each a
# *smooth* relaxation of a discrete quantity, because a gradient needs a function that changes
# continuously with the state:
#
# * `damage`: mass fraction per damage bin; the bin edges are blurred by sigmoids of width
#   0.02 in D. (So undamaged material, D = 0, puts ~38 % of its mass into the bin starting at
#   D = 0.01: the histogram is a blurred one. Reference and prediction are blurred the same
#   way, so they remain comparable.)
# * `speeds`: mass fraction of the material not bound to the remnant, per speed bin [m/s]
#   relative to the remnant (edges blurred in ln s);
# * `sfd`: the cumulative number N(>D) of intact fragments (friends-of-friends among particles
#   with D < 0.5, each weighted by a smooth "intact" weight) at diameters D [m];
# * `largest_remnant` (smooth bound mass / total mass), `mean_damage`, and `fragments` (a plain
#   count, for reports: not differentiable).
#
# A note on **weak types**: `jnp.asarray(9.0)` is a *weakly typed* float64, `jnp.asarray(9.0,
# jnp.float64)` a strongly typed one, and JAX compiles a separate program for each. We pass
# strongly typed values (`f64`) throughout, so the programs `make_experiment` compiled are
# reused.

# %%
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

# %% [markdown]
# ## 3. The loss as a function of m
#
# The observables at m = 9 are our twin "observations". `objectives.loss_terms` gives one
# dimensionless squared misfit per observable: for the histograms the mean over bins of
# (ln(h + 1e-4) - ln(h_ref + 1e-4))², i.e. relative misfits, saturating below 1e-4 of the mass;
# for the SFD the mean of (ln(1 + N) - ln(1 + N_ref))². As in `calibration/twin-weibull.toml`
# the loss is the sum of the sfd, speeds and damage terms (the largest-remnant term gets weight
# 0).
#
# A scan over m shows what any optimiser will face. Each point is one forward run of the
# already compiled program (about a second). A run is only usable when it did not report
# `bad`: the step count and the neighbour list are frozen, and if some step moves particles
# farther than the list's skin covers (or a list overflows), the result is flagged; such
# points are left out (and a fit stops at one with an error).

# %%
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

# %% [markdown]
# What the scan says:
#
# * The loss is exactly zero at the truth and rises steeply below it: fewer flaws activate as m
#   grows, so the mean damage at 0.08 s falls by orders of magnitude between m = 6.5 and 12.
# * Above m ≈ 9.5 the loss **flattens**: the damage (right) becomes so small that it no longer
#   changes any observable by more than the misfit's floor, and the loss stays at the misfit
#   of "no damage" against the twin's small but finite damage. A fit started there sees almost
#   no gradient.
# * So the observables do constrain m near the truth, and a short fit should start within
#   reach of it, from below. The full twin fit (`calibration/twin-weibull.toml`) starts 30 %
#   off in two parameters and takes 40 iterations.
#
# ## 4. The gradient, checked against finite differences
#
# `jax.grad` differentiates the whole scan of ~60 SPH steps in reverse mode (with
# checkpointing, so memory stays bounded). Before trusting a fit, compare it with central
# differences at a few step sizes: agreement means both that the smooth model is
# differentiated correctly and that we are still in the non-chaotic regime, where the
# difference quotient does not depend on its step. (Past ~0.15 s it would: the README lists
# finite differences of -16 at a step of 1e-5 and 0.4 at 1e-3 while the gradient is ~1e4 or
# more.)
#
# We differentiate exactly the objective the fit in section 5 minimises, built from its
# configuration (a TOML text, the schema of `calibration/twin-weibull.toml`):
#
# * `calibrate.make_transform`: the optimisation variable θ = ln m (positive parameters are
#   fitted in log space, so steps are relative and m stays positive), bounds in θ;
# * the reference goes through `reference.csv`, the file format real observations come in
#   (one row per bin, SI units named per row), written and read back by `calibrate`;
# * `calibrate.make_loss`: θ -> weighted sum of `loss_terms`, with the observables and the
#   run's diagnostics as auxiliary output.
#
# The reverse program takes ~40 s to compile; the finite differences reuse the compiled
# forward program of the scan, and dL/dm = (dL/dθ) / m.

# %%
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
tf = calibrate.make_transform(ccfg.parameters)

ref_path = pathlib.Path("runs") / "twin-reference.csv"
ref_path.parent.mkdir(exist_ok=True)
calibrate.write_reference(str(ref_path), obs, ref)
print("\n".join(ref_path.read_text().splitlines()[:6]), "\n...")
obs_file, ref_file = calibrate.read_reference(str(ref_path))

fit_loss = calibrate.make_loss(exp, obs_file, ref_file, ccfg.objective, tf)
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

# %% [markdown]
# The step-size study is the point: the large step (1e-2) is off by its truncation error, the
# smaller ones converge to the gradient. That is what "the gradient means something" looks
# like; in the chaotic regime the difference quotients would not converge at all.
#
# ## 5. A short fit with `calibrate`
#
# `jaxsph.fit.calibrate` does all of the above from the configuration: it builds the experiment,
# generates the twin reference at `truth` (into the fit's `reference.csv`), and minimises the
# loss with optax. Adam's learning rate is a step in θ = ln m, i.e. a relative step (0.04:
# about 4 % per iteration), and bounds are enforced by projection after every step.
#
# The configuration is `calibration/twin-weibull.toml` made small: one parameter instead of
# two, a start 11 % below the truth instead of 30 % off, 6 iterations, Adam instead of
# L-BFGS, and Benz & Asphaug's growth law at a shorter horizon. Each iteration is a forward
# plus a reverse run (a few seconds); the first one compiles the gradient program, which the
# compilation cache of the first cell may let the fit load from section 4 instead.

# %%
fit_dir = pathlib.Path("runs") / "twin-weibull-mini"
shutil.rmtree(fit_dir, ignore_errors=True)   # calibrate never overwrites a fit

t0 = time.perf_counter()
result = calibrate.calibrate(ccfg, TOML, str(fit_dir), progress=False)
print(f"fit in {time.perf_counter() - t0:.0f} s; stop: {result['stop']}; best loss {result['best_loss']:.3e}")
print(f"result: weibull_m = {result['params']['weibull_m']:.4f} (truth {M_TRUE:g}, start {M0:g})")

# %% [markdown]
# `trajectory.csv` has one row per iteration: the loss, each term, the parameter, the gradient
# norm (in θ = ln m) and the wall time. Adam's steps have a roughly fixed size (the learning
# rate) and carry momentum, so near the minimum it may step past the truth before turning
# back.

# %%
with open(fit_dir / "trajectory.csv", newline="") as f:
    rows = list(csv.DictReader(f))
print(f"{'iter':>4s} {'loss':>11s} {'weibull_m':>10s} {'|grad|':>10s} {'wall [s]':>8s}")
for r in rows:
    print(f"{int(r['iteration']):4d} {float(r['loss']):11.3e} {float(r['weibull_m']):10.4f} "
          f"{float(r['grad_norm']):10.3e} {float(r['wall_s']):8.1f}")
print(sorted(p.name for p in fit_dir.iterdir()))

# %% [markdown]
# The figures `calibrate` writes: the loss and its terms per iteration, the parameter against
# the truth, and the fitted observables against the reference.

# %%
for name in ("loss.png", "parameters.png", "fit.png"):
    display(Image(filename=str(fit_dir / name)))

# %% [markdown]
# ## Where to go from here
#
# * The full twin fit, two parameters (m and the shear modulus) from 30 % off, 40 iterations:
#   `jaxsph calibrate calibration/twin-weibull.toml --out runs/twin-weibull` (resumable with
#   `--resume`).
# * Real data: `[calibration.reference] kind = "file"` with a `reference.csv` (columns
#   `observable, lower, upper, unit, value`, SI units per row).
# * Fitting the *final* fragment distribution of a whole fragmentation phase is beyond a
#   single-trajectory gradient (the chaos above); it needs an ensemble-averaged objective.
