"""Where one solid step of the seed case spends its time (issue 16).

    python benchmarks/profile_step.py --particles 10000 [--precision float64] [--warm 0.06] [--steps 100]
        [--json OUT.json]

The seed preset (1 km basalt target, 37 m projectile, 5 km/s, 45 deg) at N target particles is run
with ``jaxsph run``'s own pieces to ``--warm`` seconds (the projectile inside the target, cracks
growing), then each part of a predictor-corrector step is compiled on its own and timed on that state
(median of repeats, after a warm-up call):

    list build        ``neighbors.build`` (and how often the run rebuilds: rebuilds / steps)
    staleness check   ``neighbors.staleness`` (twice per step in the loop)
    EOS               pressure and sound speed of every particle (``model.thermo``)
    pair pass         the RHS minus the same RHS over a one-slot list (the one fused gather loop)
    RHS, rest         the RHS over a one-slot list: EOS, stress, yield inputs, flaw activation, dS/dt
    time step         the criteria's reductions (``model.time_step``)
    constrain         yield return map, damage limiter, h bounds (twice per step)
    bookkeeping       the stepper's step minus its RHS, time step and two constrains
    loop              ``Adaptive.advance`` per step minus the stepper's step (rebuild decisions,
                      checks, selects; list builds amortised)
    host round trips  ``simulate`` per step minus ``Adaptive.advance`` per step over the same steps

and compile times are measured separately (first call minus a warm call).  The pair pass is also
expressed against the machine's measured gather ceiling (``../shared/reference/jax-notes.md``:
~26 M random float64 elements/s from jax on these cores): pairs per second and gathered elements per
second (pairs x fields gathered per neighbour).  Peak memory is the process's maximum RSS.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import statistics
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

GATHER_CEILING = 26e6  # random float64 elements/s gathered from jax on this machine kind (jax-notes.md)


def _timed(fn, *args, repeats: int):
    """(compile + first call [s], median warm call [s]) of a jitted ``fn``."""
    f = eqx.filter_jit(fn)
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        runs.append(time.perf_counter() - t0)
    warm = statistics.median(runs)
    return first - warm, warm


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--particles", type=int, default=10000)
    ap.add_argument("--precision", choices=["float64", "float32"], default="float64")
    ap.add_argument("--warm", type=float, default=0.06,
                    help="simulated time to run before profiling [s] (contact is at ~0.03-0.05 s)")
    ap.add_argument("--steps", type=int, default=100, help="steps of the loop and driver measurements")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", help="write the figures to this file")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", args.precision == "float64")

    from jaxsph.impact import config
    from jaxsph.impact.model import model_of, plan, scene_of, stepper_of
    from jaxsph.sph import neighbors
    from jaxsph.sph.engine import Adaptive
    from jaxsph.sph.simulate import simulate

    raw = config.preset("seed-1km", args.particles)
    raw["run"]["precision"] = args.precision
    text = config.to_text(raw)
    cfg = config.loads(text)
    p = plan(cfg, text)
    dtype = np.float64 if args.precision == "float64" else np.float32
    scene = scene_of(cfg, p, dtype=dtype)
    model = model_of(cfg, p.materials, float(np.max(np.asarray(scene.state.h))))
    stepper = stepper_of(cfg)
    n = scene.state.n
    print(f"seed-1km, {n} particles, {args.precision}; running to t = {args.warm:g} s first ...", flush=True)
    t0 = time.perf_counter()
    state, info = simulate(model, stepper, scene.state, args.warm, progress=False, skin=cfg.run.skin)
    warm_wall = time.perf_counter() - t0
    spec = info["spec"]
    rebuild_rate = info["rebuilds"] / max(1, info["steps"])
    print(f"  {info['steps']} steps, {info['rebuilds']} list rebuilds, {info['reallocations']} re-allocations "
          f"in {warm_wall:.1f} s (compilation included)", flush=True)

    space = model.space
    nlist = neighbors.build(spec, space, state.x, state.h, state.active)
    one_slot = dataclasses.replace(nlist, idx=jnp.arange(n, dtype=nlist.idx.dtype)[:, None])
    carry = stepper.init(model, state, nlist)
    deriv, aux = model.rhs(state, nlist)
    t = jnp.asarray(args.warm, state.x.dtype)
    R = args.repeats
    parts = {}
    parts["list build"] = _timed(lambda s: neighbors.build(spec, space, s.x, s.h, s.active), state, repeats=R)
    parts["staleness check"] = _timed(lambda s, nl: neighbors.staleness(nl, space, s.x, s.h), state, nlist, repeats=R)
    parts["EOS"] = _timed(lambda s, nl: model.thermo(s, nl), state, nlist, repeats=R)
    rhs_full = _timed(lambda s, nl: model.rhs(s, nl), state, nlist, repeats=R)
    rhs_rest = _timed(lambda s, nl: model.rhs(s, nl), state, one_slot, repeats=R)
    parts["time step"] = _timed(lambda s, d, a: model.time_step(s, d, a), state, deriv, aux, repeats=R)
    parts["constrain"] = _timed(lambda s, nl: model.constrain(s, nl, previous=s), state, nlist, repeats=R)
    step = _timed(lambda s, nl, c: stepper.step(model, s, nl, c, jnp.inf), state, nlist, carry, repeats=R)
    k = args.steps
    loop_policy = Adaptive(steps=k)
    t0 = time.perf_counter()
    out = loop_policy.advance(model, stepper, spec, state, nlist, carry, t, jnp.asarray(1e9, t.dtype), jnp.int32(0))
    jax.block_until_ready(out)
    loop_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = loop_policy.advance(model, stepper, spec, state, nlist, carry, t, jnp.asarray(1e9, t.dtype), jnp.int32(0))
    jax.block_until_ready(out)
    loop_wall = time.perf_counter() - t0
    st = out[3]
    k_done = int(st.step)
    # the rebuild rate of the measured steps (the warm-up's differs: the projectile was still in flight)
    rebuild_rate = int(st.rebuilds) / max(1, k_done)
    t_k = float(st.t)
    loop_per_step = loop_wall / k_done
    # the driver over the same simulated time, in the production run's segments of steps_per_report
    # (the second of two calls: the first compiles the loop at that segment length)
    for _ in range(2):
        t0 = time.perf_counter()
        _, dinfo = simulate(model, stepper, state, t_k, t0=args.warm, progress=False, skin=cfg.run.skin,
                            spec=spec, steps_per_report=cfg.run.steps_per_report)
        driver_wall = time.perf_counter() - t0
    driver_per_step = driver_wall / max(1, dinfo["steps"])

    ms = lambda s: 1e3 * s
    pair = rhs_full[1] - rhs_rest[1]
    per_step = {
        "pair pass": pair,
        "RHS, rest": rhs_rest[1] - parts["EOS"][1],
        "EOS": parts["EOS"][1],
        "time step": parts["time step"][1],
        "constrain (x2)": 2 * parts["constrain"][1],
        "bookkeeping": step[1] - rhs_full[1] - parts["time step"][1] - 2 * parts["constrain"][1],
        "list build (amortised)": rebuild_rate * parts["list build"][1],
        "staleness checks (x2)": 2 * parts["staleness check"][1],
    }
    per_step["loop, rest"] = loop_per_step - step[1] - per_step["list build (amortised)"] - \
        per_step["staleness checks (x2)"]
    per_step["host round trips"] = driver_per_step - loop_per_step
    total = driver_per_step
    pairs = int(np.sum(np.asarray(nlist.count)[np.asarray(state.active)]))
    slots = nlist.idx.shape[1]
    print(f"\nneighbour list: {pairs} pairs ({pairs / n:.1f} per particle), {slots} slots per particle "
          f"(padding {slots * n / max(pairs, 1):.2f}x); rebuilt every {1 / max(rebuild_rate, 1e-9):.1f} steps")
    print(f"\n{'part of a step':28s} {'ms/step':>9s} {'share':>7s}")
    for name, sec in per_step.items():
        print(f"{name:28s} {ms(sec):9.2f} {100 * sec / total:6.1f}%")
    print(f"{'total (driver, per step)':28s} {ms(total):9.2f}  -> {n / total:.3g} particle-steps/s")
    print(f"\none list build {ms(parts['list build'][1]):.1f} ms; one RHS {ms(rhs_full[1]):.1f} ms; one stepper step "
          f"{ms(step[1]):.1f} ms; Adaptive.advance {ms(loop_per_step):.1f} ms/step over {k_done} steps")
    # gathers: every slot of every particle gathers the neighbour side's fields (padded slots too)
    fields = _gathered_fields(model, state, nlist)
    rate_pairs = n * slots / pair if pair > 0 else float("nan")
    print(f"pair pass: {n * slots / 1e6:.2f} M slots ({fields} fields each) in {ms(pair):.1f} ms = "
          f"{rate_pairs / 1e6:.1f} M slots/s, {fields * rate_pairs / 1e6:.0f} M gathered elements/s "
          f"({fields * rate_pairs / GATHER_CEILING:.2f}x the {GATHER_CEILING / 1e6:.0f} M/s random-gather figure)")
    compile_s = {name: c for name, (c, _) in parts.items()}
    compile_s.update({"RHS": rhs_full[0], "stepper step": step[0], "Adaptive.advance": loop_first - loop_wall})
    print("compile [s]: " + ", ".join(f"{k} {v:.1f}" for k, v in compile_s.items()))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {peak:.0f} MiB")
    result = {"particles": n, "precision": args.precision, "warm_s": args.warm, "warm_steps": info["steps"],
              "rebuilds_per_step": rebuild_rate, "pairs": pairs, "slots": slots, "gathered_fields": fields,
              "ms_per_step": {k: ms(v) for k, v in per_step.items()}, "total_ms_per_step": ms(total),
              "particle_steps_per_s": n / total, "pair_slots_per_s": rate_pairs,
              "compile_s": compile_s, "peak_rss_MiB": round(peak),
              "machine": f"{platform.node()} {platform.processor()} {os.cpu_count()} cores", "jax": jax.__version__}
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(result, f, indent=2)


def _gathered_fields(model, state, nlist) -> int:
    """How many per-particle arrays the RHS's pair pass gathers for each neighbour slot (the
    ``b`` side of ``pair_sum``), counted by intercepting the call."""
    from jaxsph.sph import pairs
    from jaxsph.solids import solid

    seen = []
    original = pairs.pair_sum

    def counting(fn, idx, a, b, theta=None, **kw):
        seen.append(len(b))
        return original(fn, idx, a, b, theta, **kw)

    solid.pair_sum = counting
    try:
        jax.eval_shape(lambda s, nl: model.rhs(s, nl), state, nlist)
    finally:
        solid.pair_sum = original
    return sum(seen)


if __name__ == "__main__":
    main()
