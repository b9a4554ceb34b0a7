"""One N-body step split into its parts, on a sphere snapshot (a handoff or an N-body output).

    python benchmarks/profile_nbody.py RUN/NAME.handoff.h5 [--config RUN/config.toml] [--dt 10]
                                       [--chunks 256 1024]

Times, after compilation (best of ``--repeat`` calls): the tree build and motion bounds of each
collision population, the contact search of the active and of the aside bodies (at each
``--chunks`` receivers per walk, checking that the candidate lists do not depend on it), the
gravity field, and one whole step (``reaccumulation.segment`` of one step).  The model is the
run's ``[reaccumulation]`` table (the snapshot's own config attribute, or ``--config``).  Prints
body-updates per second of the step (active bodies / step time) and the process's peak RSS.
"""

from __future__ import annotations

import argparse
import json
import resource
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("snapshot")
    ap.add_argument("--config", help="CONFIG.toml for [reaccumulation] (default: the snapshot's own)")
    ap.add_argument("--dt", type=float, default=10.0, help="step length for the contact search [s]")
    ap.add_argument("--chunks", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from jaxsph.gravity import tree as tr
    from jaxsph.impact import config as _config
    from jaxsph.impact import pipeline
    from jaxsph.nbody import reaccumulation as ra
    from jaxsph.nbody import spheres as sp

    s, attrs = sp.read_spheres(args.snapshot)
    if args.config:
        cfg, _ = _config.load(args.config)
    elif attrs.get("config"):
        cfg = _config.loads(attrs["config"])
    else:
        raise SystemExit(f"{args.snapshot}: no config attribute; give --config RUN/config.toml")
    model = pipeline.nbody_model(cfg.reaccumulation)
    s = sp.pad(s, sp.slots_for(s.n))
    n_act = int(s.active.sum())
    out = {"snapshot": args.snapshot, "slots": s.n, "active": n_act, "aside": int((s.alive & s.aside).sum()),
           "dt_s": args.dt, "device": str(jax.devices()[0])}

    def best(name, f, *a):
        res = jax.block_until_ready(f(*a))
        ts = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            jax.block_until_ready(f(*a))
            ts.append(time.perf_counter() - t0)
        out[f"{name}_s"] = min(ts)
        print(f"{name:28s} {min(ts):8.3f} s", flush=True)
        return res

    pops = {"active": s.active, "aside": s.alive & s.aside}
    for pop, mask in pops.items():
        if int(mask.sum()) < 2:
            continue
        t = best(f"tree_{pop}", jax.jit(lambda x, m, r, a: tr.build(x, m, r, a, bucket=8)), s.x, s.m, s.r, mask)
        mo = best(f"motion_{pop}", jax.jit(lambda t, v, r: tr.motion(t, v, r)), t, s.v, s.r)
        ref = None
        for chunk in args.chunks:
            f = jax.jit(lambda t, mo, chunk=chunk: tr.contact_candidates(t, mo, args.dt, model.capacity,
                                                                         chunk=chunk))
            idx, count, ovf = best(f"contacts_{pop}_chunk{chunk}", f, t, mo)
            if ref is None:
                ref = (idx, count)
            elif not (bool(jnp.all(idx == ref[0])) and bool(jnp.all(count == ref[1]))):
                raise SystemExit(f"contact lists differ between chunks {args.chunks[0]} and {chunk}")
        out[f"contacts_{pop}_overflow"] = bool(ovf)
    best("gravity", jax.jit(lambda s: ra.field(model, s)), s)
    c = ra.init(model, s)
    c2 = best("step", lambda c: ra.segment(model, c, c.t + 1e12, 1), c)
    out["step_dt_s"] = float(c2.dt)
    out["body_updates_per_s"] = n_act / out["step_s"]
    out["peak_rss_MiB"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    print(f"{n_act} active bodies: {out['body_updates_per_s']:.3g} body-updates/s; peak RSS {out['peak_rss_MiB']} MiB")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
