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
# # An angle sweep of whole impacts: fragmentation, handoff and reaccumulation per member
#
# A planetary scientist's angle sweep is the outcome of the *whole* impact against the angle —
# the largest remnant and the largest fragment after reaccumulation, the size-frequency
# distribution (SFD) and the ejecta speeds — as in Durda et al. (2007)'s 15°–75° series. This
# notebook runs the seed case (D = 1 km basalt target, d = 74 m basalt projectile, 5 km/s) at four
# angles from 0° (head on) to 75° from the surface normal, with three flaw realisations each
# (12 members), every member through the same chain as `jaxsph impact`:
#
# 1. the fragmentation phase (SPH) to its automatic end (damage and flow settled, ≥ 5
#    sound-crossing times),
# 2. the handoff of every particle to a sphere, and
# 3. the N-body phase (Barnes–Hut self-gravity, perfect merging),
#
# then plots M_LR/M_tot and M_LF/M_tot against the angle with the seed-to-seed spread and the
# SFDs of all members, and shows the sweep's resume.
#
# The resolution (200 target particles, a projectile of one or two particles) is far too coarse for
# converged numbers, and the N-body phase is cut to 5·10³ s (about two free-fall times
# 1/√(Gρ) ≈ 2 400 s of a basalt body) instead of the preset's day, so that the notebook runs in
# about five minutes on two CPU cores. The numbers show the machinery, not the physics; the
# same command at 2·10⁴ particles is the README's main job per member. Units: SI.

# %% [markdown]
# JAX first, with float64 (the production runs' precision); then the sweep module and the
# preset's config text. `sweep.sweep` is what `jaxsph ensemble` calls.

# %%
import jax

jax.config.update("jax_enable_x64", True)

import json
import os
import shutil
import tempfile
import time

import matplotlib.pyplot as plt
import numpy as np

from jaxsph import io
from jaxsph.impact import config, sweep

text = config.preset_text("seed-1km", particles=200)
out = os.path.join(tempfile.mkdtemp(prefix="jaxsph-sweep-"), "angles")
angles = [0.0, 25.0, 50.0, 75.0]  # deg from the surface normal

# %% [markdown]
# ## The sweep
#
# Members are ordered seed slowest and angle fastest, so the first four already span the angles.
# Each member gets its own directory `members/NNN/` with the config it ran (the base with
# `[impact] angle, speed` and `[run] seed` set), its snapshots, `outcome.json` and log; its row is
# written to `members/NNN/member.json` last, which is what marks it finished. On a CPU the
# members run one after the other in one process: the first compiles the programs (about 100 s
# here), the others reuse them.

# %%
t0 = time.perf_counter()
res = sweep.sweep(text, out, angles=angles, seeds=3, nbody_end_time=5e3, progress=False)
print(f"{len(res['rows'])} members in {time.perf_counter() - t0:.0f} s")
rows = io.read_csv(os.path.join(out, "ensemble.csv"))
print("member angle seed  M_LR/M_tot  M_LF/M_tot  bodies  median ejecta speed [m/s]  wall [s]")
for r in rows:
    print(f"{int(r['member']):6d} {r['angle_deg']:5.0f} {int(r['seed']):4d}  {r['M_LR_over_M_tot']:10.4f}  "
          f"{r['M_LF_over_M_tot']:10.4f}  {int(r['bodies']):6d}  {r['median_ejecta_speed_m_s']:25.3g}  "
          f"{r['wall_s']:8.1f}")

# %% [markdown]
# ## Outcome against angle
#
# `ensemble.json` holds, at each (angle, speed), the mean, standard deviation, minimum and
# maximum of every column over the flaw seeds; `ensemble.png` draws them (Durda et al.'s D =
# 100 km runs are drawn there only for targets within a factor 3 of their size; a 1 km target
# is in the strength regime, so they are left out here). The spread between seeds is the
# run-to-run scatter a single impact hides: at this resolution it is the lattice jitter and
# the flaws, and it is part of the answer, not noise to be averaged away silently.

