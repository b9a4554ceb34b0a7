"""Yield strength and the plastic return mapping (after miluphcuda's src/plasticity.cu and Spheral's Strength/).

``Rheology.yield_stress`` gives Y [Pa] per particle; ``Rheology.return_map``
scales the deviatoric stress back onto the yield surface, S <- f S, after
every step (the state therefore always satisfies the criterion).

Yield models, chosen per material (``Material.yield_model``, the key
``yield_model`` of a ``[materials.NAME]`` table; granite's library entry is
``"collins"``, the others ``"von_mises"``), or forced for every material by
``Rheology(model=...)``:

* ``"elastic"``: no yielding.
* ``"von_mises"``: Y = Y0, with melt weakening Y0 (1 - u/u_melt)+ (Benz &
  Asphaug 1994; OpenSPH) when ``melt_weakening`` and the material has
  ``melt_energy``.
* ``"collins"`` (Collins et al. 2004; rock, pressure dependent):
  intact  Y_i = c + mu_i p / (1 + mu_i p / (Y_M - c)) for p > 0, c otherwise;
  damaged Y_d = min(mu_d max(p, 0), Y_i);  Y = (1 - D) Y_i + D Y_d.

Return mapping (``return_mapping``), with J2 = S:S / 2 and the equivalent
stress s = sqrt(3 J2):

* ``"radial"`` (default; Spheral, PySPH; the consistent radial return onto
  the von Mises cylinder): f = min(1, Y / s).  After it sqrt(3 J2) <= Y.
* ``"squared"`` (miluphcuda, and the seed as written): f = min(1, Y^2 / s^2).
  It over-returns stresses above yield (they end below the surface).

``invariant = "sqrtJ2"`` compares Y with sqrt(J2) instead of sqrt(3 J2), as
miluphcuda's pressure-dependent models do (a factor sqrt 3 in effective
strength against Spheral's CollinsStrength.cc); von Mises always uses sqrt(3 J2).

``damage_weakens_yield``: Y <- (1 - D) Y, the way OpenSPH lets damage act on
the deviator (no (1 - D) S factor in the stress).

Damage is counted once.  The Collins model carries damage in its yield
surface (the D-weighted mean of intact and damaged strength), so for Collins
materials the deviator is never also reduced by (1 - D) (``Solid`` applies
``damage_on_deviator`` to the other materials only; with both, the damaged
friction could never act, since (1 - D) S -> 0 at D = 1 whatever Y_d is --
miluphcuda calls that combination "not reasonable"), and
``damage_weakens_yield`` together with a Collins material is refused.

Yielding is continuous in S (f has a kink at the surface), so gradients
exist almost everywhere; no relaxation is needed there, unlike flaw
activation.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax.numpy as jnp

from jaxsph.materials.library import YIELD_MODELS, yield_code


class Rheology(eqx.Module):
    """``model``: None (each material's ``yield_model``, passed per particle as
    ``prm["yield_model"]`` codes) or one of YIELD_MODELS for every particle."""

    model: Literal["elastic", "von_mises", "collins"] | None = eqx.field(static=True, default=None)
    return_mapping: Literal["radial", "squared"] = eqx.field(static=True, default="radial")
    invariant: Literal["sqrt3J2", "sqrtJ2"] = eqx.field(static=True, default="sqrt3J2")
    melt_weakening: bool = eqx.field(static=True, default=True)
    damage_weakens_yield: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if self.model is not None and self.model not in YIELD_MODELS:
            raise ValueError(f"strength.model = {self.model!r}: choose one of {list(YIELD_MODELS)} (or None: "
                             "each material's yield_model)")
        for name, val, ok in (
                              ("return_mapping", self.return_mapping, ("radial", "squared")),
                              ("invariant", self.invariant, ("sqrt3J2", "sqrtJ2"))):
            if val not in ok:
                raise ValueError(f"strength.{name} = {val!r}: choose one of {list(ok)}")

    def codes(self, prm: dict, shape) -> jnp.ndarray:
        """The yield model of every particle, as YIELD_MODELS indices."""
        if self.model is not None:
            return jnp.full(shape, yield_code(self.model), jnp.int32)
        return jnp.broadcast_to(prm.get("yield_model", yield_code("von_mises")), shape)

    def collins_mask(self, prm: dict, shape) -> jnp.ndarray:
        """True for the particles whose yield model is Collins (damage in Y, not in S)."""
        return self.codes(prm, shape) == yield_code("collins")

    def yield_stress(self, prm: dict, p, u, D):
        """Y [Pa]; ``prm`` holds per-particle arrays yield_stress, melt_energy,
        cohesion, friction_intact, friction_damaged (missing ones are 0) and,
        with ``model = None``, yield_model codes."""
        if self.model == "elastic":
            return jnp.full_like(p, jnp.inf)
        code = self.codes(prm, p.shape)
        y0 = prm["yield_stress"]
        y = y0
        if self.model != "von_mises":
            c, mi, md = prm["cohesion"], prm["friction_intact"], prm["friction_damaged"]
            pp = jnp.maximum(p, 0.0)
            span = jnp.maximum(y0 - c, jnp.finfo(p.dtype).tiny)
            yi = c + mi * pp / (1.0 + mi * pp / span)
            yd = jnp.minimum(md * pp, yi)
            y = jnp.where(code == yield_code("collins"), (1.0 - D) * yi + D * yd, y)
        y = jnp.where(code == yield_code("elastic"), jnp.inf, y)
        if self.melt_weakening:
            um = prm["melt_energy"]
            has = um > 0
            factor = jnp.clip(1.0 - u / jnp.where(has, um, 1.0), 0.0, 1.0)
            y = jnp.where(has, jnp.where(factor > 0, y * factor, 0.0), y)  # inf * 0 must give 0
        if self.damage_weakens_yield:
            # an elastic particle (Y = inf) stays elastic: (1 - D) inf would be NaN at D = 1
            y = jnp.where(jnp.isinf(y), y, (1.0 - D) * y)
        return y

    def equivalent_stress(self, S, collins=False):
        """sqrt(3 J2), or sqrt(J2) where ``collins`` (a per-particle mask) and ``invariant = "sqrtJ2"``."""
        j2 = 0.5 * jnp.sum(S * S, axis=(-2, -1))
        factor = jnp.where(collins, 1.0, 3.0) if self.invariant == "sqrtJ2" else 3.0
        s2 = factor * j2
        # sqrt has an infinite slope at 0: keep the unstressed particle's gradient finite
        return jnp.where(s2 > 0, jnp.sqrt(jnp.where(s2 > 0, s2, 1.0)), 0.0)

    def return_map(self, S, Y, collins=False):
        """(S f, f) with f the yield factor above (``collins``: mask of Collins particles)."""
        if self.model == "elastic":
            return S, jnp.ones(S.shape[:-2], S.dtype)
        s = self.equivalent_stress(S, collins)
        over = s > Y
        ratio = jnp.where(over, Y / jnp.where(over, s, 1.0), 1.0)
        f = ratio * ratio if self.return_mapping == "squared" else ratio
        f = jnp.clip(f, 0.0, 1.0)
        return f[..., None, None] * S, f
