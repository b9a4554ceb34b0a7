"""SPH equation terms and the right-hand side they compose into.

Each term is a small module that, for one pair (i, j), adds its share to the
derivative accumulators (``drho``, ``dv0..2``, ``du``, ``divv``).  All terms of
a model are evaluated inside one pair loop (``pairs.pair_sum``) so the
neighbour fields are gathered once; adding a physics option means adding a
term, never a copy of the loop.

Conventions: ``h`` is the textbook smoothing length (kernel support 2h), the
pair smoothing length is h_ij = (h_i + h_j)/2, ``grad W`` is the gradient with
respect to x_i of W(|x_i - x_j|, h_ij), which is antisymmetric in (i, j); the
stress is sigma = -P I (+ S for solids, next model).  The pairwise forms
below conserve linear momentum exactly and total energy exactly in the
semi-discrete system (physics-notes 2.2-2.3):

    drho_i/dt = rho_i sum_j (m_j/rho_j) v_ij . grad W            (seed, Randles & Libersky)
    dv_i/dt   = -sum_j m_j (P_i/rho_i^2 + P_j/rho_j^2 + Pi_ij) grad W
    du_i/dt   = 1/2 sum_j m_j (P_i/rho_i^2 + P_j/rho_j^2 + Pi_ij) v_ij . grad W
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp

from .kernels import CubicSpline
from .materials import MaterialSet
from .neighbors import NeighborList
from .pairs import pair_sum
from .space import Space
from .state import Fields, ParticleState

OUTPUTS = ("drho", "dv0", "dv1", "dv2", "du", "divv")


class Pair(eqx.Module):
    """Geometry and fields of one (broadcast) pair, computed once for all terms."""

    i: dict
    j: dict
    d: tuple  # x_i - x_j (minimum image), m
    r: jax.Array
    r2: jax.Array
    hij: jax.Array
    gw: tuple  # grad_i W_ij, m^-4
    vij: tuple
    vdotr: jax.Array
    vdotgw: jax.Array


def make_pair(space: Space, kernel: CubicSpline, ai: dict, bj: dict) -> Pair:
    d = tuple(space.wrap_component(ai[f"x{a}"] - bj[f"x{a}"], a) for a in range(3))
    r2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    # The padded self-pair has r = 0: keep value and derivative finite there.
    r = jnp.sqrt(jnp.maximum(r2, jnp.finfo(r2.dtype).tiny ** 0.5))
    hij = 0.5 * (ai["h"] + bj["h"])
    f = kernel.dwdr(r, hij) / r
    gw = tuple(f * da for da in d)
    vij = tuple(ai[f"v{a}"] - bj[f"v{a}"] for a in range(3))
    vdotr = vij[0] * d[0] + vij[1] * d[1] + vij[2] * d[2]
    vdotgw = vij[0] * gw[0] + vij[1] * gw[1] + vij[2] * gw[2]
    return Pair(ai, bj, d, r, r2, hij, gw, vij, vdotr, vdotgw)


class Term(eqx.Module):
    """An equation term: adds per-pair contributions to the accumulators."""

    def pair(self, p: Pair, acc: dict) -> None:
        raise NotImplementedError


class Continuity(Term):
    """drho_i/dt += rho_i (m_j/rho_j) v_ij . grad W (seed's form)."""

    def pair(self, p, acc):
        acc["drho"] = acc["drho"] + p.i["rho"] * p.j["m"] / p.j["rho"] * p.vdotgw


class VelocityDivergence(Term):
    """(div v)_i += -(m_j/rho_j) v_ij . grad W; drives dh/dt and the time step."""

    def pair(self, p, acc):
        acc["divv"] = acc["divv"] - p.j["m"] / p.j["rho"] * p.vdotgw


def _add_force(p: Pair, acc: dict, coeff) -> None:
    """A symmetric pair coefficient F_ij: dv_i -= m_j F grad W, du_i += m_j F v_ij.grad W / 2."""
    mf = p.j["m"] * coeff
    for a in range(3):
        acc[f"dv{a}"] = acc[f"dv{a}"] - mf * p.gw[a]
    acc["du"] = acc["du"] + 0.5 * mf * p.vdotgw


class PressureForce(Term):
    """Pressure gradient and compression work, pairwise (sigma = -P I)."""

    def pair(self, p, acc):
        _add_force(p, acc, p.i["prho2"] + p.j["prho2"])


class MonaghanViscosity(Term):
    """Monaghan & Gingold (1983) artificial viscosity, acting on approaching pairs:

        mu_ij = h_ij v_ij.r_ij / (r_ij^2 + eps h_ij^2),
        Pi_ij = (-alpha c_ij mu_ij + beta mu_ij^2) / rho_ij   (v_ij.r_ij < 0)

    with pair means c_ij, rho_ij.  ``h`` is the textbook length, so miluphcuda's
    (alpha, beta) = (1, 2) on the support radius behave like about (2, 8) here.
    """

    alpha: float = 1.0
    beta: float = 2.0
    eps: float = 0.01

    def pair(self, p, acc):
        mu = p.hij * p.vdotr / (p.r2 + self.eps * p.hij * p.hij)
        cbar = 0.5 * (p.i["c"] + p.j["c"])
        rhobar = 0.5 * (p.i["rho"] + p.j["rho"])
        pi = jnp.where(p.vdotr < 0.0, (-self.alpha * cbar * mu + self.beta * mu * mu) / rhobar, 0.0)
        _add_force(p, acc, pi)


def _tensor(side: dict, name: str, a: int, b: int):
    """Component (a, b) of a per-particle tensor passed as ``name{a}{b}``; a
    symmetric tensor is passed as its six a <= b components only (fewer gathers)."""
    key = f"{name}{a}{b}"
    return side[key] if key in side else side[f"{name}{b}{a}"]


def _add_tensor_force(p: Pair, acc: dict, name: str, weight=1.0) -> None:
    """dv_i^a += m_j w (T_i + T_j)^{ab} gradW^b, du_i -= m_j w/2 (T_i + T_j)^{ab} gradW^b v_ij^a.

    Antisymmetric in (i, j), so linear momentum is exact, and the energy
    share makes sum m (v.dv/dt + du/dt) vanish pair by pair."""
    mw = p.j["m"] * weight
    for a in range(3):
        f = sum((_tensor(p.i, name, a, b) + _tensor(p.j, name, a, b)) * p.gw[b] for b in range(3))
        acc[f"dv{a}"] = acc[f"dv{a}"] + mw * f
        acc["du"] = acc["du"] - 0.5 * mw * f * p.vij[a]


class StressForce(Term):
    """Full stress sigma = -P I + S (physics-notes 2.2, SPH_EQU_VERSION 1; energy 2.3):

        dv_i/dt = sum_j m_j (A_i + A_j) . grad W,   A_k = sigma_k L_k / rho_k^2
        du_i/dt = -1/2 sum_j m_j [(A_i + A_j) . grad W] . v_ij

    (L the kernel-gradient correction, or I).  The energy share has the sign
    that conserves total energy; miluphcuda's 2026 SOLID branch has the
    opposite one (physics-notes 2.3 flag), which this form does not copy.
    For S = 0, L = I it is exactly ``PressureForce``."""

    def pair(self, p, acc):
        _add_tensor_force(p, acc, "A")


class ArtificialStress(Term):
    """Monaghan (2000) / Gray, Monaghan & Swift (2001) tensile-instability term:

        dv_i/dt += sum_j m_j f_ij^n (B_i + B_j) . grad W,  f_ij = W(r_ij, h_ij) / W(dp, h_ij)

    with B_k = R_k L_k / rho_k^2, R_k = -epsilon (sigma_k)+ (the principal
    tensile part; built by ``Solid``), and the mean spacing dp = h_ij /
    ``eta`` (h = eta dp).  The energy share keeps total energy exact."""

    kernel: CubicSpline = CubicSpline()
    n: float = eqx.field(static=True, default=4.0)
    epsilon: float = 0.3
    eta: float = eqx.field(static=True, default=1.3)

    def pair(self, p, acc):
        w = self.kernel.w(p.r, p.hij)
        w_dp = self.kernel.w(p.hij / self.eta, p.hij)
        f = (w / w_dp) ** self.n
        _add_tensor_force(p, acc, "B", f)


class VelocityGradient(Term):
    """G_i^{ab} = sum_j (m_j/rho_j) (v_j - v_i)^a grad^b W (uncorrected; the
    solid model right-multiplies by L_i^T, which makes it exact for linear v)."""

    def pair(self, p, acc):
        w = p.j["m"] / p.j["rho"]
        for a in range(3):
            for b in range(3):
                acc[f"G{a}{b}"] = acc[f"G{a}{b}"] - w * p.vij[a] * p.gw[b]


class CorrectionMoments(eqx.Module):
    """C_i^{ab} = sum_j (m_j/rho_j) (x_j - x_i)^a grad^b W_ij, the moment matrix
    whose inverse is the kernel-gradient correction L_i (physics-notes 1.2).
    Built with the same pair h_ij as the forces (not miluphcuda's h_i, notes 12.8)."""

    space: Space
    kernel: CubicSpline

    def __call__(self, ai, bj, theta=None):
        d = tuple(self.space.wrap_component(ai[f"x{a}"] - bj[f"x{a}"], a) for a in range(3))
        r = jnp.sqrt(jnp.maximum(sum(c * c for c in d), jnp.finfo(d[0].dtype).tiny ** 0.5))
        f = self.kernel.dwdr(r, 0.5 * (ai["h"] + bj["h"])) / r
        w = bj["m"] / bj["rho"]
        return {f"C{a}{b}": -w * d[a] * f * d[b] for a in range(3) for b in range(a, 3)}


class PairTerms(eqx.Module):
    """The composed per-pair function handed to the pair loop."""

    space: Space
    kernel: CubicSpline
    terms: tuple
    outputs: tuple = eqx.field(static=True, default=OUTPUTS)

    def __call__(self, ai, bj, theta=None):
        p = make_pair(self.space, self.kernel, ai, bj)
        zero = jnp.zeros_like(p.r)
        acc = {k: zero for k in self.outputs}
        for t in self.terms:
            t.pair(p, acc)
        return acc


class _Combined(eqx.Module):
    """Static half of ``PairTerms``; array leaves come back in as ``theta``."""

    static: PairTerms

    def __call__(self, ai, bj, theta):
        return eqx.combine(theta, self.static)(ai, bj)


class DensitySum(eqx.Module):
    """rho_i = sum_j m_j W(r_ij, h_i), self term added outside the loop."""

    space: Space
    kernel: CubicSpline

    def __call__(self, ai, bj, theta=None):
        d2 = sum(self.space.wrap_component(ai[f"x{a}"] - bj[f"x{a}"], a) ** 2 for a in range(3))
        r = jnp.sqrt(jnp.maximum(d2, jnp.finfo(d2.dtype).tiny ** 0.5))
        return {"rho": bj["m"] * self.kernel.w(r, ai["h"])}


RATE_FLOOR = 1e-50  # SI; rates below it never limit a step (see Hydro.time_step)


def rate_floor(dtype) -> float:
    """RATE_FLOOR, raised to tiny^(1/4) where the dtype cannot hold it (float32: 3e-10):
    the guarded quotients x / rate^2 must stay finite."""
    return max(RATE_FLOOR, float(jnp.finfo(dtype).tiny) ** 0.25)


@dataclasses.dataclass(frozen=True)
class TimeStepCriteria:
    """dt = min over active particles of the enabled criteria (None disables one):

    * Courant: courant * h / (c + 1.2 (alpha c + beta h max(-div v, 0)))
    * acceleration: acceleration * sqrt(h / |a|)
    * derivatives: derivative * (|q| + q_min) / |dq/dt| for q = rho, u
    * (solids) damage and stress limits below
    """

    courant: float = 0.3
    acceleration: float | None = 0.25
    derivative: float | None = None
    rho_min: float = 1e-3
    u_min: float = 1.0
    dt_max: float = float("inf")
    # solids only (``solid.Solid``): damage dt <= damage (d + damage_min) / (dd/dt)
    # (miluphcuda's predictor-corrector rule, physics-notes 7.4); stress
    # dt <= stress * sqrt((|S|^2 + stress_min^2) / |dS/dt|^2) (off by default: it
    # made OpenSPH's runs 15-30x more expensive, opensph-notes)
    damage: float | None = 0.7
    damage_min: float = 0.01
    stress: float | None = None
    stress_min: float = 1e4


class Hydro(eqx.Module):
    """Hydrodynamic SPH model: EOS + pairwise terms + smoothing-length rule.

    Plane (2-D) problems use the same code path: ``kernel=CubicSpline(dim=2)``
    with every particle at z = 0 (densities per m^2, m in kg per m of depth);
    the stress stays a 3x3 tensor, i.e. plane strain.

    density: "continuity" (integrate the seed's drho/dt) or "summation"
    (rho_i = sum_j m_j W_ij, recomputed from positions).
    smoothing: "divergence" (dh/dt = h/dim div v), "density" (h = eta (m/rho)^(1/dim)
    set after each step) or "fixed".  h is kept in [h_min, h_max] m.
    """

    materials: MaterialSet
    space: Space = eqx.field(static=True, default_factory=Space)
    kernel: CubicSpline = CubicSpline()
    viscosity: MonaghanViscosity = MonaghanViscosity()
    density: Literal["continuity", "summation"] = eqx.field(static=True, default="continuity")
    smoothing: Literal["divergence", "density", "fixed"] = eqx.field(static=True, default="divergence")
    eta: float = eqx.field(static=True, default=1.3)
    h_min: float = eqx.field(static=True, default=0.0)
    h_max: float = eqx.field(static=True, default=float("inf"))
    u_floor: float = eqx.field(static=True, default=-float("inf"))
    timestep: TimeStepCriteria = eqx.field(static=True, default=TimeStepCriteria())
    batch_size: int = eqx.field(static=True, default=1024)
    gravity: Any = None  # a ``gravity`` method (e.g. DirectGravity) or None: self-gravity off

    def __check_init__(self):
        if self.density not in ("continuity", "summation"):
            raise ValueError(f"density = {self.density!r}: choose 'continuity' or 'summation'")
        if self.smoothing not in ("divergence", "density", "fixed"):
            raise ValueError(f"smoothing = {self.smoothing!r}: choose 'divergence', 'density' or 'fixed'")

    # -- pieces -----------------------------------------------------------------
    def pair_terms(self) -> PairTerms:
        terms = (Continuity(), VelocityDivergence(), PressureForce(), self.viscosity)
        return PairTerms(self.space, self.kernel, terms)

    def density_sum(self, state: ParticleState, nlist: NeighborList):
        fields = {"x0": state.x[:, 0], "x1": state.x[:, 1], "x2": state.x[:, 2], "h": state.h, "m": state.m}
        out = pair_sum(DensitySum(self.space, self.kernel), nlist.idx, fields, fields, None,
                       batch_size=self.batch_size)
        zero = jnp.zeros_like(state.h)
        return out["rho"] + state.m * self.kernel.w(zero, state.h)

    def _pair_fields(self, state: ParticleState, rho, p, c) -> dict:
        return {"x0": state.x[:, 0], "x1": state.x[:, 1], "x2": state.x[:, 2],
                "v0": state.v[:, 0], "v1": state.v[:, 1], "v2": state.v[:, 2],
                "m": jnp.where(state.active, state.m, 0.0), "rho": rho, "prho2": p / (rho * rho), "c": c,
                "h": state.h}

    def thermo(self, state: ParticleState, nlist: NeighborList):
        """Density (summed or evolved), pressure and sound speed of every particle."""
        rho = self.density_sum(state, nlist) if self.density == "summation" else state.rho
        p, c = self.materials.pressure_and_sound_speed(state.material, rho, state.u)
        return rho, p, c

    # -- the right-hand side ---------------------------------------------------------
    def rhs(self, state: ParticleState, nlist: NeighborList) -> tuple[Fields, dict]:
        """Time derivatives of the evolved fields, and diagnostics ``aux`` (p, c, div v)
        that the time step and the snapshots use."""
        rho, p, c = self.thermo(state, nlist)
        fields = self._pair_fields(state, rho, p, c)
        static = self.pair_terms()
        theta, static = eqx.partition(static, eqx.is_array)
        out = pair_sum(_Combined(static), nlist.idx, fields, fields, theta, batch_size=self.batch_size)
        act = state.active
        z = lambda a: jnp.where(act, a, 0.0)
        dv = jnp.stack([z(out["dv0"]), z(out["dv1"]), z(out["dv2"])], axis=1) + self.gravity_acceleration(state)
        drho = z(out["drho"]) if self.density == "continuity" else jnp.zeros_like(rho)
        divv = z(out["divv"])
        deriv = Fields(x=jnp.where(act[:, None], state.v, 0.0), v=dv, rho=drho, u=z(out["du"]),
                       h=z(self.smoothing_rate(state, divv)))
        return deriv, {"p": p, "c": c, "divv": divv}

    def gravity_acceleration(self, state: ParticleState) -> jax.Array:
        """Self-gravity acceleration of active particles (zeros when gravity is off)."""
        if self.gravity is None:
            return jnp.zeros_like(state.v)
        a = self.gravity.acceleration(state.x, state.m, state.h, state.active)
        return jnp.where(state.active[:, None], a, 0.0)

    def smoothing_rate(self, state: ParticleState, divv) -> jax.Array:
        """dh/dt = h/3 div v for ``smoothing = "divergence"``, held at the bounds; else 0."""
        if self.smoothing != "divergence":
            return jnp.zeros_like(state.h)
        dh = state.h / self.kernel.dim * divv
        dh = jnp.where((state.h >= self.h_max) & (dh > 0), 0.0, dh)
        return jnp.where((state.h <= self.h_min) & (dh < 0), 0.0, dh)

    def snapshot_fields(self, state: ParticleState, nlist: NeighborList) -> dict:
        """Derived per-particle datasets for snapshots (miluphcuda names)."""
        rho, p, c = self.thermo(state, nlist)
        return {"p": p, "soundspeed": c}

    def constrain(self, state: ParticleState, nlist: NeighborList, previous: ParticleState | None = None
                  ) -> ParticleState:
        """Algebraic updates after a step: summed density, h rule and bounds, floors.
        ``previous`` is the state at the start of the step (unused by fluids)."""
        rho = state.rho
        if self.density == "summation":
            rho = jnp.where(state.active, self.density_sum(state, nlist), rho)
        h = state.h
        if self.smoothing == "density":
            h = jnp.where(state.active, self.eta * (state.m / rho) ** (1.0 / self.kernel.dim), h)
        h = jnp.clip(h, self.h_min, self.h_max)
        u = jnp.maximum(state.u, self.u_floor)
        x = self.space.wrap_positions(state.x) if self.space.any_periodic else state.x
        return dataclasses.replace(state, x=x, rho=rho, h=h, u=u)

    def time_step(self, state: ParticleState, deriv: Fields, aux: dict) -> jax.Array:
        ts = self.timestep
        c, divv = aux["c"], aux["divv"]
        act = state.active
        big = jnp.asarray(jnp.finfo(state.h.dtype).max, state.h.dtype)
        alpha = self.viscosity.alpha
        beta = self.viscosity.beta
        sig = c + 1.2 * (alpha * c + beta * state.h * jnp.maximum(-divv, 0.0))
        dt = jnp.min(jnp.where(act, ts.courant * state.h / sig, big))
        if ts.acceleration is not None:
            a2 = jnp.sum(deriv.v**2, axis=1)
            # A vanishing acceleration must not reach reverse mode: d(h/a)/da = -h/a^2 overflows
            # for a tiny a, and inf x 0 (the cotangent of a particle that is not the minimum) is
            # NaN.  Accelerations below RATE_FLOOR would allow steps of > 1e50 s: ignored.
            floor = rate_floor(a2.dtype)
            pushed = act & (a2 > floor**2)
            amag = jnp.sqrt(jnp.where(pushed, a2, 1.0))
            dt_a = ts.acceleration * jnp.sqrt(state.h / amag)
            dt = jnp.minimum(dt, jnp.min(jnp.where(pushed, dt_a, big)))
        if ts.derivative is not None:
            for q, dq, qmin in ((state.rho, deriv.rho, ts.rho_min), (state.u, deriv.u, ts.u_min)):
                changing = act & (jnp.abs(dq) > rate_floor(dq.dtype))
                lim = ts.derivative * (jnp.abs(q) + qmin) / jnp.where(changing, jnp.abs(dq), 1.0)
                dt = jnp.minimum(dt, jnp.min(jnp.where(changing, lim, big)))
        return jnp.minimum(dt, ts.dt_max)
