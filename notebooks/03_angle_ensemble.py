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
# # An angle ensemble: one vmapped batch of impacts
#
# The outcome of an impact depends strongly on its angle: a grazing projectile delivers less
# of its energy to the target than a head-on one. Because a jaxsph `Experiment` is
# a pure function of the impact speed and angle, a sweep over angles is a single `jax.vmap`:
# every member shares the particles, flaws, neighbour capacities and step count, only
# (angle, speed) differ, and the whole batch is one compiled program. On several devices the
# batch axis is sharded over them.
#
# This notebook runs the seed case (1 km basalt target, 74 m projectile, 5 km/s) at six angles
# from 0° (head on) to 75° from the surface normal, at 120 target particles over the first
# 0.25 s, and
#
# 1. plots damage, bound mass and intact fragments against the angle,
# 2. checks that a member of the batch equals the same impact run on its own,
# 3. explains the sharding, and runs the batch sharded over two (emulated) CPU devices.
#
# The resolution is far too coarse for converged numbers (the projectile is one particle); it
# shows the machinery in about two minutes on two CPU cores. Units: SI.

# %% [markdown]
# JAX fixes its device list when it starts, so the emulated devices have to be requested
# *before* `import jax`: `--xla_force_host_platform_device_count=2` splits the CPU into two
# XLA devices. Nothing below needs them (every step also works on a single device); they only
# let us show a sharded run on a laptop. Then, as always, float64 first.

# %%
import os

# two emulated CPU devices for section 4; one reduction order for sections 3 and 4 (see there)
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
                           " --xla_cpu_experimental_ynn_fusion_type=-reduce")

import jax

jax.config.update("jax_enable_x64", True)

import time

import equinox as eqx
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from jaxsph.impact import config
from jaxsph.fit import ensemble, objectives
from jaxsph.fit.experiment import Experiment, make_experiment

print(jax.devices())

# %% [markdown]
# ## 1. One experiment for every member
#
# `make_experiment` sizes the step count and the neighbour capacities from an adaptive run of
# the config's impact. All members share them, so we size the experiment at the most demanding
# member: head on (0°), where the compression and thus the number of steps are largest
# (`ensemble.sweep`, behind the CLI, does the same: smallest angle, largest speed), with a 1.5×
# step margin. The other members then finish within the capacity; `run_batch` flags any
# member that did not (`bad`, `shortened`).

# %%
raw = config.preset("seed-1km", particles=120)
raw["impact"]["angle"] = 0.0   # deg: size the experiment at the steepest member
cfg = config.validate(raw)
t0 = time.perf_counter()
exp = make_experiment(cfg, end_time=0.25, margin=1.5, log=print)
obs = objectives.default_observation(exp.target_radius)
print(f"built in {time.perf_counter() - t0:.0f} s")

# %% [markdown]
# ## 2. The batch
#
# `ensemble.members` makes the grid (every angle × every speed) and `ensemble.run_batch`
# vmaps `Experiment.run` + `Experiment.observe` over it. `shard=False` runs the whole batch on
# the default device (the reference for the sharded run in section 4).

# %%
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

# %% [markdown]
# What the columns are, and how to read them at 0.25 s:
#
# * **mean damage** D, mass-weighted: how much of the target has fractured so far;
# * **bound** (`largest_remnant`): the smooth estimate of the mass fraction gravitationally
#   bound to the remnant; `ejecta` = 1 - bound. At 0.25 s, about one sound-crossing time after
#   contact, the stress waves still shake the whole target at speeds well above its escape
#   speed (0.6 m/s), so almost nothing counts as bound *yet*. This is an early-time number, not
#   the final largest remnant, which needs the whole fragmentation phase and the gravitational
#   reaccumulation;
# * **fragments**: intact (D < 0.5) friends-of-friends pieces (a count, not differentiable).
#
# The damage is the informative column this early. Do not read a physical trend into six
# members at 120 particles, where the projectile is a single particle and the target about
# five particles across: the point here is that the whole sweep is one compiled program, and
# that the same call runs at a resolution where the trend means something.

# %%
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

# %% [markdown]
# ## 3. A member of the batch is the same impact run alone
#
# vmap must not change the physics: member 3 (45°) of the batch should equal a single
# `Experiment.run` at 45°. The batched and the single program may sum some reductions in a
# different order, a round-off difference of ~1e-16 per operation, which the damage dynamics
# amplify: at the damage time step of the default since 2026-12-25 (more, damage-limited steps)
# it reached 1e-3 in the mean damage by 0.25 s here, against < 1e-6 before. So this notebook sets
# XLA's CPU flag `--xla_cpu_experimental_ynn_fusion_type=-reduce` before JAX starts (first cell):
# reductions then use one order, and the two agree to the last bit, as in the tests.

# %%
i = int(np.nonzero(A == 45.0)[0][0])
state, diag = eqx.filter_jit(Experiment.run)(exp, {"angle": jnp.asarray(A[i]), "speed": jnp.asarray(S[i])})
single = eqx.filter_jit(Experiment.observe)(exp, state, obs)
assert not bool(diag["bad"]) and not bool(diag["shortened"])
for k in ("mean_damage", "largest_remnant", "damage", "speeds", "sfd", "fragments"):
    a, b = np.asarray(single[k], float), np.asarray(res[k][i], float)
    rel = np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-30))
    print(f"{k:16s} max relative difference {rel:.1e}")
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-12, err_msg=k)

# %% [markdown]
# ## 4. Sharding over devices
#
# How `run_batch(..., shard=True)` (the default) spreads the batch:
#
# * `ensemble.mesh()` makes a 1-D device mesh with the axis `"batch"` over `jax.devices()`
#   (or the first `devices=N`);
# * the members are padded to a multiple of the device count (copies of the last member,
#   dropped afterwards), and the angle and speed arrays are placed with
#   `NamedSharding(mesh, PartitionSpec("batch"))`: each device holds a contiguous block of
#   members;
# * the jitted vmap then runs as one SPMD program, each device integrating its own members;
#   members never communicate, so this scales with the number of devices.
#
# Here, with 2 emulated CPU devices, each runs 3 of the 6 members (on a GPU machine the same
# code uses every GPU). Without the ynn flag the numbers would agree with the unsharded batch
# only up to the same kind of amplified round-off as above (each device runs a batch of 3, and
# XLA's CPU reductions sum in an order that depends on the batch size); with it they agree to
# ~1e-16.
#
# **Several hosts:** start one process per host (or per GPU) and call, before anything else
# touches JAX, `jax.distributed.initialize(coordinator_address="HOST0:1234",
# num_processes=N, process_id=i)` (with no arguments on SLURM / Open MPI clusters).
# `jax.devices()` is then the global device list; `run_batch` builds each process's shards
# with `jax.make_array_from_callback` and gathers the results to every process
# (`multihost_utils.process_allgather`). Nothing in this notebook needs more than one device.

# %%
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

# %% [markdown]
# ## The command line
#
# The same sweep, with the experiment sized at the steepest member, sharded over every device
# (`--devices N` for fewer), writing `ensemble.csv`, `ensemble.json` and `ensemble.png`
# (`--phase experiment`; without it `jaxsph ensemble` runs whole impacts, notebook 05):
#
# ```
# jaxsph ensemble --preset seed-1km --particles 200 --angles 0,15,30,45,60,75 \
#     --phase experiment --end-time 0.25 --out DIR
# ```
#
# `--speeds 4000,5000,6000` adds a speed axis (every angle × every speed). To try the sharding
# on a CPU, set `XLA_FLAGS=--xla_force_host_platform_device_count=4` in the environment first.
