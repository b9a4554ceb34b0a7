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
# # How far into an impact a gradient means something
#
# jaxsph differentiates a whole SPH impact, but a derivative is only useful if it describes
# how the outcome *trends* with a parameter. This notebook measures where that stops for the
# seed impact (1 km basalt target, 5 km/s, 45°) and why:
#
# 1. **The Lyapunov plot.** Run the impact at a shear modulus μ and at μ(1 + δ) with δ = 1e-9
#    and watch the difference of the damage field grow with the horizon T. While it grows
#    linearly with δ it *is* the derivative; its exponential growth rate (the finite-time
#    Lyapunov exponent of the damage dynamics) says how fast a reverse-mode gradient loses its
#    meaning. Three crack-growth laws are compared: Benz & Asphaug's (rate ∝ n_act, the
#    number of active flaws), OpenSPH's (∝ n_act^(1/3)) and the seed's continuum Grady–Kipp
#    rate, chosen with the config keys `physics.damage_rate` and `physics.flaw_count_exponent`.
# 2. **Reverse mode against the trend.** At a short and a long horizon, the reverse-mode
#    derivative of the mean damage beside a central difference of δ = 3 % (the trend), for two
#    flaw realisations.
# 3. **What `jaxsph calibrate` does about it.** Its default estimator (`gradient = "auto"`)
#    checks reverse mode against a central difference and falls back to the gradient of a
#    smoothed loss when they disagree; a short twin fit shows the check and the trajectory.
#
# The resolution here (≈200 particles) is far below a production run, so the numbers are
# smaller than BENCHMARKS.md's 516-particle ones (issue 17 sections) but show the same thing.
# Run time: about 11 minutes on two CPU cores (mostly compilation: each law and each flaw
# realisation compiles its own programs). Units: SI.

# %%
import jax

jax.config.update("jax_enable_x64", True)   # first: differences of 1e-9 need float64

import csv
import dataclasses
import math
import pathlib

import equinox as eqx
import jax.numpy as jnp
import matplotlib.pyplot as plt

from jaxsph.fit import calibrate
from jaxsph.fit.experiment import Experiment, make_experiment
from jaxsph.impact import config

jax.config.update("jax_compilation_cache_dir", str(pathlib.Path("jax-cache").resolve()))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

PARTICLES = 200
HORIZONS = [0.05, 0.1, 0.15, 0.2, 0.25]   # s after the start (contact is at ~0.02 s)
LAWS = {                                   # label -> [physics] keys
    "Benz & Asphaug, n_act": {},
    "OpenSPH, n_act^(1/3)": {"flaw_count_exponent": 1.0 / 3.0},
    "continuum Grady-Kipp": {"damage_rate": "continuum"},
}


def impact_config(physics=None, seed=0):
    """The seed preset at PARTICLES particles, with [physics] overrides and a flaw seed."""
    raw = config.preset("seed-1km", PARTICLES)
    raw.setdefault("physics", {}).update(physics or {})
    raw["run"]["seed"] = seed
    return config.loads(config.to_text(raw))


def mean_damage(state):
    """Mass-weighted mean damage D of the particles still in the run."""
    w = jnp.where(state.active, state.m, 0.0)
    return jnp.sum(w * state.D) / jnp.sum(w)


run = eqx.filter_jit(Experiment.run)

# %% [markdown]
# ## 1. The Lyapunov plot
#
# `make_experiment` freezes the impact into a fixed-length scan sized for the longest horizon;
# `dataclasses.replace(exp, end_time=T)` stops it earlier without recompiling. For each law and
# horizon: S_D = rms over particles of [D(μ(1 + δ)) − D(μ)] / δ, the finite-difference
# |dD/d ln μ| per particle.

# %%
DELTA = 1e-9
growth = {}


def measure(label):
    """S_D at every horizon for one crack-growth law (one cell per law: each compiles its own programs)."""
    exp = make_experiment(impact_config(LAWS[label]), end_time=HORIZONS[-1])
    mu = exp.defaults["shear_modulus"]
    rows = []
    for T in HORIZONS:
        e = dataclasses.replace(exp, end_time=T)
        s0, d0 = run(e, {})
        s1, _ = run(e, {"shear_modulus": jnp.asarray(mu * (1 + DELTA))})
        assert not bool(d0["bad"]) and not bool(d0["shortened"])
        rows.append((T, float(mean_damage(s0)), float(jnp.sqrt(jnp.mean((s1.D - s0.D) ** 2))) / DELTA))
    growth[label] = rows
    print(label + ":  " + "  ".join(f"T = {T:g} s: <D> = {d:.3f}, S_D = {s:.3g}" for T, d, s in rows))
    # drop this law's compiled programs, or a long session runs out of memory mappings
    # (Linux's vm.max_map_count, 65 530 by default: ~11 000 per law here)
    jax.clear_caches()
    return exp.state.n


n_particles = measure("Benz & Asphaug, n_act")

# %%
measure("OpenSPH, n_act^(1/3)")

# %%
measure("continuum Grady-Kipp")

# %%
fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4))
for label, rows in growth.items():
    T = [r[0] for r in rows if r[2] > 0]
    S = [r[2] for r in rows if r[2] > 0]
    ax.semilogy(T, S, marker="o", label=label)
    rates = [(a + b) / 2 for a, b in zip(T, T[1:])], [math.log(y / x) / (b - a)
                                                    for (a, x), (b, y) in zip(zip(T, S), zip(T[1:], S[1:]))]
    bx.plot(*rates, marker="o", label=label)
