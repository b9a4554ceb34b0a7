"""Solid-body SPH: elasticity, plasticity, fracture (Benz & Asphaug 1994 type).

``Solid`` is the hydrodynamic model plus the deviatoric stress S, evolved by
Hooke's law with the Jaumann rotation terms (Benz & Asphaug 1994),

    dS/dt = 2 mu dev(edot) + R S - S R,    edot = sym(G),  R = skew(G),
    G_i = grad v_i = [sum_j (m_j/rho_j) (v_j - v_i) (x) grad W_ij] L_i^T,

the full stress sigma = -p~ I + S~ in the momentum and energy equations
(``equations.StressForce``; damage reduction ``fracture.reduce_stress``),
yielding after every step (``rheology``) and Grady-Kipp damage
(``fracture``).  Density follows drho/dt = -rho tr(G), which for L = I is the
seed's continuity form.

Decisions where the public codes differ (miluphcuda, OpenSPH, Spheral):

* Velocity gradient weights m_j/rho_j (as the correction matrix), not
  miluphcuda's m_j/rho_i: then G is exact for linear velocity fields when the
  correction is on, which is what makes a rigid rotation leave S = 0.  The
  correction multiplies from the receiving particle's side only (L_i), so the
  gradient needs no neighbour L.
* Correction (``correction=True``; off by default as in the seed):
  L_i = C_i^-1 from ``equations.CorrectionMoments``, replaced by I where C is
  singular or ill-conditioned: Frobenius condition number |C| |L| above
  ``correction_cond_max`` (100) or an entry of L above
  ``correction_entry_max`` (20).  miluphcuda's 2026 limiter (|det L| in
  [0.2, 5], entries <= 5; ``correction_det_range=(0.2, 5)``, used by the
  "miluphcuda" preset) also rejects healthy matrices: on a lattice sphere it
  rejected 150 of 515 particles, all with condition numbers below 2.3 (det L
  up to 40 at the surface, where C ~ 0.3 I).  Fallbacks are counted in
  ``aux["correction_fallbacks"]`` and never produce NaN.
* Sound speed for the time step and viscosity: the longitudinal speed
  sqrt(c_EOS^2 + 4 mu_eff / (3 rho)), mu_eff = (1 - D) mu where damage
  reduces the deviator (``signal_speed_of``); OpenSPH and miluphcuda use the
  EOS speed alone (``signal_speed = "bulk"``, their presets).
* Jaumann term on (``jaumann=False`` reproduces OpenSPH); stress reduced by
  (1 - D) in S and in tension (``damage_on_deviator=False``: OpenSPH and
  miluphcuda's default, damage acts through Y or not at all).  Collins
  materials never get the (1 - D) S factor: their yield surface carries the
  damage (``rheology``), and counting it twice is refused.
* Yield after every step (radial return, the state always satisfies it);
  damage limiter after every step, D never decreases.
* Flaws activate on the local strain eps_i (``fracture.local_strain``, as Benz & Asphaug and
  miluphcuda) by default.  ``strain_average_passes = K > 0`` activates them on a nonlocal strain
  instead: a Shepard kernel average of a Rankine-type equivalent strain, in the normalised form
  of nonlocal damage models (Pijaudier-Cabot & Bazant 1987 average the energy release rate over a
  fixed material length; here the radius is ~sqrt(K) h and the (1 - D) weights are this code's
  own), applied K times: eps <- sum_j a_j V_j W_ij q_j / sum_j a_j V_j W_ij (self term included,
  V = m/rho).  As damage grows the weights shrink the effective radius, and the average's
  sensitivity to D_j grows like 1 / sum_j a_j V_j W_ij.  ``strain_average`` says what is
  averaged: "equivalent" (the default) q = max(eps, 0) weighted by the intact fraction
  a_j = 1 - D_j, so compressed neighbours do not cancel tensile ones and, where damage reduces
  the stress (these conventions), cracks lend no strain; with ``damage_on_deviator`` off the
  weight only cancels the 1/(1 - D) of a damaged neighbour's strain and the average is inflated
  (not measured).  "positive" the same without the weights; "signed" q = eps, a = 1 (the variant
  measured first).
  Nothing masks other bodies: the state has no body index.  It is a numerical regularisation at
  the resolution, not a material length, tried to bound how sharply one particle's activation
  follows its own stress (issue 17: the damage dynamics' tangent grows by an e-fold every few
  steps).  Measured on the 516-particle seed impact (BENCHMARKS.md): the signed average did not
  bound it (K = 4 grew more slowly but with a tenth of the damage); the equivalent one at K = 4
  grows 6.5x more slowly and stays linear up to the last failures (0.25-0.3 s), but it settles
  a strength-regime impact with 0.1 less mean damage than the local strain, so it stays off by
  default.  The first pass rides in the RHS's fused pair pass
  (``equations.KernelAverage``); each further pass, and every pass of the damage limiter after a
  step, is one scalar pair pass.

Presets for comparisons with other codes: ``Solid.compatible("opensph" |
"miluphcuda" | "benz_asphaug", materials, **overrides)``.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxsph.solids import fracture as frac
from jaxsph.solids import tensor
from jaxsph.sph.equations import (SWITCH_FIELD, ArtificialStress, CorrectionMoments, Hydro, KernelAverage,
                                  MonaghanViscosity, PairTerms, StressForce, TimeStepCriteria, VelocityGradient,
                                  CombinedTerms, rate_floor)
from jaxsph.solids.fracture import GradyKipp
from jaxsph.materials.library import STRENGTH_KEYS
from jaxsph.sph.neighbors import NeighborList
from jaxsph.sph.pairs import pair_sum
from jaxsph.solids.rheology import Rheology
from jaxsph.state import Fields, ParticleState

_SYM = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
_ALL = tuple((a, b) for a in range(3) for b in range(3))
_GRAD = tuple(f"G{a}{b}" for a, b in _ALL)
_STRAIN = "eps"  # pair field of the strain that flaw activation averages
_INTACT = "intact"  # pair field 1 - D, the weight of a neighbour in the "equivalent" average


def _unpack(out: dict, name: str, symmetric: bool):
    if symmetric:
        c = {(a, b): out[f"{name}{a}{b}"] for a, b in _SYM}
        rows = [[c[(min(a, b), max(a, b))] for b in range(3)] for a in range(3)]
    else:
        rows = [[out[f"{name}{a}{b}"] for b in range(3)] for a in range(3)]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def _pack(fields: dict, name: str, t, symmetric: bool) -> None:
    for a, b in (_SYM if symmetric else _ALL):
        fields[f"{name}{a}{b}"] = t[:, a, b]


def prepare(state: ParticleState) -> ParticleState:
    """Give a state zero deviatoric stress (and zero damage) if it has none."""
    S = jnp.zeros((state.n, 3, 3), state.x.dtype) if state.S is None else state.S
    return dataclasses.replace(state, S=S)


class Solid(Hydro):
    rheology: Rheology = Rheology()
    fracture: GradyKipp | None = None
    artificial_stress: ArtificialStress | None = None
    correction: bool = eqx.field(static=True, default=False)
    correction_cond_max: float = eqx.field(static=True, default=100.0)
    correction_entry_max: float = eqx.field(static=True, default=20.0)
    correction_det_range: tuple | None = eqx.field(static=True, default=None)
    jaumann: bool = eqx.field(static=True, default=True)
    damage_on_deviator: bool = eqx.field(static=True, default=True)
    signal_speed: Literal["longitudinal", "bulk"] = eqx.field(static=True, default="longitudinal")
    strain_average_passes: int = eqx.field(static=True, default=0)
    strain_average: Literal["equivalent", "positive", "signed"] = eqx.field(static=True, default="equivalent")

    # -- parameters -------------------------------------------------------------
    def params(self, state: ParticleState) -> dict:
        dtype = state.x.dtype
        get = lambda grp, key, d=0.0: self.materials.per_particle(state.material, grp, key, d, dtype)
        prm = {k: get("strength", k) for k in STRENGTH_KEYS}
        # a material without a yield stress is purely elastic, not strengthless
        prm["yield_stress"] = get("strength", "yield_stress", float("inf"))
        prm["yield_model"] = self.materials.yield_codes(state.material)
        prm["weibull_k"] = get("fracture", "weibull_k", 1.0)
        prm["weibull_m"] = get("fracture", "weibull_m", 1.0)
        K, mu = prm["bulk_modulus"], prm["shear_modulus"]
        ok = (K > 0) & (mu > 0)
        prm["young"] = jnp.where(ok, 9.0 * K * mu / jnp.where(ok, 3.0 * K + mu, 1.0), 1.0)
        return prm

    def damage_of(self, state: ParticleState):
        """D = d^3 (0 without a damage field)."""
        return jnp.zeros_like(state.rho) if state.damage is None else state.damage**3

    def signal_speed_of(self, state: ParticleState, c, rho, D, prm: dict):
        """The speed [m/s] the viscosity and the Courant step use.

        ``"longitudinal"``: sqrt(c^2 + 4 mu_eff / (3 rho)), with mu_eff the
        shear modulus of the stress that acts: (1 - D) mu where damage reduces
        the deviator ((1 - D) S or Y -> (1 - D) Y; a fully damaged particle
        carries no shear wave), mu for Collins materials (their damaged
        friction still carries shear).  ``"bulk"``: the EOS sound speed c alone,
        as OpenSPH and miluphcuda use in both places."""
        if self.signal_speed == "bulk":
            return c
        mu = prm["shear_modulus"]
        if self.damage_on_deviator or self.rheology.damage_weakens_yield:
            collins = self.rheology.collins_mask(prm, rho.shape)
            mu = jnp.where(collins, mu, (1.0 - D) * mu)
        return jnp.sqrt(c * c + 4.0 / 3.0 * mu / rho)

    def damage_on_deviator_mask(self, state: ParticleState):
        """Where (1 - D) reduces S: ``damage_on_deviator``, except for Collins
        materials, whose yield surface already carries the damage (rheology)."""
        if not self.damage_on_deviator:
            return False
        collins = self.rheology.collins_mask({"yield_model": self.materials.yield_codes(state.material)},
                                             state.rho.shape)
        return ~collins

    def stress(self, state: ParticleState, p):
        """The damage-reduced Cauchy stress sigma (n, 3, 3) [Pa]."""
        return frac.reduce_stress(p, state.S, self.damage_of(state), self.damage_on_deviator_mask(state))

    def flaw_activation(self, state: ParticleState, strain, prm: dict):
        """The number of active flaws of every particle at activation strain ``strain``."""
        return frac.active_flaws(strain, state.flaw_log_rank, state.n_flaws, prm["weibull_k"], prm["weibull_m"],
                                 self.fracture.width)

    def _averages_strain(self) -> bool:
        return self.fracture is not None and self.strain_average_passes > 0

    def _strain_average(self) -> KernelAverage:
        return KernelAverage(kernel=self.kernel, field=_STRAIN,
                             weight=_INTACT if self.strain_average == "equivalent" else None)

    def _averaged_strain(self, strain):
        """The strain the average takes in: its tensile part, or the signed strain."""
        return strain if self.strain_average == "signed" else jnp.maximum(strain, 0.0)

    def _intact(self, state: ParticleState):
        return 1.0 - self.damage_of(state)

    def _average_fields(self, state: ParticleState, strain, fields: dict) -> None:
        fields[_STRAIN] = self._averaged_strain(strain)
        if self.strain_average == "equivalent":
            fields[_INTACT] = self._intact(state)

    def _finish_average(self, state: ParticleState, rho, q, sums: dict):
        """The Shepard average from the neighbour sums of ``KernelAverage``, the self term added."""
        term = self._strain_average()
        q = self._averaged_strain(q)
        vol = jnp.where(state.active, state.m, 0.0) / rho
        w0 = vol * self.kernel.w(jnp.zeros_like(state.h), state.h)
        if term.weight is not None:
            w0 = w0 * self._intact(state)
        num, den = sums[term.outputs()[0]] + w0 * q, sums[term.outputs()[1]] + w0
        return jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), q)

    def activation_strain(self, state: ParticleState, nlist: NeighborList, rho, strain, sums: dict | None = None):
        """The strain [-] flaws activate on: ``strain`` (the local one) averaged
        ``strain_average_passes`` times over the kernel (module docstring); ``sums``: the first
        pass's neighbour sums where the caller's pair pass already made them."""
        passes = self.strain_average_passes if self._averages_strain() else 0
        if passes and sums is not None:
            strain, passes = self._finish_average(state, rho, strain, sums), passes - 1
        if not passes:
            return strain
        fields = {"x0": state.x[:, 0], "x1": state.x[:, 1], "x2": state.x[:, 2],
                  "v0": state.v[:, 0], "v1": state.v[:, 1], "v2": state.v[:, 2],
                  "m": jnp.where(state.active, state.m, 0.0), "rho": rho, "h": state.h}
        term = self._strain_average()
        theta, static = eqx.partition(PairTerms(self.space, self.kernel, (term,), term.outputs()), eqx.is_array)
        for _ in range(passes):  # K is a small static count
            self._average_fields(state, strain, fields)
            sums = pair_sum(CombinedTerms(static), nlist.idx, fields, fields, theta, batch_size=self.batch_size)
            strain = self._finish_average(state, rho, strain, sums)
        return strain

    def correction_matrices(self, state: ParticleState, nlist: NeighborList, rho):
        """(L, fallback): L_i = C_i^-1 with the safeguard; fallback marks particles given L = I."""
        fields = {"x0": state.x[:, 0], "x1": state.x[:, 1], "x2": state.x[:, 2], "h": state.h,
                  "m": jnp.where(state.active, state.m, 0.0), "rho": rho}
        out = pair_sum(CorrectionMoments(self.space, self.kernel), nlist.idx, fields, fields, None,
                       batch_size=self.batch_size)
        C = _unpack(out, "C", True)
        if self.kernel.dim < 3:
            # plane/line problems: the missing directions carry no gradient, L = 1 there
            fill = jnp.diag(jnp.asarray([0.0] * self.kernel.dim + [1.0] * (3 - self.kernel.dim), C.dtype))
            C = C + fill
        det = tensor.det3(C)
        ok = jnp.abs(det) > jnp.finfo(det.dtype).tiny ** 0.5
        L = tensor.adjugate3(C) / jnp.where(ok, det, 1.0)[:, None, None]
        det_l = 1.0 / jnp.where(ok, det, 1.0)
        fro = lambda a: jnp.sqrt(jnp.sum(a * a, axis=(1, 2)))
        good = (ok & jnp.all(jnp.isfinite(L), axis=(1, 2)) & (fro(C) * fro(L) <= self.correction_cond_max)
                & (jnp.max(jnp.abs(L), axis=(1, 2)) <= self.correction_entry_max))
        if self.correction_det_range is not None:
            lo, hi = self.correction_det_range
            good = good & (jnp.abs(det_l) >= lo) & (jnp.abs(det_l) <= hi)
        eye = jnp.eye(3, dtype=L.dtype)
        L = jnp.where(good[:, None, None], L, eye)
        return L, ~good & state.active

    def __check_init__(self):  # equinox also runs Hydro's
        models = ({self.rheology.model} if self.rheology.model is not None
                  else {m.yield_model for m in self.materials.materials})
        if self.rheology.damage_weakens_yield and "collins" in models:
            raise ValueError("strength: damage_weakens_yield (Y -> (1 - D) Y) with a Collins material counts damage "
                             "twice (the Collins yield surface already blends intact and damaged strength by D); "
                             "use damage_weakens_yield with von Mises materials only")
        if self.rheology.damage_weakens_yield and self.damage_on_deviator:
            raise ValueError("damage_on_deviator ((1 - D) S) with damage_weakens_yield (Y -> (1 - D) Y) counts damage "
                             "twice; choose one (OpenSPH: damage_weakens_yield; Benz & Asphaug: damage_on_deviator)")
        if not (isinstance(self.strain_average_passes, int) and not isinstance(self.strain_average_passes, bool)
                and self.strain_average_passes >= 0):
            raise ValueError(f"strain_average_passes = {self.strain_average_passes!r}: must be an integer >= 0")
        if self.strain_average not in ("equivalent", "positive", "signed"):
            raise ValueError(f"strain_average = {self.strain_average!r}: must be \"equivalent\", \"positive\" "
                             "or \"signed\"")
        if self.fracture is not None and self.kernel.dim != 3:
            raise ValueError("fracture: the Grady-Kipp model (D^(1/3), flaws per m^3) is implemented for 3-D "
                             f"runs only; this model has kernel dim = {self.kernel.dim}")

    def _require_solid(self, state: ParticleState):
        if state.S is None:
            raise ValueError("Solid model needs a state with deviatoric stress S: use solid.prepare(state)")
        if self.fracture is not None and state.flaw_log_rank is None:
            raise ValueError("Solid model with fracture needs flaws: use fracture.assign_flaws(state, key, materials)")

    def pair_terms(self) -> PairTerms:
        terms = (StressForce(), VelocityGradient(), self.viscosity)
        if self.artificial_stress is not None:
            terms = terms + (self.artificial_stress,)
        if self.conductivity is not None:
            terms = terms + (self.conductivity,)
        outputs = ("dv0", "dv1", "dv2", "du") + _GRAD
        if self._averages_strain():  # the nonlocal strain's first pass
            terms, outputs = terms + (self._strain_average(),), outputs + self._strain_average().outputs()
        return PairTerms(self.space, self.kernel, terms, outputs)

    # -- the right-hand side ------------------------------------------------------
    def rhs(self, state: ParticleState, nlist: NeighborList) -> tuple[Fields, dict]:
        self._require_solid(state)
        rho, p, c = self.thermo(state, nlist)
        prm = self.params(state)
        d = jnp.zeros_like(rho) if state.damage is None else state.damage
        D = d**3
        sigma = self.stress(state, p)
        act = state.active
        aux = {}
        if self.correction:
            L, fallback = self.correction_matrices(state, nlist, rho)
            aux["correction_fallbacks"] = jnp.sum(fallback)
        inv_r2 = (1.0 / (rho * rho))[:, None, None]
        A = sigma * inv_r2
        if self.correction:
            A = tensor.matmul(A, L)
        c_long = self.signal_speed_of(state, c, rho, D, prm)
        fields = self._pair_fields(state, rho, p, c_long)
        del fields["prho2"]
        if self.viscosity_switch is not None:
            # the switch needs div v and curl v at this state before the force loop: a
            # second pair pass (the velocity gradient of this pass would come too late)
            fields[SWITCH_FIELD] = aux["viscosity_switch"] = self.switch_factor(state, nlist, rho, c_long)
        _pack(fields, "A", A, not self.correction)
        strain = None if self.fracture is None else frac.local_strain(sigma, D, prm["young"])
        if self._averages_strain():
            self._average_fields(state, strain, fields)
        if self.artificial_stress is not None:
            B = -self.artificial_stress.epsilon * tensor.positive_part(sigma) * inv_r2
            if self.correction:
                B = tensor.matmul(B, L)
            _pack(fields, "B", B, not self.correction)
        static = self.pair_terms()
        theta, static = eqx.partition(static, eqx.is_array)
        out = pair_sum(CombinedTerms(static), nlist.idx, fields, fields, theta, batch_size=self.batch_size)
        z = lambda a: jnp.where(act, a, 0.0)
        G = _unpack(out, "G", False)
        if self.correction:
            G = tensor.matmul(G, jnp.swapaxes(L, 1, 2))
        G = jnp.where(act[:, None, None], G, 0.0)
        divv = tensor.trace(G)
        drho = -rho * divv if self.density == "continuity" else jnp.zeros_like(rho)
        edot, spin = tensor.sym(G), tensor.skew(G)
        dS = 2.0 * prm["shear_modulus"][:, None, None] * tensor.dev(edot)
        if self.jaumann:
            dS = dS + tensor.matmul(spin, state.S) - tensor.matmul(state.S, spin)
        dS = jnp.where(act[:, None, None], dS, 0.0)
        dv = jnp.stack([z(out["dv0"]), z(out["dv1"]), z(out["dv2"])], axis=1) + self.body_acceleration(state)
        dd = None
        if state.damage is not None:
            dd = jnp.zeros_like(d)
            if self.fracture is not None:
                strain = self.activation_strain(state, nlist, rho, strain, out)
                n_act = self.flaw_activation(state, strain, prm)
                c_g = self.fracture.crack_speed(prm["bulk_modulus"], prm["shear_modulus"], rho, D)
                dd = self.fracture.damage_rate(n_act, strain, d, c_g, state.h, prm["weibull_k"], prm["weibull_m"])
                dd = z(jnp.where(state.n_flaws > 0, dd, 0.0))
                aux["activation_strain"] = strain
                aux["n_act"] = n_act
                if self.fracture.integration == "activation":
                    aux["crack_rate"] = self.fracture.crack_rate(c_g, state.h)
        deriv = Fields(x=jnp.where(act[:, None], state.v, 0.0), v=dv, rho=z(drho), u=z(out["du"]),
                       h=z(self.smoothing_rate(state, divv)), S=dS, damage=dd)
        aux.update({"p": p, "c": c_long, "divv": z(divv)})
        return deriv, aux

    # -- the corrector ---------------------------------------------------------------
    def refine_corrector(self, corrected: Fields, start: ParticleState, dt, begin: dict, end: dict) -> Fields:
        """The predictor-corrector's corrected fields, with d integrated over the step by the
        flaw count followed through it (``fracture.integration = "activation"``, module
        docstring of :mod:`jaxsph.solids.fracture`): d = d_0 + dt <n_act^p> (c_g/R_s)_mean,
        from the activation strains and crack rates of the two evaluations (``begin``,
        ``end``: their aux).  Unchanged otherwise (the trapezoid)."""
        if self.fracture is None or self.fracture.integration != "activation" or start.damage is None:
            return corrected
        prm = self.params(start)
        n_mean = frac.mean_flaw_count(begin["activation_strain"], end["activation_strain"], start.flaw_log_rank,
                                      start.n_flaws, prm["weibull_k"], prm["weibull_m"],
                                      self.fracture.count_exponent)
        rate = n_mean * 0.5 * (begin["crack_rate"] + end["crack_rate"])
        grows = start.active & (start.n_flaws > 0)
        return dataclasses.replace(corrected, damage=jnp.where(grows, start.damage + dt * rate, corrected.damage))

    # -- after each step ------------------------------------------------------------
    def constrain(self, state: ParticleState, nlist: NeighborList, previous: ParticleState | None = None
                  ) -> ParticleState:
        """Hydro constraints, then S symmetric and traceless, the yield return
        mapping, and the damage limiter (module docstring).  With ``previous``
        (the step's start) damage is kept >= its value there: a corrector
        stage may subtract (rate_new - rate_old) dt / 2 after the limiter
        clamped the predictor, which would otherwise let D decrease."""
        state = super().constrain(state, nlist)
        S = tensor.dev(tensor.sym(state.S))
        p, _ = self.materials.pressure_and_sound_speed(state.material, state.rho, state.u)
        prm = self.params(state)
        D = self.damage_of(state)
        Y = self.rheology.yield_stress(prm, p, state.u, D)
        S, _ = self.rheology.return_map(S, Y, self.rheology.collins_mask(prm, p.shape))
        S = jnp.where(state.active[:, None, None], S, 0.0)
        state = dataclasses.replace(state, S=S)
        if self.fracture is not None and state.damage is not None:
            strain = frac.local_strain(self.stress(state, p), D, prm["young"])
            n_now = self.flaw_activation(state, self.activation_strain(state, nlist, state.rho, strain), prm)
            n_max = jnp.maximum(state.n_active, n_now)
            d = self.fracture.limit(state.damage, n_max, state.n_flaws)
            if previous is not None and previous.damage is not None:
                d = jnp.maximum(d, previous.damage)
            state = dataclasses.replace(state, damage=jnp.where(state.active, d, state.damage), n_active=n_max)
        return state

    def time_step(self, state: ParticleState, deriv: Fields, aux: dict) -> jax.Array:
        dt = super().time_step(state, deriv, aux)
        ts = self.timestep
        big = jnp.asarray(jnp.finfo(state.h.dtype).max, state.h.dtype)
        if ts.damage is not None and deriv.damage is not None:
            rate = jnp.abs(deriv.damage)
            # a smooth flaw count leaves tiny positive rates (1e-300 /s): excluded below equations.rate_floor,
            # or -x / rate^2 overflows in reverse mode and inf x 0 = NaN
            growing = state.active & (rate > rate_floor(rate.dtype)) & (state.damage < 1.0)
            lim = ts.damage * (jnp.abs(state.damage) + ts.damage_min) / jnp.where(growing, rate, 1.0)
            dt = jnp.minimum(dt, jnp.min(jnp.where(growing, lim, big)))
        if ts.stress is not None:
            s2 = jnp.sum(state.S**2, axis=(1, 2))
            r2 = jnp.sum(deriv.S**2, axis=(1, 2))
            changing = state.active & (r2 > rate_floor(r2.dtype) ** 2)
            lim = ts.stress * jnp.sqrt((s2 + ts.stress_min**2) / jnp.where(changing, r2, 1.0))
            lim = jnp.where(changing, lim, big)
            dt = jnp.minimum(dt, jnp.min(jnp.where(state.active, lim, big)))
        return dt

    # -- outputs ----------------------------------------------------------------------
    def snapshot_fields(self, state: ParticleState, nlist: NeighborList) -> dict:
        rho, p, c = self.thermo(state, nlist)
        out = {"p": p, "soundspeed": c}
        prm = self.params(state)
        out["local_strain"] = frac.local_strain(self.stress(state, p), self.damage_of(state), prm["young"])
        if self.fracture is not None and state.flaw_log_rank is not None:
            out["activation_thresholds"] = frac.activation_thresholds(state.flaw_log_rank, prm["weibull_k"],
                                                                      prm["weibull_m"])
        return out

    # -- conventions of other codes ---------------------------------------------------
    @classmethod
    def compatible(cls, code: str, materials, **overrides) -> "Solid":
        """A model with the published conventions of another code.

        * ``"benz_asphaug"``: this module's defaults (the seed, BA94/95).
        * ``"opensph"`` (its GUI impact preset, the one measured beside
          jaxsph): no Jaumann term, no (1 - D) S factor, damage through
          Y -> (1 - D) Y, crack growth with n_act^(1/3), viscosity alpha = 1.5,
          beta = 3 (same h convention as jaxsph), constant h; time step by its
          two criteria only, Courant dt = 0.2 h / c with the EOS sound speed
          (no viscosity term) and dt = 0.005 / |div v| (no acceleration or
          damage limit); the EOS sound speed also in the viscosity.  Not
          reproduced: its floor c^2 >= A / (4 rho0) for Tillotson.
        * ``"miluphcuda"``: squared von Mises factor, sqrt(J2) in the
          pressure-dependent models, no (1 - D) S (its DAMAGE_ACTS_ON_S = 0
          default), and its support-radius constants converted to jaxsph's
          textbook h: AV alpha = 2 alpha_MC, beta = 4 beta_MC, eps = 4 eps_MC
          (mu_ij carries h), tensorial correction on.  Time step as its
          default integrator (rk2_adaptive) bounds it before the error
          control: dt <= 0.4 h_support / c = 0.8 h / c with the EOS sound speed
          and no viscosity term (with the viscosity term and jaxsph's alpha =
          2 alpha_MC the step was 3.4x smaller), plus its damage limit; the EOS
          sound speed also in the viscosity, as its soundspeed.cu gives it.
          R_s = support = 2h is already jaxsph's choice.
        """
        kw: dict = {}
        if code == "benz_asphaug":
            kw = dict(fracture=GradyKipp())
        elif code == "opensph":
            kw = dict(jaumann=False, damage_on_deviator=False,
                      rheology=Rheology(damage_weakens_yield=True),
                      fracture=GradyKipp(count_exponent=1.0 / 3.0),
                      viscosity=MonaghanViscosity(alpha=1.5, beta=3.0), smoothing="fixed", signal_speed="bulk",
                      timestep=TimeStepCriteria(courant=0.2, courant_viscosity=False, acceleration=None,
                                                divergence=0.005, damage=None))
        elif code == "miluphcuda":
            kw = dict(damage_on_deviator=False, correction=True, correction_det_range=(0.2, 5.0),
                      correction_entry_max=5.0,
                      rheology=Rheology(return_mapping="squared", invariant="sqrtJ2"),
                      fracture=GradyKipp(),
                      viscosity=MonaghanViscosity(alpha=2.0, beta=8.0, eps=0.04),
                      signal_speed="bulk",
                      timestep=TimeStepCriteria(courant=0.8, courant_viscosity=False, acceleration=None))
        else:
            raise ValueError(f"conventions = {code!r}: choose 'benz_asphaug', 'opensph' or 'miluphcuda'")
        kw.update(overrides)
        return cls(materials, **kw)
