"""A batch of impacts stepped together (``engine.Lockstep``) against the same members stepped one after
another (``engine.Adaptive``), from the same initial states, lists and capacities (issue 18).

    python benchmarks/bench_lockstep.py --members 4 --particles 1000 --end-time 0.05 [--precision float32]

The members are the seed-1km preset at ``--particles`` target particles, at ``--members`` angles spread
over [15, 75] deg with flaw seeds 0, 1, ...  Each mode is called twice: the first call includes its
compilation, the second is warm.  Printed: wall time of each call, the steps each member took, particle-
steps per second of the warm call (sum over members of steps x particles / wall), the process's peak
resident memory, and the largest difference between the two modes' final states relative to each
field's largest value (0 when the batch takes exactly the members' own steps).  The throughput ratio is
sequential wall / batch wall (> 1: the batch is faster).
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--members", type=int, default=4)
    ap.add_argument("--particles", type=int, default=1000)
    ap.add_argument("--end-time", type=float, default=0.05, help="simulated time of every member [s]")
    ap.add_argument("--precision", choices=["float64", "float32"], default="float64")
    ap.add_argument("--shard", action="store_true", help="place the batch's member axis over every device "
                    "(jax.sharding, the mesh of jaxsph.fit.ensemble); --members must be a multiple of them")
    args = ap.parse_args()

    import jax

    jax.config.update("jax_enable_x64", args.precision == "float64")
    import equinox as eqx
    import jax.numpy as jnp
    import numpy as np

    from jaxsph.impact import config, sweep
    from jaxsph.impact import model as impact_model
    from jaxsph.sph import neighbors
    from jaxsph.sph.engine import Adaptive, Lockstep
    from jaxsph.sph.simulate import stack_members

    dtype = np.float64 if args.precision == "float64" else np.float32
    B = args.members
    raw = config.preset("seed-1km", particles=args.particles)
    raw["run"] = dict(raw.get("run", {}), precision=args.precision)
    base = config.to_text(raw)
    states, model, stepper = [], None, None
    for k in range(B):
        angle = 15.0 + 60.0 * k / max(1, B - 1)
        text = sweep.member_text(base, sweep.Member(k, angle, 5000.0, k))
        cfg = config.loads(text)
        p = impact_model.plan(cfg, text)
        st = impact_model.scene_of(cfg, p, dtype=dtype).state
        states.append(st)
        if model is None:  # the members differ in angle and seed only: one model
            model = impact_model.model_of(cfg, p.materials, float(np.max(np.asarray(st.h))))
            stepper = impact_model.stepper_of(cfg)
    spec = neighbors.covering(model.space, (
        neighbors.allocate(model.space, s.x, s.h, s.active, skin_fraction=cfg.run.skin,
                           batch_size=model.batch_size)[0] for s in states))
    lists = [neighbors.build(spec, model.space, s.x, s.h, s.active) for s in states]
    carries = [eqx.filter_jit(stepper.init)(model, s, nl) for s, nl in zip(states, lists)]

    T = jnp.asarray(args.end_time, dtype)

    def sequential():
        return [Adaptive(steps=100_000).advance(model, stepper, spec, s, nl, c, 0.0, T, 0)
                for s, nl, c in zip(states, lists, carries)]

    batched = (stack_members(states), stack_members(lists), stack_members(carries), jnp.zeros(B, dtype), jnp.full(B, T),
               jnp.zeros(B, jnp.int32))
    if args.shard:
        from jax.sharding import NamedSharding, PartitionSpec

        from jaxsph.fit.ensemble import mesh

        m = mesh()
        if B % m.devices.size:
            raise SystemExit(f"--members {B} is not a multiple of the {m.devices.size} devices")
        batched = jax.device_put(batched, NamedSharding(m, PartitionSpec("batch")))

    def batch():
        state, nlist, carry, t, t_end, step0 = batched
        return Lockstep(steps=100_000).advance(model, stepper, spec, state, nlist, carry, t, t_end, step0)

    walls, results = {}, {}
    for name, f in (("sequential", sequential), ("lockstep", batch)):
        for call in ("first", "warm"):
            t0 = time.perf_counter()
            r = jax.block_until_ready(f())
            walls[name, call] = time.perf_counter() - t0
        results[name] = r
    seq, lock = results["sequential"], results["lockstep"]
    codes = [int(r[3].code) for r in seq] + np.asarray(lock[3].code).tolist()
    ends = [float(r[3].t) for r in seq] + np.asarray(lock[3].t).tolist()
    if any(codes) or min(ends) < args.end_time * (1 - 1e-9):
        raise SystemExit(f"a member stopped early (codes {codes}, t {ends}; 1 = capacity overflow): the timings "
                         "would mean nothing")
    steps = [int(r[3].step) for r in seq]
    steps_lock = np.asarray(lock[3].step).tolist()
    n = states[0].n
    diff = 0.0
    for k in range(B):
        for f in ("x", "v", "rho", "u", "h", "S", "damage"):
            a = np.asarray(getattr(seq[k][0], f), np.float64)
            b = np.asarray(getattr(lock[0], f)[k], np.float64)
            diff = max(diff, float(np.max(np.abs(a - b)) / max(np.max(np.abs(a)), 1e-300)))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    where = f"{len(jax.devices())} devices, member axis sharded" if args.shard else "one device"
    print(f"{B} members x {n} particles, {args.precision}, to t = {args.end_time:g} s on "
          f"{jax.devices()[0].device_kind} ({jax.default_backend()}; {where}), {platform.node()}")
    print(f"steps per member: {steps} (lockstep {steps_lock}); rebuilds {[int(r[3].rebuilds) for r in seq]}")
    print("| mode | first call (with compilation) | warm call | particle-steps/s (warm) |")
    print("|---|---|---|---|")
    for name in ("sequential", "lockstep"):
        print(f"| {name} | {walls[name, 'first']:.2f} s | {walls[name, 'warm']:.2f} s | "
              f"{sum(steps) * n / walls[name, 'warm']:.3g} |")
    print(f"throughput ratio (sequential / lockstep, warm): {walls['sequential', 'warm'] / walls['lockstep', 'warm']:.2f}")
    print(f"largest relative difference of the final states: {diff:.2e}; peak RSS {peak:.0f} MiB")
    print(json.dumps({"members": B, "particles": n, "precision": args.precision, "end_time": args.end_time,
                      "devices": len(jax.devices()) if args.shard else 1,
                      "steps": steps, "steps_lockstep": steps_lock, "device": jax.devices()[0].device_kind,
                      **{f"{m}_{c}_s": w for (m, c), w in walls.items()}, "max_rel_diff": diff,
                      "peak_rss_mib": peak}))


if __name__ == "__main__":
    main()
