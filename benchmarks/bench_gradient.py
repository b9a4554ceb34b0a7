"""Cost of gradients and of ensembles (issue 6).

    python benchmarks/bench_gradient.py [--particles 500] [--end-time 0.08] [--steps 16 64 256]
                                        [--ensemble-particles 120] [--ensemble-end-time 0.25]

1. One loss + gradient (the twin calibration's loss: damage, speed and SFD
   misfits, parameters ln m and ln mu) against one forward run of the same
   experiment: wall time after compilation (best of 3) and the compiled
   programs' temporary buffers (XLA ``memory_analysis``), the peak memory of a
   call that the process RSS cannot separate from compilation; then the same
   with one checkpoint level (chunk = steps), and the smoothed-gradient
   estimator (``estimators``, 2 directions: 5 forward runs).
2. Memory against the number of steps: the compiled temporary size of the
   loss + gradient with one checkpoint per step (chunk = steps, linear) and
   with two-level checkpointing (chunk = sqrt(steps), what ``Experiment``
   uses), for the step capacities given (the run stops at ``end-time``; later
   steps are no-ops with the same cost, so the capacity is what is measured).
3. An ensemble of 8 angles as one vmapped call against 8 sequential calls of
   the same compiled single-member function: members per second.
Prints particle-updates per second (particles x steps / s) and peak RSS.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import time


def _best(f, *a, n=3):
    import jax

    jax.block_until_ready(f(*a))
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*a))
        ts.append(time.perf_counter() - t0)
    return min(ts)


def _temp_mb(jitted, *a):
    c = jitted.lower(*a).compile()
    m = c.memory_analysis()
    return None if m is None else (m.temp_size_in_bytes + m.output_size_in_bytes) / 2**20


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--particles", type=int, default=500)
    ap.add_argument("--end-time", type=float, default=0.08)
    ap.add_argument("--steps", type=int, nargs="*", default=[16, 64, 256])
    ap.add_argument("--ensemble-particles", type=int, default=120)
    ap.add_argument("--ensemble-end-time", type=float, default=0.25)
    args = ap.parse_args(argv)
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from jaxsph.impact import config
    from jaxsph.fit import ensemble, estimators, objectives
    from jaxsph.fit.experiment import Experiment, make_experiment

    rss = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    out = {"device": str(jax.devices()[0]), "platform": jax.devices()[0].platform}
    cfg = config.validate(config.preset("seed-1km", particles=args.particles))
    exp = make_experiment(cfg, end_time=args.end_time, margin=1.2)
    obs = objectives.default_observation(exp.target_radius)
    ref = eqx.filter_jit(Experiment.observe)(exp, eqx.filter_jit(Experiment.run)(exp, {})[0], obs)
    ref = {k: ref[k] for k in ("damage", "speeds", "sfd")}
    start = jnp.asarray([math.log(6.3), math.log(2.95e10)])

    def loss(theta, e):
        s, _ = e.run({"weibull_m": jnp.exp(theta[0]), "shear_modulus": jnp.exp(theta[1])})
        t = objectives.loss_terms(e.observe(s, obs), ref)
        return t["damage"] + t["speeds"] + t["sfd"]

    fwd = eqx.filter_jit(loss)
    vg = eqx.filter_jit(jax.value_and_grad(loss))
    n, steps = exp.state.n, exp.n_steps
    t_f = _best(fwd, start, exp)
    t_g = _best(vg, start, exp)
    m_f = _temp_mb(jax.jit(loss), start, exp)
    m_g = _temp_mb(jax.jit(jax.value_and_grad(loss)), start, exp)
    out["gradient"] = {"particles": n, "steps": steps, "chunk": exp.chunk, "forward_s": t_f, "loss_and_grad_s": t_g,
                       "ratio": t_g / t_f, "forward_temp_MiB": m_f, "grad_temp_MiB": m_g,
                       "forward_updates_per_s": n * steps / t_f, "grad_updates_per_s": n * steps / t_g}
    print(f"loss + gradient vs forward ({n} particles, {steps} steps, chunk {exp.chunk}): {t_g:.3f} s vs "
          f"{t_f:.3f} s = {t_g / t_f:.2f}x; temporaries {m_g:.1f} vs {m_f:.1f} MiB; "
          f"{n * steps / t_f:.3g} / {n * steps / t_g:.3g} particle-updates/s", flush=True)
    # the alternatives: one checkpoint level (no chunk recomputation, memory linear in steps), and the
    # smoothed-gradient estimator (2n + 1 forward runs, no reverse pass; n = 2 directions here)
    e1 = exp.with_steps(steps, steps)
    t_g1 = _best(vg, start, e1)
    m_g1 = _temp_mb(jax.jit(jax.value_and_grad(loss)), start, e1)
    sm = eqx.filter_jit(lambda th, e, key: estimators.value_and_grad(lambda t: (loss(t, e), None), 0.2, 2)(th, key)[:2])
    t_sm = _best(sm, start, exp, jax.random.key(0))
    out["gradient"].update({"one_level_loss_and_grad_s": t_g1, "one_level_ratio": t_g1 / t_f,
                            "one_level_temp_MiB": m_g1, "smoothed_s": t_sm, "smoothed_ratio": t_sm / t_f})
    print(f"  one checkpoint level (chunk = {steps}): {t_g1:.3f} s = {t_g1 / t_f:.2f}x, temporaries {m_g1:.1f} MiB; "
          f"smoothed gradient (5 forward runs): {t_sm:.3f} s = {t_sm / t_f:.2f}x", flush=True)
    rows = []
    for k in args.steps:
        row = {"steps": k}
        for label, chunk in (("per_step", k), ("two_level", max(1, round(math.sqrt(k))))):
            e = exp.with_steps(k, chunk)
            row[f"{label}_MiB"] = _temp_mb(jax.jit(jax.value_and_grad(loss)), start, e)
        rows.append(row)
        print(f"  steps {k:5d}: loss+grad temporaries, checkpoint per step {row['per_step_MiB']:.1f} MiB, "
              f"two-level (chunk {max(1, round(math.sqrt(k)))}) {row['two_level_MiB']:.1f} MiB", flush=True)
    out["memory_vs_steps"] = rows
    # ensembles
    cfg = config.validate(config.preset("seed-1km", particles=args.ensemble_particles))
    e8 = make_experiment(cfg, end_time=args.ensemble_end_time, margin=1.5)
    obs8 = objectives.default_observation(e8.target_radius)
    angles = np.linspace(0.0, 70.0, 8)
    speeds = np.full(8, 5000.0)
    batch = eqx.filter_jit(jax.vmap(lambda a, s: ensemble._member(e8, obs8, a, s)))
    single = eqx.filter_jit(lambda a, s: ensemble._member(e8, obs8, a, s))
    A, S = jnp.asarray(angles), jnp.asarray(speeds)
    t_b = _best(batch, A, S, n=2)
    jax.block_until_ready(single(A[0], S[0]))
    t0 = time.perf_counter()
    for a, s in zip(A, S):
        jax.block_until_ready(single(a, s))
    t_s = time.perf_counter() - t0
    out["ensemble"] = {"particles": e8.state.n, "steps": e8.n_steps, "members": 8, "vmapped_s": t_b,
                       "sequential_s": t_s, "throughput_ratio": t_s / t_b}
    print(f"ensemble of 8 angles ({e8.state.n} particles, {e8.n_steps} steps): vmapped {t_b:.2f} s, 8 sequential "
          f"{t_s:.2f} s, throughput ratio {t_s / t_b:.2f}", flush=True)
    out["peak_rss_GiB"] = rss()
    print(f"peak RSS {out['peak_rss_GiB']:.2f} GiB")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