ax.set(xlabel="horizon T [s]", ylabel="S_D = rms dD / d ln mu (delta = 1e-9)",
       title=f"seed impact, {n_particles} particles")
bx.axhline(0.0, color="grey", lw=0.5)
bx.set(xlabel="horizon T [s]", ylabel="finite-time growth rate [1/s]",
       title="growth rate of the perturbation between horizons")
ax.legend(fontsize=8)
plt.tight_layout()
plt.show()

# %% [markdown]
# A straight rising line on the left is exponential growth: an e-fold every 1/λ seconds. A
# gradient is useful while S_D stays of order one; where S_D has grown by many orders the
# perturbation of 1e-9 has become a change of order one in some particles' damage, and the
# reverse-mode derivative (the exact derivative of *this* trajectory) describes a ripple, not
# the trend. The growth rate levelling off or falling means the perturbation has saturated.
# All three laws grow; OpenSPH's n_act^(1/3) growth later and more slowly. The common cause
# is the feedback of damage on stress (a damaged particle sheds its load onto its neighbours),
# strain-softening localisation, rather than the discreteness of the flaws: the continuum rate
# has no flaw count in it and grows as fast.
#
# ## 2. Reverse mode against the trend
#
# The derivative of the mean damage with respect to ln μ, by reverse mode through the whole
# scan (two-level checkpointing keeps the memory at about the square root of the step count)
# and by a central difference of δ = 3 %, for two flaw realisations.

# %%
def damage_at(ln_mu, exp):
    return mean_damage(Experiment.run(exp, {"shear_modulus": jnp.exp(ln_mu)})[0])


grad_at, value_at = eqx.filter_jit(jax.grad(damage_at)), eqx.filter_jit(damage_at)
table = {}
for seed in (1, 2):
    exp = make_experiment(impact_config(seed=seed), end_time=0.25)   # sized once, stopped early below
    ln_mu = jnp.log(jnp.asarray(exp.defaults["shear_modulus"]))
    for T in (0.15, 0.25):
        e = dataclasses.replace(exp, end_time=T)
        table[T, seed] = (float(grad_at(ln_mu, e)),
                          float((value_at(ln_mu + 0.03, e) - value_at(ln_mu - 0.03, e)) / 0.06))
    jax.clear_caches()
for (T, seed), (rev, cd) in sorted(table.items()):
    print(f"T = {T:4g} s, flaw seed {seed}: reverse mode {rev: .4g}   central difference (3 %) {cd: .4g}")

# %% [markdown]
# At 0.15 s damage has just begun at this resolution (section 1: S_D ≈ 0.05, the perturbation is
# still small). At 0.25 s reverse mode is off by orders of magnitude, with a random sign (measured
# when this notebook was written: −7.4e8 and −2.8e6), while the trend is the same for both
# realisations (0.48 and 0.43). Averaging the pathwise derivative over flaw
# realisations would need astronomically many runs at this growth rate (BENCHMARKS.md: ~1e39 for
# 20 % at 516 particles).
#
# ## 3. What the calibration does about it
#
# A twin fit of the Weibull exponent m (start 7, truth 9) to the observables at 0.25 s, with the
# default `gradient = "auto"`: reverse mode, checked at the first iteration against a central
# difference of step `check_sigma` = 1e-3 (in ln m) along one random direction. The check disagrees, the
# log says so, and the fit continues with the smoothed estimator (2n + 1 = 3 runs per gradient
# for one parameter). `trajectory.csv` records the estimator and the check.

# %%
TWIN = """
[calibration]
run = "seed-1km"
particles = 120
end_time = 0.25
iterations = 4
learning_rate = 0.08

[calibration.parameters.weibull_m]
start = 7.0
lower = 2.0
upper = 20.0

[calibration.objective]
damage = 1.0
speeds = 1.0
sfd = 1.0

[calibration.reference]
kind = "twin"
truth = { weibull_m = 9.0 }
"""
out = pathlib.Path("twin-auto")
result = calibrate.calibrate(calibrate.loads(TWIN), TWIN, str(out), progress=False)
print((out / "calibrate.log").read_text())
with open(out / "trajectory.csv", newline="") as f:
    traj = list(csv.DictReader(f))
for r in traj:
    print(f"iteration {r['iteration']}: loss {float(r['loss']):.4f}, m = {float(r['weibull_m']):.3f}, "
          f"estimator {r['estimator']}, check: reverse {r['check_reverse']}, central {r['check_central']}")

# %%
fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.5))
it = [int(r["iteration"]) for r in traj]
ax.semilogy(it, [float(r["loss"]) for r in traj], marker="o")
ax.set(xlabel="iteration", ylabel="loss", title="twin fit at 0.25 s, gradient = \"auto\"")
bx.plot(it, [float(r["weibull_m"]) for r in traj], marker="o", label="fit")
bx.axhline(9.0, color="k", ls="--", label="truth")
bx.set(xlabel="iteration", ylabel="Weibull m", title="the parameter")
bx.legend()
plt.tight_layout()
plt.show()

# %% [markdown]
# The fit moves towards the truth on the smoothed gradient. What is **not** available yet is a
# first-order (autodiff-based) gradient of an outcome at the *settled* end of the fragmentation
# phase (≥ 5 sound-crossing times, about 1.1 s here): none of the crack-growth laws above keeps
# its tangent bounded that long. README, "Where gradients stop meaning anything", keeps the
# measured state of this.
