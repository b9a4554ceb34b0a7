"""Verification problems with exact or published reference solutions.

Each problem module has ``setup`` (model and initial state), the reference
solution and the error norm; :func:`run_sod` and :func:`run_sedov` run them
end to end, write snapshots and a figure, and return the error figures.
"""

from __future__ import annotations

import json
import os

import numpy as np

from jaxsph.sph.integrate import make_stepper
from jaxsph import io
from jaxsph.formats import xdmf
from jaxsph.io import SnapshotWriter
from jaxsph.sph.simulate import simulate
from jaxsph.plotting import pyplot, save_figure


def _run(model, state, t_end, out_dir, name, integrator, progress, n_outputs=2):
    writer = SnapshotWriter(out_dir, name, model, config=f"verify {name}") if out_dir else None
    times = np.linspace(0.0, t_end, n_outputs)
    final, info = simulate(model, make_stepper(integrator), state, t_end, output_times=times,
                           on_output=writer, progress=progress)
    return final, info, (writer.paths if writer else [])


def _finish(out_dir, name, result, fig):
    if out_dir:
        if io.snapshots(out_dir, name):  # for ParaView/VisIt, as every run directory
            xdmf.write_run(out_dir, name)
        save_figure(fig, os.path.join(out_dir, f"{name}.png"))
        with open(os.path.join(out_dir, f"{name}.json"), "w") as f:
            json.dump(result, f, indent=2)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return result


def run_sod(dx: float = 1 / 80, out_dir: str | None = None, integrator: str = "predictor_corrector",
            progress: bool = True) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxsph.verify import sod

    model, state = sod.setup(dx)
    final, info, paths = _run(model, state, sod.T_END, out_dir, "sod", integrator, progress)
    err = sod.l1_error(final)
    result = {"problem": "sod", "dx": dx, "n": state.n, "steps": info["steps"], "wall_s": info["wall"],
              "L1_density": err, "window": [-0.4, 0.4], "snapshots": paths}
    x = np.asarray(final.x[:, 0])
    o = np.argsort(x)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(x[o], np.asarray(final.rho)[o], ".", ms=2, label=f"jaxsph, dx = {dx:g} ({state.n} particles)")
    xs = np.linspace(-1, 1, 2001)
    ax.plot(xs, sod.exact_density(xs), "k-", lw=1, label="exact Riemann solution")
    ax.axvspan(-0.4, 0.4, color="0.9", zorder=-1, label="L1 window")
    ax.set(xlabel="x", ylabel="density", title=f"Sod shock tube, t = {sod.T_END}, L1 = {err:.4f}")
    ax.legend(fontsize=8)
    return _finish(out_dir, "sod", result, fig)


def run_sedov(n: int = 32, out_dir: str | None = None, integrator: str = "predictor_corrector",
              progress: bool = True) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxsph.verify import sedov, sedov_solution

    model, state = sedov.setup(n)
    final, info, paths = _run(model, state, sedov.T_END, out_dir, "sedov", integrator, progress)
    front, peak_r, peak_rho = sedov.measured_radius(final, n)
    exact = sedov.exact_radius()
    result = {"problem": "sedov", "n_per_axis": n, "n": state.n, "steps": info["steps"], "wall_s": info["wall"],
              "t": sedov.T_END, "R_exact": exact, "R_front": front, "R_peak": peak_r, "peak_density": peak_rho,
              "rel_error_front": (front - exact) / exact, "rel_error_peak": (peak_r - exact) / exact,
              "xi0": sedov_solution.xi0(sedov.GAMMA), "snapshots": paths}
    r, rho = sedov.radial_profile(final, n)
    xi, G, _, _ = sedov_solution.profile(sedov.GAMMA)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(np.linalg.norm(np.asarray(final.x), axis=1), np.asarray(final.rho), ".", ms=1, alpha=0.3,
            color="0.6", label="particles")
    ax.plot(r, rho, "b-", label="shell mean")
    ax.plot(xi * exact, G * sedov.RHO0, "k-", lw=1, label="similarity solution")
    ax.axvline(front, color="b", ls=":", label=f"measured front {front:.3f}")
    ax.set(xlabel="r", ylabel="density", xlim=(0, 0.5),
           title=f"Sedov-Taylor, n = {n}^3, t = {sedov.T_END}: R_exact = {exact:.3f}")
    ax.legend(fontsize=8)
    return _finish(out_dir, "sedov", result, fig)