# %%
meta = json.load(open(os.path.join(out, "ensemble.json")))
fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
for ax, key, label in zip(axes, ("M_LR_over_M_tot", "M_LF_over_M_tot"),
                          ("largest remnant M_LR / M_tot", "largest fragment M_LF / M_tot")):
    a = [s["angle_deg"] for s in meta["spread_over_seeds"]]
    mean = np.array([s[key]["mean"] for s in meta["spread_over_seeds"]])
    lo = np.array([s[key]["min"] for s in meta["spread_over_seeds"]])
    hi = np.array([s[key]["max"] for s in meta["spread_over_seeds"]])
    ax.fill_between(a, lo, hi, alpha=0.25, label="min-max over 3 flaw seeds")
    ax.plot(a, mean, "o-", label="mean")
    for r in rows:
        ax.plot(r["angle_deg"], r[key], "k.", ms=4)
    ax.set(xlabel="impact angle [deg from normal]", ylabel=label)
    ax.legend(fontsize=8)
fig.suptitle("seed case at 200 particles, after 5000 s of reaccumulation", fontsize=9)
plt.show()

# %% [markdown]
# ## The size-frequency distributions
#
# Every member's cumulative SFD N(>D) of its final bodies over D / D_target (`sfds.png` draws the
# same). At 200 particles one particle is a sphere of ≈ 0.17 D_target, so everything below that
# is the resolution limit; `sfd_slope` in `ensemble.csv` is fitted only over bodies of at least
# ten particle masses and is NaN where there are fewer than three such bodies.

# %%
fig, ax = plt.subplots(figsize=(5.5, 4.2))
cmap = plt.get_cmap("viridis")
for r in rows:
    bodies = io.read_csv(os.path.join(out, "members", f"{int(r['member']):03d}", "bodies.csv"))
    d = np.sort([b["diameter_m"] for b in bodies])[::-1] / 1000.0
    ax.loglog(d, np.arange(1, len(d) + 1), drawstyle="steps-post", color=cmap(r["angle_deg"] / 90), lw=0.8,
              label=f"{r['angle_deg']:g} deg" if r["seed"] == 0 else None)
ax.set(xlabel="D / D_target", ylabel="N(>D)")
ax.legend(fontsize=7, title="angle")
plt.show()

# %% [markdown]
# ## Resume
#
# A sweep killed at any point continues with `jaxsph ensemble --resume DIR` (here
# `sweep.resume`): members with `member.json` are left untouched, a member with snapshots
# continues its own fragmentation phase from the last one and reruns its handoff and N-body
# phase, a member without one starts again. To show it, we take a copy of the finished sweep,
# forget that member 4 finished and delete its last SPH snapshot, as a kill during its
# fragmentation phase would leave it, and resume: only member 4 runs, and `ensemble.csv` is the
# same as the uninterrupted sweep's, wall times aside.

# %%
cut = out + "-cut"
shutil.copytree(out, cut)
m4 = os.path.join(cut, "members", "004")
for f in ("member.json", "outcome.json"):
    os.remove(os.path.join(m4, f))
os.remove(io.snapshots(m4)[-1])
sweep.resume(cut, progress=False)
print(open(os.path.join(cut, "ensemble.log")).read().splitlines()[-3:][0])
strip = lambda rs: [{k: v for k, v in r.items() if k != "wall_s"} for r in rs]
a = strip(io.read_csv(os.path.join(out, "ensemble.csv")))
b = strip(io.read_csv(os.path.join(cut, "ensemble.csv")))
same = all(np.array_equal(np.array(list(x.values())), np.array(list(y.values())), equal_nan=True) for x, y in zip(a, b))
print("resumed ensemble.csv equals the uninterrupted one:", same and len(a) == len(b))
assert same and len(a) == len(b)

# %% [markdown]
# ## On a cluster
#
# The same sweep on several GPUs or hosts: one process per GPU (or host), each started with
# `jaxsph ensemble ... --distributed` (on SLURM, `srun` sets what `jax.distributed.initialize()`
# reads); member k runs on process k mod P, and process 0 writes the tables once every process
# has finished. README, "Ensembles of whole impacts", has the SLURM script.
