"""The differentiable experiment's ensemble over angle and speed: one ``vmap``, sharded over devices
(``jaxsph ensemble --phase experiment``; sweeps of whole impacts are :mod:`jaxsph.impact.sweep`).

Every member shares the particles, flaws, capacities and step count of one
``experiment.Experiment``; only (angle, speed) differ, so the batch is
``jax.vmap(Experiment.run)`` over two arrays.  The batch axis is sharded over
the devices of a 1-D mesh (``jax.sharding.NamedSharding``, axis "batch"); the
batch is padded to a multiple of the device count with copies of the last
member, and the padding is dropped afterwards.

Several hosts: start one process per host with ``jax.distributed.initialize``
(JAX's own runtime; on CPU its gloo collectives) before anything else touches
JAX; ``jax.devices()`` is then the global device list, the inputs are built
with ``jax.make_array_from_callback`` (each process supplies its own shards)
and the outputs are gathered to every process with
``multihost_utils.process_allgather``.  On a GPU cluster the same call works
unchanged, one process per GPU or per node (README, "Ensembles").

Results equal the unsharded run's to round-off, which the chaotic damage
dynamics amplify (~1e-8 relative after 0.25 s on the tests' case, with XLA's
CPU flag ``--xla_cpu_experimental_ynn_fusion_type=-reduce`` that makes its
reductions batch-size-invariant; ~1e-6 without it).  The mesh uses
``AxisType.Auto`` axes (explicit axes changed constant folding in a probe).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from jaxsph import __version__
from jaxsph.io import write_csv
from jaxsph.logs import log_to, logger
from jaxsph.fit.experiment import Experiment, make_experiment
from jaxsph.impact.config import Config
from jaxsph.impact.sweep import grid
from jaxsph.fit.objectives import Observation, default_observation

SCALARS = ("largest_remnant", "mean_damage", "ejecta", "fragments")


def members(angles, speeds) -> tuple[np.ndarray, np.ndarray]:
    """The batch's (angle, speed) pairs: every angle x every speed, angle fastest (validated as
    :func:`jaxsph.impact.sweep.grid`'s)."""
    g = grid(angles, speeds, [0])
    return np.asarray([m.angle for m in g], np.float64), np.asarray([m.speed for m in g], np.float64)


def _member(exp: Experiment, obs: Observation, angle, speed):
    state, diag = exp.run({"angle": angle, "speed": speed})
    out = exp.observe(state, obs)
    out["ejecta"] = 1.0 - out["largest_remnant"]
    out["bad"] = diag["bad"] | out.pop("overflow")
    out["shortened"] = diag["shortened"]
    return out


def mesh(devices: int | None = None):
    """A 1-D mesh "batch" over the first ``devices`` of ``jax.devices()`` (all by default)."""
    devs = jax.devices()
    if devices is not None and jax.process_count() > 1:
        raise ValueError(f"devices = {devices}: with {jax.process_count()} processes the ensemble uses every "
                         f"device of every process; leave devices unset")
    if devices is not None:
        if not 1 <= devices <= len(devs):
            raise ValueError(f"devices = {devices}: this run has {len(devs)} device(s) ({devs[0].platform})")
        devs = devs[:devices]
    try:
        from jax.sharding import AxisType

        return jax.make_mesh((len(devs),), ("batch",), axis_types=(AxisType.Auto,), devices=devs)
    except (ImportError, TypeError):  # older JAX: Mesh axes are "auto" already
        return jax.sharding.Mesh(np.array(devs), ("batch",))


def run_batch(exp: Experiment, obs: Observation, angles, speeds, *, devices: int | None = None,
              shard: bool = True) -> dict:
    """Observables of every member as numpy arrays (leading axis = member).

    ``shard``: place the batch over a mesh of ``devices`` (default all); with
    ``shard=False`` the whole batch runs on the default device (the reference
    the sharded result is compared with)."""
    a = np.asarray(angles, np.float64)
    s = np.asarray(speeds, np.float64)
    n = a.size
    fn = eqx.filter_jit(jax.vmap(lambda aa, ss: _member(exp, obs, aa, ss)))
    dtype = exp.state.x.dtype
    if not shard:
        out = fn(jnp.asarray(a, dtype), jnp.asarray(s, dtype))
        return jax.tree_util.tree_map(np.asarray, out)
    m = mesh(devices)
    nd = m.devices.size
    pad = (-n) % nd
    if pad:
        a = np.concatenate([a, np.repeat(a[-1:], pad)])
        s = np.concatenate([s, np.repeat(s[-1:], pad)])
    sh = NamedSharding(m, PartitionSpec("batch"))
    put = lambda v: jax.make_array_from_callback(v.shape, sh, lambda idx: np.asarray(v[idx], dtype))
    out = fn(put(a), put(s))
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        out = multihost_utils.process_allgather(out, tiled=True)
    return jax.tree_util.tree_map(lambda v: np.asarray(v)[:n], out)


