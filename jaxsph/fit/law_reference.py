"""A published largest-remnant law as a calibration reference.

Benz & Asphaug (1999) define the catastrophic-disruption threshold Q*_D as
the specific impact energy Q = m_p v^2 / (2 M_t) that leaves the largest
remnant with half the target's mass, and fit Q*_D(R) per material and speed
(``energetics.qstar_law``); Leinhardt & Stewart (2012) give the universal
M_LR/M_tot = 1 - Q/(2 Q*) below 1.8 Q* (``energetics.largest_remnant_ls2012``).
Together they predict M_LR/M_tot for any impact, which is what this reference
holds the model to:

* members: one impact per ratio q in ``q_ratios``, the run config's target,
  speed and angle, the projectile radius chosen so that Q/Q*_D = q
  (r_p = R_t (2 q Q*_D rho_t / (rho_p v^2))^(1/3));
* each member's target value: the law at the q its particles realise
  (``scenario`` scales the particle masses to the sphere's, so this equals
  the requested q; computed from the particles as a safeguard);
* the loss: mean over members of (f_i - law(q_i))^2, f the observable --
  ``largest_intact`` (the most massive intact fragment, the strength-regime
  M_LR, for targets where gravity binds nothing) or ``largest_remnant`` (the
  smooth bound clump, the gravity regime).

LS2012's law is written in Q_R / Q*_RD (reduced mass, Q*_RD of the
combined mass); for m_p << M_t both equal Q / Q*_D to within m_p/M_t, which
is how it is used here.
"""

from __future__ import annotations

import copy
import dataclasses

import jax.numpy as jnp

from jaxsph.impact import config as _config
from jaxsph.post import energetics
from jaxsph.schema import is_number
from jaxsph.materials import library as _materials
from jaxsph.fit.experiment import Experiment
from jaxsph.fit.objectives import loss_terms

LAWS = {"ls2012": energetics.largest_remnant_ls2012, "ba99": energetics.largest_remnant_ba99}
LAW_NAMES = {"ls2012": "Leinhardt & Stewart (2012)", "ba99": "Benz & Asphaug (1999) linear"}
OBSERVABLES = ("largest_intact", "largest_remnant")


@dataclasses.dataclass(frozen=True)
class Member:
    """One impact of the ensemble (SI)."""

    q_nominal: float  # the requested Q/Q*_D
    q: float  # Q/Q*_D of the particles
    projectile_radius: float  # m
    qstar: float  # Q*_D of the target, J/kg
    target: float  # the law's M_LR/M_tot at q
    experiment: Experiment


def _bodies(raw: dict):
    imp = raw.get("impact") or {}
    names = {b.get("name"): b for b in raw.get("bodies", [])}
    t, p = names.get(imp.get("target", "target")), names.get(imp.get("projectile", "projectile"))
    if t is None or p is None:
        raise _config.ConfigError("a law reference needs a run config with an [impact] between a target and a "
                                  "projectile body")
    for b in (t, p):
        if b.get("shape", "sphere") != "sphere":
            raise _config.ConfigError(f"bodies.{b.get('name')}.shape = {b.get('shape')!r}: a law reference "
                                      f"needs spherical bodies (Q*_D is a law of the radius)")
    return t, p


def _rho0(raw: dict, name: str) -> float:
    """Reference density [kg m^-3] of a material as the run config defines it (library entry or
    [materials.NAME] table)."""
    return float(_materials.material(name, **raw.get("materials", {}).get(name, {})).rho0)


def qstar(raw: dict) -> tuple[float, str]:
    """(Q*_D [J/kg], its source) of the run config's target at its impact speed."""
    t, _ = _bodies(raw)
    try:
        law = energetics.qstar_law(t["material"], float(raw["impact"]["speed"]))
    except ValueError as e:
        raise _config.ConfigError(f"calibration.reference.kind = \"law\": {e}") from None
    rho = _rho0(raw, t["material"])
    return float(law(float(t["radius"]), rho)), (f"Benz & Asphaug 1999 {t['material']} at "
                                                 f"{law.speed / 1e3:g} km/s ({law.status})")


def member_config(raw: dict, q: float) -> tuple[dict, float]:
    """(raw run config with the projectile radius for Q/Q*_D = ``q``, that radius [m])."""
    if not (is_number(q) and q > 0):
        raise _config.ConfigError(f"calibration.reference.q_ratios: {q!r} is not a positive number")
    raw = copy.deepcopy(raw)
    t, p = _bodies(raw)
    rho_t, rho_p = _rho0(raw, t["material"]), _rho0(raw, p["material"])
    qs, _ = qstar(raw)
    v = float(raw["impact"]["speed"])
    r_p = float(t["radius"]) * (2.0 * q * qs * rho_t / (rho_p * v**2)) ** (1.0 / 3.0)
    p["radius"] = r_p
    p.pop("spacing", None)
    return raw, r_p


def realised_ratio(exp: Experiment, qs: float, speed: float) -> float:
    """Q/Q*_D of the experiment's particles."""
    m = exp.geometry.m
    proj = exp.geometry.is_projectile
    mp, mt = float(jnp.sum(jnp.where(proj, m, 0.0))), float(jnp.sum(jnp.where(proj, 0.0, m)))
    return float(energetics.specific_energy(mp, mt, speed)) / qs


def members(raw: dict, q_ratios, law: str, make) -> list[Member]:
    """The ensemble: ``make(validated_run_config) -> Experiment`` per ratio."""
    if law not in LAWS:
        raise _config.ConfigError(f"calibration.reference.law = {law!r}: choose one of {sorted(LAWS)}")
    qs, _ = qstar(raw)
    out = []
    for q in q_ratios:
        mraw, r_p = member_config(raw, q)
        exp = make(_config.validate(mraw))
        qr = realised_ratio(exp, qs, float(raw["impact"]["speed"]))
        out.append(Member(q_nominal=float(q), q=qr, projectile_radius=r_p, qstar=qs,
                          target=float(LAWS[law](qr)), experiment=exp))
    return out


def term_name(m: Member) -> str:
    return f"q{m.q_nominal:g}"


def make_loss(mem: list[Member], obs, observable: str, tf):
    """theta -> (loss, (terms, pred, diag)): the mean squared misfit of ``observable``
    over the members (``pred[observable]`` holds one value per member)."""
    if observable not in OBSERVABLES:
        raise _config.ConfigError(f"calibration.reference.observable = {observable!r}: choose one of "
                                  f"{list(OBSERVABLES)}")

    def loss(theta):
        params = tf.to_params(theta)
        vals, terms = [], {}
        bad = shortened = overflow = jnp.asarray(False)
        for m in mem:
            state, diag = m.experiment.run(params)
            pred = m.experiment.observe(state, obs)
            vals.append(pred[observable])
            terms[term_name(m)] = loss_terms(pred, {observable: jnp.asarray(m.target)})[observable]
            bad, shortened, overflow = bad | diag["bad"], shortened | diag["shortened"], overflow | pred["overflow"]
        total = sum(terms.values()) / len(mem)
        return total, (terms, {observable: jnp.stack(vals), "overflow": overflow},
                       {"bad": bad, "shortened": shortened})

    return loss


__all__ = ["LAWS", "OBSERVABLES", "Member", "members", "member_config", "qstar", "realised_ratio", "make_loss",
           "term_name"]
