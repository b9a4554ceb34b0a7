"""Sod shock tube in a 3-D tube along x.

Left (x < 0): rho = 1, P = 1; right: rho = 0.125, P = 0.1; gamma = 1.4, v = 0,
evolved to t = 0.2.  Equal-mass particles on cubic lattices (spacing dx on the
left, 2 dx on the right), the tube periodic in all three axes: x on [-1, 1),
y and z on a cross-section of 16 dx.  The periodic copy of the interface at
x = +-1 is the mirrored problem; its waves reach only x < -0.76 and x > 0.65
by t = 0.2, so -0.4 < x < 0.4 sees the x = 0 interface alone.

Error norm: volume-weighted L1 of the particle densities against the exact
Riemann solution, over particles with |x| < 0.4,

    L1 = sum_i V_i |rho_i - rho_exact(x_i)| / sum_i V_i,   V_i = m_i / rho_i.

Options (all off by default, the verified baseline): ``conductivity`` = alpha_u
of the Price (2008) artificial conductivity with signal speed ``signal``, and
``balsara`` for the Balsara (1995) viscosity switch (``jaxsph.sph.equations``).
``run`` evolves one configuration without snapshots or figures (the
convergence benchmark and the tests use it).
"""

from __future__ import annotations

import numpy as np

from jaxsph import lattice
from jaxsph.sph.equations import ArtificialConductivity, BalsaraSwitch, Hydro, MonaghanViscosity, TimeStepCriteria
from jaxsph.materials.library import MaterialSet, gas
from jaxsph.space import periodic_box
from jaxsph.state import make_state
from jaxsph.verify import riemann

GAMMA = 1.4
LEFT = (1.0, 0.0, 1.0)
RIGHT = (0.125, 0.0, 0.1)
T_END = 0.2
ETA = 1.3  # h = ETA (m/rho)^(1/3)


def setup(dx: float = 0.01, conductivity: float | None = None, signal: str = "pressure", balsara: bool = False):
    width = 16 * dx
    xl = lattice.cubic_box((-1.0, 0.0, 0.0), (0.0, width, width), dx)
    xr = lattice.cubic_box((0.0, 0.0, 0.0), (1.0, width, width), 2 * dx)
    x = np.concatenate([xl, xr])
    left = x[:, 0] < 0
    rho = np.where(left, LEFT[0], RIGHT[0])
    p = np.where(left, LEFT[2], RIGHT[2])
    u = p / ((GAMMA - 1) * rho)
    m = LEFT[0] * dx**3
    h = ETA * (m / rho) ** (1 / 3)
    state = make_state(x, np.zeros_like(x), m, rho, u, h)
    space = periodic_box((-1.0, 0.0, 0.0), (2.0, width, width))
    cond = None if conductivity is None else ArtificialConductivity(alpha=conductivity, signal=signal)
    model = Hydro(MaterialSet((gas(GAMMA),)), space=space, viscosity=MonaghanViscosity(alpha=1.0, beta=2.0),
                  conductivity=cond, viscosity_switch=BalsaraSwitch() if balsara else None,
                  smoothing="density", eta=ETA, timestep=TimeStepCriteria(courant=0.3, acceleration=0.25))
    return model, state


def run(dx: float = 1 / 80, integrator: str = "predictor_corrector", progress: bool = False, **options) -> dict:
    """Evolve to T_END with ``setup(dx, **options)``; returns L1, particle and step counts, wall time [s]
    and the final state."""
    from jaxsph.sph.integrate import make_stepper
    from jaxsph.sph.simulate import simulate

    model, state = setup(dx, **options)
    final, info = simulate(model, make_stepper(integrator), state, T_END, progress=progress)
    return {"dx": dx, "n": state.n, "steps": info["steps"], "wall_s": info["wall"], "L1_density": l1_error(final),
            "final": final}


def exact_density(x, t: float = T_END):
    rho, _, _ = riemann.sample(np.asarray(x) / t, LEFT[0], LEFT[1], LEFT[2], RIGHT[0], RIGHT[1], RIGHT[2], GAMMA)
    return rho


def l1_error(state, t: float = T_END, window: float = 0.4) -> float:
    x = np.asarray(state.x[:, 0])
    rho = np.asarray(state.rho)
    vol = np.asarray(state.m) / rho
    sel = np.abs(x) < window
    return float(np.sum(vol[sel] * np.abs(rho[sel] - exact_density(x[sel], t))) / np.sum(vol[sel]))


def wave_positions(t: float = T_END) -> dict:
    """x of the rarefaction head and tail, the contact and the shock at time t (Toro 2009, ch. 4)."""
    (rl, ul, pl), (rr, ur, pr) = LEFT, RIGHT
    p_star, u_star = riemann.star_state(rl, ul, pl, rr, ur, pr, GAMMA)
    cl, cr = np.sqrt(GAMMA * pl / rl), np.sqrt(GAMMA * pr / rr)
    c_star = cl * (p_star / pl) ** ((GAMMA - 1) / (2 * GAMMA))
    shock = ur + cr * np.sqrt((GAMMA + 1) / (2 * GAMMA) * p_star / pr + (GAMMA - 1) / (2 * GAMMA))
    return {"head": (ul - cl) * t, "tail": (u_star - c_star) * t, "contact": u_star * t, "shock": shock * t}


def l1_breakdown(state, t: float = T_END, window: float = 0.4, band: float = 0.05) -> dict:
    """``l1_error`` split by where the error sits: within ``band`` of the shock, of the contact,
    over the rarefaction (widened by ``band``), and the rest; the parts sum to the L1."""
    x = np.asarray(state.x[:, 0])
    rho = np.asarray(state.rho)
    vol = np.asarray(state.m) / rho
    sel = np.abs(x) < window
    x, rho, vol = x[sel], rho[sel], vol[sel]
    err = vol * np.abs(rho - exact_density(x, t)) / np.sum(vol)
    w = wave_positions(t)
    shock = np.abs(x - w["shock"]) < band
    contact = ~shock & (np.abs(x - w["contact"]) < band)
    fan = ~shock & ~contact & (x > w["head"] - band) & (x < w["tail"] + band)
    rest = ~(shock | contact | fan)
    return {k: float(np.sum(err[m])) for k, m in
            (("shock", shock), ("contact", contact), ("rarefaction", fan), ("rest", rest))}