def sweep(cfg: Config, out_dir: str, *, angles, speeds=None, end_time: float, devices: int | None = None,
          progress: bool = True, margin: float = 1.5) -> dict:
    """``jaxsph ensemble``: run the sweep, write ensemble.csv / ensemble.json / ensemble.png."""
    os.makedirs(out_dir, exist_ok=True)
    with log_to(os.path.join(out_dir, "ensemble.log"), echo=progress):
        return _sweep(cfg, out_dir, angles=angles, speeds=speeds, end_time=end_time, devices=devices, margin=margin)


def _sweep(cfg, out_dir, *, angles, speeds, end_time, devices, margin):
    say = logger.info
    jax.config.update("jax_enable_x64", cfg.run.precision == "float64")
    speeds = [cfg.impact.speed] if speeds is None else speeds
    A, S = members(angles, speeds)
    wall0 = time.perf_counter()
    # the experiment is sized at the steepest member (most steps are needed head on, at the top speed)
    base = dataclasses.replace(cfg, impact=dataclasses.replace(cfg.impact, angle=float(A.min()), speed=float(S.max())))
    exp = make_experiment(base, end_time=end_time, margin=margin, log=say)
    obs = default_observation(exp.target_radius)
    nd = len(jax.devices()) if devices is None else devices
    say(f"ensemble: {A.size} members ({len(set(A))} angles x {len(set(S))} speeds), {exp.state.n} particles, "
        f"{exp.n_steps} steps each, over {nd} device(s); compiling and running ...")
    res = run_batch(exp, obs, A, S, devices=devices)
    wall = time.perf_counter() - wall0
    bad = np.nonzero(res["bad"] | res["shortened"])[0]
    if bad.size:
        raise ValueError(f"ensemble members {bad.tolist()} (angles {A[bad].tolist()}, speeds {S[bad].tolist()}) "
                           f"did not complete: neighbour or step capacity exceeded; rerun with a larger margin")
    rows = [{"angle_deg": float(A[i]), "speed_m_s": float(S[i]),
             **{k: float(res[k][i]) for k in SCALARS}} for i in range(A.size)]
    if jax.process_index() != 0:  # every process holds the gathered results; one writes them
        return {"rows": rows, "devices": nd, "wall_s": wall, "result": res}
    write_csv(os.path.join(out_dir, "ensemble.csv"), rows, list(rows[0]))
    meta = {"version": __version__, "particles": int(exp.state.n), "steps": exp.n_steps, "end_time_s": end_time,
            "devices": nd, "processes": jax.process_count(), "wall_s": wall,
            "columns": {"largest_remnant": "smooth bound mass / total (objectives.bound_clump)",
                        "mean_damage": "mass-weighted mean D", "ejecta": "1 - largest_remnant",
                        "fragments": "intact fragments (D < 0.5, friends of friends)"},
            "sfd_diameters_m": np.asarray(obs.sfd_diameters).tolist(), "sfd": res["sfd"].tolist(),
            "speed_edges_m_s": np.asarray(obs.speed_edges).tolist(), "speeds": res["speeds"].tolist()}
    with open(os.path.join(out_dir, "ensemble.json"), "w", encoding="utf-8") as f:
        json.dump(meta, f, indent=2)
    _plot(out_dir, rows, end_time)
    say(f"ensemble done in {wall:.1f} s: {out_dir}/ensemble.csv, ensemble.png")
    return {"rows": rows, "devices": nd, "wall_s": wall, "result": res}


def _plot(out_dir, rows, end_time):
    from jaxsph.plotting import pyplot, save_figure

    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.3))
    for speed in sorted({r["speed_m_s"] for r in rows}):
        sel = sorted((r for r in rows if r["speed_m_s"] == speed), key=lambda r: r["angle_deg"])
        ang = [r["angle_deg"] for r in sel]
        for ax, key, label in zip(axes, ("mean_damage", "ejecta", "fragments"),
                                  ("mean damage D", "unbound mass fraction", "intact fragments")):
            ax.plot(ang, [r[key] for r in sel], "o-", label=f"{speed:g} m/s")
            ax.set_xlabel("impact angle [deg from normal]")
            ax.set_ylabel(label)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"outcome at t = {end_time:g} s", fontsize=9)
    save_figure(fig, os.path.join(out_dir, "ensemble.png"))


__all__ = ["members", "mesh", "run_batch", "sweep", "SCALARS"]