class _Outputs:
    """on_output for solid problems: a measurement at every output time, HDF5
    snapshots at the first and last (and any listed in ``snap_times``)."""

    def __init__(self, model, out_dir, name, measure, t_end, snap_times=()):
        self.writer = SnapshotWriter(out_dir, name, model, config=f"verify {name}") if out_dir else None
        self.measure, self.t_end = measure, t_end
        self.snap = {0.0, float(t_end), *map(float, snap_times)}
        self.times, self.values, self.states = [], [], {}

    def __call__(self, t, step, state, nlist):
        self.times.append(float(t))
        self.values.append(self.measure(state))
        if any(abs(float(t) - s) <= 1e-9 * max(1.0, s) for s in self.snap):
            self.states[float(t)] = state
            if self.writer is not None:
                self.writer(t, step, state, nlist)

    @property
    def paths(self):
        return self.writer.paths if self.writer else []




def run_rod(nx: int = 40, out_dir: str | None = None, integrator: str = "predictor_corrector",
            progress: bool = True) -> dict:
    """Elastic P wave in a laterally periodic bar; see ``verify.rod``."""
    from jaxsph.verify import rod

    plt = pyplot()
    model, state = rod.setup(nx)
    period = rod.LENGTH / rod.c_long()
    times = np.linspace(0.0, 2 * period, 81)
    rec = _Outputs(model, out_dir, "rod", rod.mode_amplitude, times[-1])
    final, info = simulate(model, make_stepper(integrator), state, float(times[-1]), output_times=times,
                           on_output=rec, progress=progress)
    c = rod.measured_speed(rec.times, rec.values)
    exact = rod.c_long()
    result = {"problem": "rod", "nx": nx, "n": state.n, "steps": info["steps"], "wall_s": info["wall"],
              "c_measured": c, "c_exact": exact, "rel_error": (c - exact) / exact, "snapshots": rec.paths}
    fig, ax = plt.subplots(figsize=(7, 4))
    t = np.asarray(rec.times)
    ax.plot(t, rec.values, "b.", label="jaxsph mode amplitude")
    a0 = rec.values[0]
    ax.plot(t, a0 * np.cos(2 * np.pi * exact * t / rod.LENGTH), "k-", lw=1, label=f"exact, c_L = {exact:.4f}")
    ax.set(xlabel="t", ylabel="(2/N) sum v_x sin(kx)",
           title=f"P wave in a bar, {nx} particles per wavelength: c = {c:.4f} ({result['rel_error']:+.2%})")
    ax.legend(fontsize=8)
    return _finish(out_dir, "rod", result, fig)


def run_rotation(turns: float = 2.0, out_dir: str | None = None, integrator: str = "predictor_corrector",
                 progress: bool = True, correction: bool = True) -> dict:
    """Rigidly spinning elastic sphere; see ``verify.rotation``."""
    from jaxsph.verify import rotation

    plt = pyplot()
    model, state = rotation.setup(correction=correction)
    t_end = turns * 2 * np.pi / rotation.OMEGA
    times = np.linspace(0.0, t_end, int(20 * turns) + 1)

    def measure(s):
        return rotation.angular_momentum(s)[2], float(np.max(np.abs(np.asarray(s.S))))

    rec = _Outputs(model, out_dir, "rotation", measure, t_end)
    final, info = simulate(model, make_stepper(integrator), state, float(t_end), output_times=times,
                           on_output=rec, progress=progress)
    lz = np.array([v[0] for v in rec.values])
    smax = np.array([v[1] for v in rec.values])
    drift = float(np.max(np.abs(lz / lz[0] - 1.0)))
    result = {"problem": "rotation", "turns": turns, "n": state.n, "steps": info["steps"], "wall_s": info["wall"],
              "correction": correction, "max_rel_Lz_drift": drift, "max_abs_S": float(smax.max()),
              "centrifugal_stress": rotation.centrifugal_stress(), "snapshots": rec.paths}
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    t = np.asarray(rec.times) * rotation.OMEGA / (2 * np.pi)
    a1.plot(t, lz / lz[0] - 1.0, "b-")
    a1.set(xlabel="turns", ylabel="L_z / L_z(0) - 1", title="angular momentum")
    a2.plot(t, smax, "b-", label="max |S_ab|")
    a2.axhline(rotation.centrifugal_stress(), color="k", ls=":", label="rho omega^2 R^2")
    a2.set(xlabel="turns", ylabel="stress", title="deviatoric stress (objectivity)")
    a2.legend(fontsize=8)
    fig.tight_layout()
    return _finish(out_dir, "rotation", result, fig)


