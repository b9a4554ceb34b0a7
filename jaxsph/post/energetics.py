"""Impact energetics and the published scaling laws they are compared with (SI).

* Specific impact energy  Q = m_p v^2 / (2 M_t)                     [J kg^-1]
* Leinhardt & Stewart (2012) reduced-mass form  Q_R = mu V^2 / (2 M_tot),
  mu = m_p M_t / (m_p + M_t)                                         [J kg^-1]
* Benz & Asphaug (1999) threshold  Q*_D = Q0 (R/1 cm)^a + B rho (R/1 cm)^b
  in the paper's cgs (erg/g, rho in g cm^-3), returned in J kg^-1 (x 1e-4).
  Parameters per material and impact speed are in the material library
  (``qstar_ba99``); the law of the tabulated speed nearest the impact's is used
  (BA99 fitted 3 and 5 km/s for basalt) and its status is reported.
* Largest-remnant laws: BA99's linear fit and LS2012's universal law with its
  super-catastrophic branch (BA99's as in Morbidelli et al. 2009, eqs. 10-11; Leinhardt & Stewart 2012,
  eqs. 5 and 44).

All functions are plain jnp arithmetic, so they are differentiable.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jaxsph.materials import library as _materials


def specific_energy(m_projectile, m_target, speed):
    """Q = m_p v^2 / (2 M_t) [J/kg]."""
    return 0.5 * m_projectile * speed**2 / m_target


def reduced_specific_energy(m_projectile, m_target, speed):
    """Leinhardt & Stewart (2012) Q_R = mu V^2 / (2 M_tot) [J/kg] (no angle correction)."""
    mu = m_projectile * m_target / (m_projectile + m_target)
    return 0.5 * mu * speed**2 / (m_projectile + m_target)


@dataclasses.dataclass(frozen=True)
class QStarLaw:
    """One Benz & Asphaug (1999) Q*_D fit (cgs parameters as published)."""

    Q0: float   # erg g^-1
    a: float
    B: float    # erg cm^3 g^-2
    b: float
    speed: float  # m/s, the impact speed it was fitted at
    status: str = ""

    def __call__(self, radius, rho):
        """Q*_D [J/kg] of a target of ``radius`` [m] and density ``rho`` [kg m^-3]."""
        r_cm = radius * 100.0
        erg_per_g = self.Q0 * r_cm**self.a + self.B * (rho * 1e-3) * r_cm**self.b
        return 1e-4 * erg_per_g


def qstar_law(material: str, speed: float) -> QStarLaw:
    """The library's BA99 law for ``material`` at the fitted speed nearest ``speed`` [m/s]."""
    lib = _materials.library()
    if material not in lib:
        raise ValueError(f"material {material!r} is not in the library; available: {sorted(lib)}")
    laws = lib[material].get("qstar_ba99", [])
    if not laws:
        raise ValueError(f"material {material!r} has no Benz & Asphaug (1999) Q*_D law in the library")
    best = min(laws, key=lambda d: abs(np.log(d["speed"] / speed)))
    return QStarLaw(Q0=best["Q0"], a=best["a"], B=best["B"], b=best["b"], speed=best["speed"],
                    status=best.get("status", ""))


def largest_remnant_ba99(q_ratio):
    """BA99 linear law (Morbidelli et al. 2009 eqs. 10-11): M_LR/M_T; negative = pulverised."""
    q = jnp.asarray(q_ratio)
    return jnp.where(q < 1.0, -0.5 * (q - 1.0) + 0.5, -0.35 * (q - 1.0) + 0.5)


def largest_remnant_ls2012(q_ratio):
    """Leinhardt & Stewart (2012) universal law in Q_R/Q*_RD: linear (eq. 5) up to 1.8,
    super-catastrophic 0.1 (q/1.8)^-1.5 (eq. 44) above."""
    q = jnp.asarray(q_ratio)
    return jnp.where(q < 1.8, -0.5 * (q - 1.0) + 0.5, 0.1 * (jnp.maximum(q, 1.8) / 1.8) ** -1.5)


def escape_speed(mass, radius, G: float = 6.674e-11):
    """sqrt(2 G M / R) [m/s]."""
    return jnp.sqrt(2.0 * G * mass / radius)


def summary(m_projectile: float, m_target: float, speed: float, radius: float, rho: float, material: str,
            angle_deg: float | None = None) -> dict:
    """The numbers a run reports at its start: Q, Q_R, Q*_D (with its source), Q/Q*_D, laws.
    A target material without a BA99 law in the library (a laboratory polymer, a material the
    config defines) gets Q, Q_R and the escape speed only: no Q*_D keys."""
    q = float(specific_energy(m_projectile, m_target, speed))
    out = {"Q": q, "Q_R": float(reduced_specific_energy(m_projectile, m_target, speed)),
           "v_esc_target": float(escape_speed(m_target, radius)),
           "m_projectile": m_projectile, "m_target": m_target, "speed": speed}
    try:
        law = qstar_law(material, speed)
    except ValueError:
        law = None
    if law is not None:
        qs = float(law(radius, rho))
        out.update({"QstarD": qs, "Q_over_QstarD": q / qs,
                    "QstarD_law": f"Benz & Asphaug 1999, {material}, {law.speed / 1e3:g} km/s ({law.status})",
                    "M_LR_ba99": float(largest_remnant_ba99(q / qs)),
                    "M_LR_ls2012": float(largest_remnant_ls2012(q / qs))})
    if angle_deg is not None:
        out["angle_deg"] = angle_deg
    return out
