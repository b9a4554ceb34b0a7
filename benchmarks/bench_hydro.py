"""Hydro and solid RHS and step throughput (particle-updates per second), compile time, peak memory.

    python benchmarks/bench_hydro.py --n 10000 100000 [--x64] [--jaxmd] [--model hydro|solid|both]

Particles: a jittered cubic lattice (jitter 0.1 dx, seeded) of ideal gas at rest with
small random velocities, in a periodic unit cube, h = 1.2 dx, so ~56 neighbours lie within
2h (the jax-notes setup).  Each N runs in its own process so that the peak RSS
(``ru_maxrss``) belongs to that N alone.  Figures printed:

* build: one neighbour-list build (s) and its compile time;
* rhs: particle-updates/s of one RHS over a prebuilt list (N / time);
* grad: value-and-gradient of a scalar of one RHS (custom-VJP pair loop), as a
  multiple of the forward RHS time;
* step: particle-steps/s of whole predictor-corrector steps in the compiled
  loop, neighbour rebuilds amortised in (skin 0.2, rebuilt when stale);
* jax-md (``--jaxmd``, if installed): its neighbour_list update + the same
  density sum, per update, and the ratio.

``--model solid`` runs the same particles as an elastic-plastic brittle solid
(Hookean, K = 1, mu = 0.5, von Mises Y = 0.01, Grady-Kipp fracture with
N ln N Weibull flaws, cap 40 per particle, random initial S of 1e-3): the RHS
then includes the stress tensor, velocity gradient, Jaumann rate, local
strain (largest principal stress) and flaw count, and each step the yield
return mapping and damage limiter.  It also reports the gradient of one whole
step as a multiple of the forward step, and the state's bytes per particle.
``--model both`` runs hydro and solid per N and prints the ratio.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time


def run_one(n: int, x64: bool, jaxmd: bool, steps: int, cpc: int = 1, skin: float = 0.2,
            kind: str = "hydro", vrms: float = 0.01) -> dict:
    import jax

    jax.config.update("jax_enable_x64", x64)
    import jax.numpy as jnp
    import numpy as np

    from jaxsph.sph import neighbors
    from jaxsph.sph.equations import Hydro, TimeStepCriteria
    from jaxsph.sph.integrate import PredictorCorrector
    from jaxsph.materials.library import MaterialSet, gas
    from jaxsph.sph.simulate import advance
    from jaxsph.space import periodic_box
    from jaxsph.state import make_state

    side = int(round(n ** (1 / 3)))
    n = side**3
    dx = 1.0 / side
    rng = np.random.default_rng(0)
    g = (np.arange(side) + 0.5) * dx
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    x = x + rng.uniform(-0.1 * dx, 0.1 * dx, x.shape)
    v = rng.normal(0, vrms, x.shape)
    state = make_state(x, v, dx**3, 1.0, 1.0, 1.2 * dx)
    model = Hydro(MaterialSet((gas(5 / 3),)), space=periodic_box((0, 0, 0), (1, 1, 1)),
                  timestep=TimeStepCriteria(courant=0.3))
    if kind == "solid":
        import dataclasses

        from jaxsph.solids import fracture, solid
        from jaxsph.materials.library import elastic_solid

        mats = MaterialSet((elastic_solid(1.0, 0.5, 1.0, yield_stress=1e-2, weibull_k=1e8 / n, weibull_m=9.0),))
        S = rng.normal(0, 1e-3, (n, 3, 3))
        S = S + S.transpose(0, 2, 1)
        S = S - np.trace(S, axis1=1, axis2=2)[:, None, None] / 3 * np.eye(3)
        state = dataclasses.replace(solid.prepare(state), S=jnp.asarray(S, state.x.dtype))
        state = fracture.assign_flaws(state, jax.random.PRNGKey(0), mats, max_flaws=40)
        model = solid.Solid(mats, space=model.space, fracture=fracture.GradyKipp(),
                            timestep=TimeStepCriteria(courant=0.3))
    out = {"n": n, "dtype": "float64" if x64 else "float32", "cells_per_cutoff": cpc, "skin": skin, "model": kind,
           "vrms": vrms}
    out["state_bytes_per_particle"] = sum(np.asarray(a).nbytes for a in jax.tree_util.tree_leaves(state)) / n

    t0 = time.perf_counter()
    spec, nl = neighbors.allocate(model.space, state.x, state.h, state.active, skin_fraction=skin,
                                  cells_per_cutoff=cpc)
    out["allocate_s"] = time.perf_counter() - t0
    out["mean_neighbours_in_list"] = float(jnp.mean(nl.count))
    out["max_neighbours"] = spec.max_neighbors

    def timeit(fn, reps=3):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(reps):
            jax.block_until_ready(fn())
        return first, (time.perf_counter() - t0) / reps

    build = jax.jit(lambda x: neighbors.build(spec, model.space, x, state.h, state.active))
    first, per = timeit(lambda: build(state.x))
    out["build_compile_s"], out["build_s"] = first - per, per
    rhs = jax.jit(lambda s, l: model.rhs(s, l))
    first, per = timeit(lambda: rhs(state, nl))
    out["rhs_compile_s"], out["rhs_s"] = first - per, per
    out["rhs_updates_per_s"] = n / per
    # in-list pairs per second (K slots actually holding a neighbour)
    out["rhs_pairs_per_s"] = float(jnp.sum(nl.count)) / per

    # reverse mode: value-and-gradient of a scalar of one RHS, against the RHS alone
    def rhs_loss(x, v, u):
        import dataclasses

        d, _ = model.rhs(dataclasses.replace(state, x=x, v=v, u=u), nl)
        return jnp.sum(d.v * d.v) + jnp.sum(d.u)

    vg = jax.jit(jax.value_and_grad(rhs_loss, argnums=(0, 1, 2)))
    first, per = timeit(lambda: vg(state.x, state.v, state.u))
    out["grad_rhs_s"] = per
    out["grad_over_forward"] = per / out["rhs_s"]

    stepper = PredictorCorrector()
    carry = stepper.init(model, state, nl)

    # reverse mode through one whole step (RHS, EOS, yield, damage, integrator)
    import dataclasses as _dc

    def step_loss(v):
        new, _, _, _ = stepper.step(model, _dc.replace(state, v=v), nl, carry, jnp.asarray(1e30, state.x.dtype))
        return jnp.sum(new.v * new.v) + jnp.sum(new.u)

    fwd = jax.jit(step_loss)
    _, out["step_forward_s"] = timeit(lambda: fwd(state.v))
    gstep = jax.jit(jax.grad(step_loss))
    _, out["grad_step_s"] = timeit(lambda: gstep(state.v))
    out["grad_step_over_forward"] = out["grad_step_s"] / out["step_forward_s"]
    t = jnp.zeros((), state.x.dtype)
    args = (model, stepper, spec, state, nl, carry, t, 1e30, steps, jnp.int32(0))
    t0 = time.perf_counter()
    res = advance(*args)
    jax.block_until_ready(res)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    s2, nl2, c2, st = advance(*args)
    jax.block_until_ready(st.t)
    wall = time.perf_counter() - t0
    out["step_compile_s"] = first - wall
    out["steps"] = int(st.step)
    out["step_rebuilds"] = int(st.rebuilds)
    out["particle_steps_per_s"] = n * int(st.step) / wall

    if jaxmd:
        try:
            from jax_md import partition, space

            disp, _ = space.periodic(1.0)
            rc = 2 * 1.2 * dx
            box = 1.0
            nf = partition.neighbor_list(disp, box, rc, dr_threshold=0.0, format=partition.Dense,
                                         capacity_multiplier=1.25, disable_cell_list=False)
            xj = jnp.asarray(x, state.x.dtype)
            nbrs = nf.allocate(xj)
            kern = model.kernel

            @jax.jit
            def md_update_and_density(xx, nbrs):
                nbrs = nbrs.update(xx)
                idx = nbrs.idx
                mask = idx < xx.shape[0]
                j = jnp.where(mask, idx, 0)
                d = xx[:, None, :] - xx[j]
                r = jnp.sqrt(jnp.sum(d * d, -1) + 1e-30)
                w = jnp.where(mask, kern.w(r, 1.2 * dx), 0.0)
                return nbrs, jnp.sum(w, 1) * dx**3

            first, per = timeit(lambda: md_update_and_density(xj, nbrs))
            out["jaxmd_update_density_s"] = per
            out["jaxmd_updates_per_s"] = n / per
            out["ratio_step_vs_jaxmd"] = out["particle_steps_per_s"] / out["jaxmd_updates_per_s"]
            out["ratio_rhs_vs_jaxmd"] = out["rhs_updates_per_s"] / out["jaxmd_updates_per_s"]
        except Exception as exc:  # the peer is optional
            out["jaxmd_error"] = repr(exc)[:200]
    out["peak_rss_MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[10_000, 100_000])
    ap.add_argument("--x64", action="store_true", help="float64 (default float32)")
    ap.add_argument("--jaxmd", action="store_true", help="also time jax-md's neighbour list + density sum")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--cells-per-cutoff", type=int, default=1)
    ap.add_argument("--skin", type=float, default=0.2)
    ap.add_argument("--model", choices=["hydro", "solid", "both"], default="hydro")
    ap.add_argument("--vrms", type=float, default=0.01,
                    help="rms of the random initial velocities (sound speed ~1); larger values force list rebuilds")
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.one:
        print(json.dumps(run_one(a.n[0], a.x64, a.jaxmd, a.steps, a.cells_per_cutoff, a.skin, a.model, a.vrms)))
        return
    kinds = ["hydro", "solid"] if a.model == "both" else [a.model]
    last_hydro = None
    for n, kind in [(n, k) for n in a.n for k in kinds]:
        cmd = [sys.executable, __file__, "--one", "--n", str(n), "--steps", str(a.steps), "--model", kind,
               "--vrms", str(a.vrms),
               "--cells-per-cutoff", str(a.cells_per_cutoff), "--skin", str(a.skin)]
        cmd += ["--x64"] if a.x64 else []
        cmd += ["--jaxmd"] if a.jaxmd else []
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            print(f"N={n}: failed\n{res.stderr[-2000:]}")
            continue
        r = json.loads(res.stdout.strip().splitlines()[-1])
        if kind == "hydro":
            last_hydro = r
        print(f"[{kind}] N={r['n']:>8} {r['dtype']}: rhs {r['rhs_updates_per_s']:.3e} updates/s "
              f"({r['rhs_pairs_per_s']:.2e} pairs/s, {r['mean_neighbours_in_list']:.0f} nbrs/list, K={r['max_neighbours']}); "
              f"build {r['build_s']:.3f} s; step {r['particle_steps_per_s']:.3e} particle-steps/s "
              f"({r['steps']} steps, {r['step_rebuilds']} rebuilds); compile rhs {r['rhs_compile_s']:.1f} s, "
              f"step {r['step_compile_s']:.1f} s; peak RSS {r['peak_rss_MiB']:.0f} MiB")
        if "jaxmd_updates_per_s" in r:
            print(f"           jax-md update+density {r['jaxmd_updates_per_s']:.3e} updates/s; "
                  f"ratio step/jax-md {r['ratio_step_vs_jaxmd']:.1f}, rhs/jax-md {r['ratio_rhs_vs_jaxmd']:.1f}")
        elif "jaxmd_error" in r:
            print(f"           jax-md: {r['jaxmd_error']}")
        print(f"           grad(RHS) {r['grad_rhs_s']:.3f} s = {r['grad_over_forward']:.1f}x the forward RHS; "
              f"grad(step) = {r['grad_step_over_forward']:.1f}x the forward step; state "
              f"{r['state_bytes_per_particle']:.0f} B/particle, peak RSS {r['peak_rss_MiB'] * 1024**2 / r['n']:.0f} "
              f"B/particle")
        if kind == "solid" and a.model == "both" and last_hydro and last_hydro["n"] == r["n"]:
            print(f"           solid/hydro time per particle-update: RHS "
                  f"{last_hydro['rhs_updates_per_s'] / r['rhs_updates_per_s']:.2f}x, step "
                  f"{last_hydro['particle_steps_per_s'] / r['particle_steps_per_s']:.2f}x")
        print("           " + json.dumps(r))


if __name__ == "__main__":
    main()