def run_rings(dx: float = 0.1, t_end: float = 180.0, out_dir: str | None = None,
              integrator: str = "predictor_corrector", progress: bool = True, dim: int = 2) -> dict:
    """Colliding rubber rings; see ``verify.rings``."""
    from jaxsph.post.fragments import friends_of_friends
    from jaxsph.verify import rings

    plt = pyplot()
    model, state, body = rings.setup(dx, dim=dim)
    e0 = rings.energy(state)

    def measure(s):
        v = np.asarray(s.v[:, 0])
        return (rings.energy(s), rings.ring_separation(s, body), float(v[body == 0].mean()),
                float(np.asarray(s.rho).min()), float(np.asarray(s.rho).max()))

    times = np.arange(0.0, t_end + 1e-9, 2.0)
    snaps = [t for t in (20.0, 40.0, 80.0, 120.0) if t < t_end]
    rec = _Outputs(model, out_dir, "rings", measure, t_end, snap_times=snaps)
    final, info = simulate(model, make_stepper(integrator), state, float(t_end), output_times=times,
                           on_output=rec, progress=progress)
    vals = np.array(rec.values)
    t = np.asarray(rec.times)
    gap, vx0 = vals[:, 1], vals[:, 2]
    link = float(2.0 * np.max(np.asarray(state.h)))  # kernel support
    contact = t[gap < link]
    # each ring's largest friends-of-friends group is "the ring"; the rest are strays
    xy = np.asarray(final.x[:, :2])
    main, strays = [], []
    for k in (0, 1):
        pts = np.column_stack([xy[body == k], np.zeros(int(np.sum(body == k)))])
        g = friends_of_friends(pts, np.full(len(pts), 0.5 * link))  # pairs closer than the support
        labels, counts = np.unique(g, return_counts=True)
        main.append(np.nonzero(body == k)[0][g == labels[np.argmax(counts)]])
        strays.append(int(np.sum(body == k) - counts.max()))
    x0 = np.asarray(final.x[:, 0])
    main_gap = float(x0[main[1]].min() - x0[main[0]].max())
    v0 = np.asarray(final.v[:, 0])
    receding = float(v0[main[1]].mean() - v0[main[0]].mean())
    result = {"problem": "rings", "dx": dx, "dim": dim, "n": state.n, "steps": info["steps"], "wall_s": info["wall"],
              "t_end": t_end, "first_contact": float(contact.min()) if contact.size else None,
              "last_contact": float(contact.max()) if contact.size else None, "final_gap": float(gap[-1]),
              "final_vx_left_ring": float(vx0[-1]), "initial_vx_left_ring": float(vx0[0]),
              "max_rel_energy_error": float(np.max(np.abs(vals[:, 0] / e0 - 1.0))),
              "rho_range": [float(vals[:, 3].min()), float(vals[:, 4].max())],
              "stray_particles_per_ring": strays, "ring_particles": [int(np.sum(body == k)) for k in (0, 1)],
              "gap_between_rings_final": main_gap, "receding_speed_final": receding,
              "separated": bool(main_gap > link and receding > 0), "support": link,
              "snapshots": rec.paths}
    shown = sorted(rec.states)
    fig, axes = plt.subplots(2, (len(shown) + 2) // 2 + 1, figsize=(4 * ((len(shown) + 2) // 2 + 1), 7))
    axes = axes.ravel()
    for ax, ts in zip(axes, shown):
        s = rec.states[ts]
        top = np.asarray(s.x[:, 2]) < dx  # one layer of a 3-D slab; all particles in 2-D
        sc = ax.scatter(np.asarray(s.x[top, 0]), np.asarray(s.x[top, 1]), c=np.asarray(s.rho[top]), s=2,
                        cmap="coolwarm", vmin=0.8, vmax=1.2)
        ax.set(aspect="equal", xlim=(-10, 10), ylim=(-5, 5), title=f"t = {ts:g}")
    fig.colorbar(sc, ax=axes[len(shown) - 1], label="density")
    ax = axes[len(shown)]
    ax.plot(t, vals[:, 0] / e0 - 1.0, "b-")
    ax.set(xlabel="t", ylabel="E / E0 - 1", title="total energy")
    ax = axes[len(shown) + 1] if len(axes) > len(shown) + 1 else ax.twinx()
    ax.plot(t, vx0, "r-")
    ax.set(xlabel="t", ylabel="mean v_x of the left ring", title="approach and rebound")
    for a in axes[len(shown) + 2:]:
        a.axis("off")
    fig.tight_layout()
    return _finish(out_dir, "rings", result, fig)


def run_bar(out_dir: str | None = None, integrator: str = "predictor_corrector", progress: bool = True,
            t_end: float = 8.0) -> dict:
    """Brittle bar pulled apart; see ``verify.bar``.  Checks the fracture model's own
    statements at every output and writes all solid datasets."""
    from jaxsph.solids import fracture as frac
    from jaxsph.solids import tensor
    from jaxsph.verify import bar

    plt = pyplot()
    model, state, mat = bar.setup()
    thresholds = np.asarray(frac.activation_thresholds(state.flaw_log_rank, mat.fracture["weibull_k"],
                                                       mat.fracture["weibull_m"]))
    eps_min = float(np.min(thresholds))
    rows = []

    def measure(s):
        p, _ = model.materials.pressure_and_sound_speed(s.material, s.rho, s.u)
        sig = model.stress(s, p)
        D = np.asarray(s.D)
        strain = np.asarray(frac.local_strain(sig, model.damage_of(s), model.params(s)["young"]))
        rows.append((D, strain, np.asarray(s.n_active), np.asarray(tensor.largest_eigenvalue(sig))))
        return float(D.mean())

    times = np.arange(0.0, t_end + 1e-9, 0.5)
    rec = _Outputs(model, out_dir, "bar", measure, t_end)
    final, info = simulate(model, make_stepper(integrator), state, float(t_end), output_times=times,
                           on_output=rec, progress=progress)
    max_strain, prev = 0.0, np.zeros(state.n)
    early_damage = healed = undamaged_active = 0
    for D, strain, n_act, smax in rows:
        max_strain = max(max_strain, float(strain.max()))
        early_damage += int(np.sum(D > 0)) if max_strain < eps_min else 0
        undamaged_active += int(np.sum((D > 0) & (n_act < 1)))
        healed += int(np.sum(D < prev - 1e-15))
        prev = D
    D, strain, n_act, smax = rows[-1]
    full = D >= 1.0
    result = {"problem": "bar", "n": state.n, "steps": info["steps"], "wall_s": info["wall"], "t_end": t_end,
              "weakest_threshold": eps_min, "fully_damaged": int(full.sum()), "mean_damage": float(D.mean()),
              "damage_before_threshold": early_damage, "damaged_without_active_flaw": undamaged_active,
              "damage_decreases": healed, "max_tension_fully_damaged": float(smax[full].max()) if full.any() else None,
              "snapshots": rec.paths}
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    x = np.asarray(final.x[:, 0])
    a1.plot(x, D, "r.", ms=3)
    a1.set(xlabel="x", ylabel="D", title=f"damage at t = {t_end:g}")
    a2.plot(rec.times, rec.values, "b-")
    a2.set(xlabel="t", ylabel="mean D", title=f"pulled bar, weakest flaw at strain {eps_min:.2e}")
    fig.tight_layout()
    return _finish(out_dir, "bar", result, fig)


__all__ = ["run_sod", "run_sedov", "run_rod", "run_rotation", "run_rings", "run_bar"]
