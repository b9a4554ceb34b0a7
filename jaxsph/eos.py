"""Equations of state P(rho, u) and the sound speed derived from them.

All in SI: density rho in kg m^-3, specific internal energy u in J kg^-1,
pressure in Pa, sound speed in m s^-1.  Every EOS is a small equinox module
whose float fields are differentiable parameters.

The sound speed is never coded by hand: it is the adiabatic derivative of
the very same pressure function,

    c^2 = (dP/drho)_u + P / rho^2 (dP/du)_rho,

taken by forward-mode autodiff (``jax.jvp``), floored at ``c_min``.  This
avoids the sound-speed formula slips catalogued in physics-notes section 4.2.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

Scalar = Float[Array, "..."]


class EquationOfState(eqx.Module):
    """Base: subclasses implement ``pressure``; ``c_min`` is the sound-speed floor (m/s)."""

    def pressure(self, rho: Scalar, u: Scalar) -> Scalar:
        raise NotImplementedError

    def sound_speed_floor(self) -> float | Scalar:
        return 0.0

    def pressure_and_sound_speed(self, rho: Scalar, u: Scalar) -> tuple[Scalar, Scalar]:
        p, dp_drho = jax.jvp(lambda r: self.pressure(r, u), (rho,), (jnp.ones_like(rho),))
        _, dp_du = jax.jvp(lambda e: self.pressure(rho, e), (u,), (jnp.ones_like(u),))
        c2 = dp_drho + p / (rho * rho) * dp_du
        cmin = self.sound_speed_floor()
        c = jnp.sqrt(jnp.maximum(c2, jnp.asarray(cmin, rho.dtype) ** 2))
        return p, c


class IdealGas(EquationOfState):
    """P = (gamma - 1) rho u."""

    gamma: float | Scalar = 5.0 / 3.0

    def __check_init__(self):
        _require_static(self.gamma > 1.0, "gamma", self.gamma, "must be > 1")

    def pressure(self, rho, u):
        return (self.gamma - 1.0) * rho * u


class Murnaghan(EquationOfState):
    """P = (K0 / n) [(rho/rho0)^n - 1]; P = 0 below ``rho_limit * rho0`` (cavitation cut).

    n = 1 is the "liquid" EOS P = K0 (rho/rho0 - 1) used by the ring and rod tests.
    """

    rho0: float | Scalar
    bulk_modulus: float | Scalar
    n: float | Scalar = 1.0
    rho_limit: float = eqx.field(static=True, default=0.0)
    c_min_fraction: float = eqx.field(static=True, default=0.01)

    def __check_init__(self):
        _require_static(self.rho0 > 0, "rho0", self.rho0, "must be > 0")
        _require_static(self.bulk_modulus > 0, "bulk_modulus", self.bulk_modulus, "must be > 0")
        _require_static(self.n > 0, "n", self.n, "must be > 0")

    def pressure(self, rho, u):
        eta = rho / self.rho0
        p = self.bulk_modulus / self.n * (eta**self.n - 1.0)
        return jnp.where(eta < self.rho_limit, 0.0, p)

    def sound_speed_floor(self):
        return self.c_min_fraction * jnp.sqrt(self.bulk_modulus / self.rho0)


class Tillotson(EquationOfState):
    """Tillotson (1962) EOS with the branch logic of miluphcuda (physics-notes 4.1).

    With eta = rho/rho0, mu = eta - 1, z = rho0/rho - 1, omega = 1 + u/(E0 eta^2):

        P_c = (a + b/omega) rho u + A mu + B mu^2                      (compressed/cold)
        P_e = a rho u + [b rho u/omega + A mu exp(-beta z)] exp(-alpha z^2)   (expanded/hot)

    Branches, in order: (1) eta < rho_limit and u < E_cv -> P = 0;
    (2) u <= E_iv or eta >= 1 -> P_c; (3) u >= E_cv -> P_e;
    (4) E_iv < u < E_cv -> linear blend in u of P_c and P_e (Melosh).
    ``expanded_cold_b=False`` drops the B mu^2 term in expanded cold states
    (Spheral's choice); the default keeps it as miluphcuda and the seed do.
    The seed's hot-branch exponentials exp(-beta(rho0/rho - 1)) and
    exp(-alpha(rho0/rho - 1)) read alpha z, not alpha z^2; every public code
    (miluphcuda, Spheral, SWIFT, OpenSPH) and Tillotson's paper use z^2 in the
    outer factor, so we do too.
    """

    rho0: float | Scalar
    A: float | Scalar
    B: float | Scalar
    a: float | Scalar
    b: float | Scalar
    alpha: float | Scalar
    beta: float | Scalar
    E0: float | Scalar
    E_iv: float | Scalar
    E_cv: float | Scalar
    rho_limit: float = eqx.field(static=True, default=0.9)
    expanded_cold_b: bool = eqx.field(static=True, default=True)
    c_min_fraction: float = eqx.field(static=True, default=0.01)

    def __check_init__(self):
        for name in ("rho0", "A", "E0", "E_iv", "E_cv"):
            _require_static(getattr(self, name) > 0, name, getattr(self, name), "must be > 0")
        _require_static(self.E_cv > self.E_iv, "E_cv", self.E_cv, f"must exceed E_iv = {self.E_iv}")

    def _branches(self, rho, u):
        eta = rho / self.rho0
        mu = eta - 1.0
        z = self.rho0 / rho - 1.0
        omega = 1.0 + u / (self.E0 * eta * eta)
        bmu2 = self.B * mu * mu
        p_c = (self.a + self.b / omega) * rho * u + self.A * mu + bmu2
        p_c_expanded = p_c if self.expanded_cold_b else p_c - bmu2
        p_e = self.a * rho * u + (self.b * rho * u / omega + self.A * mu * jnp.exp(-self.beta * z)) * jnp.exp(
            -self.alpha * z * z)
        return eta, p_c, p_c_expanded, p_e

    def pressure(self, rho, u):
        eta, p_c, p_c_x, p_e = self._branches(rho, u)
        blend = (p_c_x * (self.E_cv - u) + p_e * (u - self.E_iv)) / (self.E_cv - self.E_iv)
        expanded = jnp.where(u <= self.E_iv, p_c_x, jnp.where(u >= self.E_cv, p_e, blend))
        p = jnp.where(eta >= 1.0, p_c, expanded)
        return jnp.where((eta < self.rho_limit) & (u < self.E_cv), 0.0, p)

    def sound_speed_floor(self):
        return self.c_min_fraction * jnp.sqrt(self.A / self.rho0)


def _require_static(ok, name, value, why):
    """Validate a parameter when it is concrete (skip under tracing)."""
    try:
        ok = bool(ok)
    except (jax.errors.TracerBoolConversionError, jax.errors.ConcretizationTypeError):
        return
    if not ok:
        raise ValueError(f"EOS parameter {name!r} = {value!r} {why}")


EOS_KINDS = {"ideal_gas": IdealGas, "murnaghan": Murnaghan, "tillotson": Tillotson}
