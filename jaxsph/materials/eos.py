"""Equations of state P(rho, u) and the sound speed derived from them.

All in SI: density rho in kg m^-3, specific internal energy u in J kg^-1,
pressure in Pa, sound speed in m s^-1.  Every EOS is a small equinox module
whose float fields are differentiable parameters.

The sound speed is never coded by hand: it is the adiabatic derivative of
the very same pressure function,

    c^2 = (dP/drho)_u + P / rho^2 (dP/du)_rho,

taken by forward-mode autodiff (``jax.jvp``), floored at ``c_min``.  This
avoids the sound-speed formula slips found in miluphcuda's src/soundspeed.cu.
The one exception is :class:`Tabulated`, whose sound speed is a column of its
table (autodiff of a piecewise-bilinear P would be piecewise constant).
"""

from __future__ import annotations

import math
import os
import pathlib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

Scalar = Float[Array, "..."]


class EquationOfState(eqx.Module):
    """Base: subclasses implement ``pressure``; ``c_min`` is the sound-speed floor (m/s)."""

    def pressure(self, rho: Scalar, u: Scalar) -> Scalar:
        raise NotImplementedError

    def sound_speed_floor(self) -> float | Scalar:
        return 0.0

    def pressure_and_sound_speed_squared(self, rho: Scalar, u: Scalar) -> tuple[Scalar, Scalar]:
        """P and the unfloored c^2 = (dP/drho)_u + P/rho^2 (dP/du)_rho (m^2 s^-2), by autodiff."""
        rho, u = jnp.broadcast_arrays(jnp.asarray(rho), jnp.asarray(u))
        p, dp_drho = jax.jvp(lambda r: self.pressure(r, u), (rho,), (jnp.ones_like(rho),))
        _, dp_du = jax.jvp(lambda e: self.pressure(rho, e), (u,), (jnp.ones_like(u),))
        return p, dp_drho + p / (rho * rho) * dp_du

    def pressure_and_sound_speed(self, rho: Scalar, u: Scalar) -> tuple[Scalar, Scalar]:
        rho = jnp.asarray(rho)
        p, c2 = self.pressure_and_sound_speed_squared(rho, u)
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
    """Tillotson (1962) EOS with the branch logic of miluphcuda and a continuous tension cut.

    With eta = rho/rho0, mu = eta - 1, z = rho0/rho - 1, omega = 1 + u/(E0 eta^2):

        P_c = (a + b/omega) rho u + A mu + B mu^2                      (compressed/cold)
        P_e = a rho u + [b rho u/omega + A mu exp(-beta z)] exp(-alpha z^2)   (expanded/hot)

    Branches (Tillotson 1962; Melosh 1989, Impact Cratering, appendix II; miluphcuda
    ``pressure.cu``): (1) u <= E_iv or eta >= 1 -> P_c; (2) u >= E_cv -> P_e;
    (3) E_iv < u < E_cv -> linear blend in u of P_c and P_e, both at the actual u.
    These three pieces join continuously (at eta = 1, z = mu = 0 makes P_c = P_e).
    ``expanded_cold_b=False`` drops the B mu^2 term in expanded cold states
    (Spheral's choice, after Saito et al. 2008); the default keeps it as miluphcuda does.
    The seed's hot-branch exponentials exp(-beta(rho0/rho - 1)) and
    exp(-alpha(rho0/rho - 1)) read alpha z, not alpha z^2; every public code
    (miluphcuda, Spheral, SWIFT, OpenSPH) and Tillotson's paper use z^2 in the
    outer factor, so we do too.

    Tension cut (``rho_limit``, ``tension_ramp``).  The cut exists to forbid tension
    in strongly expanded cold material, where Tillotson's fit has no physical meaning.
    miluphcuda (Schaefer et al. 2016, ``pressure.cu``) sets P = 0 whenever
    eta < rho_limit and u < E_cv, whatever the sign of P: that also deletes positive
    (thermal) pressure and is discontinuous in rho (basalt, u = 3 MJ/kg: 12 GPa -> 0
    across eta = 0.9) and in u (at E_cv, up to 80 GPa).  Other codes: Spheral
    (``TillotsonEquationOfState.cc``) has no such cut, only a global minimum pressure;
    SWIFT (``tillotson.h``) ramps the whole P_c linearly to zero between eta_zero and
    eta_min (0.875 and 0.925 for water and ice; off for its basalt, granite, iron) and
    then floors every P at P_min, so it has no tension anywhere; the Tillotson library
    of Reinhardt & Stadel (chreinhardt/tillotson) zeroes a negative cold term and cuts
    the total P at zero, and its optional Melosh (1989) mode, which cuts the cold term
    below 0.8 rho0, is noted in its own comments to make P(rho) jump.
    We take a continuous form, applied to negative pressure only and at every u:

        s(eta) = clip((eta - rho_limit) / tension_ramp, 0, 1)
        P = P_T           where P_T >= 0     (positive pressure is never cut)
        P = s(eta) P_T    where P_T <  0     (tension ramped to zero)

    with P_T the branch pressure above.  So: no tension at all for eta <= rho_limit
    (the intent of miluphcuda's cut, kept exactly); full Tillotson tension for
    eta >= rho_limit + tension_ramp (as in miluphcuda); a linear ramp in between, the
    device SWIFT uses (with its width, 0.05, as our default; SWIFT centres it on 0.9,
    we start it at rho_limit so that "no tension below rho_limit" stays exact).
    P is continuous in rho and u because P_T is and max(P_T, 0) + s min(P_T, 0) is a
    continuous function of a continuous P_T; it is piecewise smooth (Lipschitz), so
    the autodiff sound speed stays finite; it is floored at ``c_min_fraction``
    sqrt(A/rho0) where c^2 is small or negative (e.g. in the ramp).
    The cut acts for u >= E_cv too (miluphcuda's does not): otherwise P would jump
    at u = E_cv wherever P_T < 0 there.  For the library basalt, ice and granite,
    P_T >= 0 at eta < 0.9, u >= E_cv on [0.1, 3] rho0 x [0, 1e8] J/kg, so this
    changes nothing there.  ``rho_limit = 0`` switches the cut off (miluphcuda's
    nakamura test).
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
    tension_ramp: float = eqx.field(static=True, default=0.05)
    expanded_cold_b: bool = eqx.field(static=True, default=True)
    c_min_fraction: float = eqx.field(static=True, default=0.01)

    def __check_init__(self):
        for name in ("rho0", "A", "E0", "E_iv", "E_cv"):
            _require_static(getattr(self, name) > 0, name, getattr(self, name), "must be > 0")
        _require_static(self.E_cv > self.E_iv, "E_cv", self.E_cv, f"must exceed E_iv = {self.E_iv}")
        _require_static(0.0 <= self.rho_limit < 1.0, "rho_limit", self.rho_limit, "must be in [0, 1)")
        _require_static(self.tension_ramp > 0.0, "tension_ramp", self.tension_ramp, "must be > 0")
        if self.rho_limit > 0.0:
            _require_static(self.rho_limit + self.tension_ramp <= 1.0, "tension_ramp", self.tension_ramp,
                            f"must be <= 1 - rho_limit = {1.0 - self.rho_limit:g} (the ramp lies in expansion)")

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

    def uncut_pressure(self, rho, u):
        """The branch pressure P_T, before the tension cut (Pa)."""
        eta, p_c, p_c_x, p_e = self._branches(rho, u)
        blend = (p_c_x * (self.E_cv - u) + p_e * (u - self.E_iv)) / (self.E_cv - self.E_iv)
        expanded = jnp.where(u <= self.E_iv, p_c_x, jnp.where(u >= self.E_cv, p_e, blend))
        return jnp.where(eta >= 1.0, p_c, expanded)

    def tension_factor(self, rho):
        """s(eta) in [0, 1]: the fraction of Tillotson tension kept (1 where no cut)."""
        if self.rho_limit <= 0.0:
            return jnp.ones_like(rho)
        return jnp.clip((rho / self.rho0 - self.rho_limit) / self.tension_ramp, 0.0, 1.0)

    def pressure(self, rho, u):
        p = self.uncut_pressure(rho, u)
        if self.rho_limit <= 0.0:
            return p
        return jnp.where(p < 0.0, self.tension_factor(rho) * p, p)

    def sound_speed_floor(self):
        return self.c_min_fraction * jnp.sqrt(self.A / self.rho0)


class MieGruneisen(EquationOfState):
    """Mie-Grueneisen EOS referenced to a linear Us-up shock Hugoniot.

    Parameters (SI): ``rho0`` reference density (kg m^-3), ``c0`` bulk sound speed
    (m s^-1), ``s`` Hugoniot slope in Us = c0 + s up (dimensionless), ``gamma0``
    Grueneisen parameter at rho0, with Gamma rho = Gamma0 rho0 (dimensionless).
    With chi = 1 - rho0/rho (volumetric compression) and mu = rho/rho0 - 1:

      compression (chi >= 0), reference = principal Hugoniot (Rankine-Hugoniot with
      Us = c0 + s up eliminates Us and up):
        P_H = rho0 c0^2 chi / (1 - s chi)^2                               [Pa]
        E_H = P_H chi / (2 rho0)                                          [J kg^-1]
        P   = P_H + Gamma0 rho0 (u - E_H)

      expansion (chi < 0), no Hugoniot exists; the reference is the linear curve
        P   = rho0 c0^2 mu + Gamma0 rho0 u
      as in Steinberg's Grueneisen form (UCRL-MA-106439, 1991; Change 1, 1996) as
      Spheral implements it (``GruneisenEquationOfState.cc``, mu <= 0 branch).
      It stays finite down to rho = 0 (P -> -rho0 c0^2 + Gamma0 rho0 u), unlike
      rho0 c0^2 chi, which diverges like -rho0/rho.  With S2 = S3 = 0 and b = 0
      Steinberg's compressed form is algebraically the P_H, E_H form above.
    The two branches meet with equal P and dP/drho at rho0 (both slopes are c0^2), so
    c(rho0, u = 0) = c0.  The sound speed is the autodiff c^2 of the base class,
    floored at ``c_min_fraction`` c0.  The EOS allows tension in expansion; a spall
    or cavitation limit is not part of it.

    Range of validity (static fields): rho/rho0 in [eta_min, eta_max], u in
    [0, u_max].  P_H is singular at chi = 1/s (rho/rho0 = s/(s - 1)); ``eta_max``
    defaults to chi_max = 0.9 min(1, 1/s), and a larger eta_max must keep chi_max
    < 1/s.  At construction with concrete parameters, c^2 (autodiff, unfloored) is
    evaluated on a 65 x 17 grid of that range (plus rho0) and must be > 0 there;
    otherwise a ValueError names the parameters and the range.  (In expansion
    c^2 = c0^2 (1 + Gamma0 mu/eta^2) + Gamma0^2 rho0^2 u/rho^2, which turns negative
    at u = 0 below eta* = (sqrt(Gamma0^2 + 4 Gamma0) - Gamma0)/2, e.g. 0.73 for
    Gamma0 = 2: hence the default eta_min = 0.8.)  Outside the range the same
    formulas are evaluated, unchecked.  The Us-up fits themselves are measured over
    a limited up range (see each library entry's source).
    """

    rho0: float | Scalar
    c0: float | Scalar
    s: float | Scalar
    gamma0: float | Scalar
    eta_min: float = eqx.field(static=True, default=0.8)
    eta_max: float | None = eqx.field(static=True, default=None)
    u_max: float = eqx.field(static=True, default=1.0e8)
    c_min_fraction: float = eqx.field(static=True, default=0.01)

    def __check_init__(self):
        for name in ("rho0", "c0", "s", "gamma0"):
            _require_static(getattr(self, name) > 0, name, getattr(self, name), "must be > 0")
        _require_static(0.0 < self.eta_min <= 1.0, "eta_min", self.eta_min, "must be in (0, 1]")
        _require_static(self.u_max > 0.0, "u_max", self.u_max, "must be > 0")
        try:
            s = float(self.s)
        except (TypeError, jax.errors.ConcretizationTypeError):
            return
        if self.eta_max is not None:
            _require_static(self.eta_max > 1.0, "eta_max", self.eta_max, "must be > 1")
            chi_max = 1.0 - 1.0 / self.eta_max
            if s > 1.0 and not chi_max < 1.0 / s:
                raise ValueError(f"EOS parameter 'eta_max' = {self.eta_max!r} must be below the Hugoniot "
                                 f"singularity rho/rho0 = s/(s - 1) = {s / (s - 1.0):.6g} (s = {s!r})")
        self._check_sound_speed()

    def valid_range(self) -> tuple[float, float, float]:
        """(eta_min, eta_max, u_max) of the documented range (needs a concrete ``s``)."""
        if self.eta_max is not None:
            return self.eta_min, float(self.eta_max), self.u_max
        chi_max = 0.9 * min(1.0, 1.0 / float(self.s))
        return self.eta_min, 1.0 / (1.0 - chi_max), self.u_max

    def _check_sound_speed(self):
        try:
            vals = {k: float(getattr(self, k)) for k in ("rho0", "c0", "s", "gamma0")}
        except (TypeError, jax.errors.ConcretizationTypeError):
            return  # traced parameters (inside jit/grad): nothing to check
        eta_min, eta_max, u_max = self.valid_range()
        with jax.ensure_compile_time_eval():
            eta = np.union1d(np.linspace(eta_min, eta_max, 65), [1.0])
            rho = jnp.asarray(vals["rho0"] * eta)[:, None]
            u = jnp.asarray(np.linspace(0.0, u_max, 17))[None, :]
            _, c2 = self.pressure_and_sound_speed_squared(rho, u)
            c2 = np.asarray(c2)
        bad = ~(c2 > 0.0)  # also catches NaN
        if bad.any():
            i, j = np.unravel_index(np.argmin(np.where(np.isnan(c2), -np.inf, c2)), c2.shape)
            params = ", ".join(f"{k} = {v:g}" for k, v in vals.items())
            raise ValueError(
                f"Mie-Grueneisen parameters ({params}) give c^2 = {c2[i, j]:.4g} m^2/s^2 <= 0 at rho/rho0 = "
                f"{eta[i]:.4g}, u = {float(u[0, j]):.4g} J/kg, inside the range of validity eta_min = {eta_min:g} "
                f"<= rho/rho0 <= eta_max = {eta_max:.4g}, 0 <= u <= u_max = {u_max:g}: change gamma0 / s / c0, "
                f"or narrow the range (eta_min, eta_max, u_max)")

    def hugoniot(self, rho):
        """(P_H [Pa], E_H [J kg^-1]) on the principal Hugoniot, for rho >= rho0."""
        chi = 1.0 - self.rho0 / rho
        chi = jnp.where(chi >= 0.0, chi, 0.0)  # not jnp.maximum: its derivative at chi = 0 is 1/2
        p_h = self.rho0 * self.c0**2 * chi / (1.0 - self.s * chi) ** 2
        return p_h, p_h * chi / (2.0 * self.rho0)

    def pressure(self, rho, u):
        chi = 1.0 - self.rho0 / rho
        compressed = chi >= 0.0
        # the compressed formula sees chi = 0 in expansion, so its (unused) branch and
        # gradient stay finite there
        p_h, e_h = self.hugoniot(jnp.where(compressed, rho, self.rho0))
        p_comp = p_h + self.gamma0 * self.rho0 * (u - e_h)
        p_exp = self.rho0 * self.c0**2 * (rho / self.rho0 - 1.0) + self.gamma0 * self.rho0 * u
        return jnp.where(compressed, p_comp, p_exp)

    def sound_speed_floor(self):
        return self.c_min_fraction * self.c0


TABLE_COLUMNS = ("rho[kg/m^3]", "u[J/kg]", "P[Pa]", "c[m/s]")
TABLE_HEADER = "# " + " ".join(TABLE_COLUMNS)


class Tabulated(EquationOfState):
    """Tabulated EOS (ANEOS/SESAME style): bilinear interpolation of P and c in (rho, u).

    File format (plain text, read by :func:`read_table`):

    * Lines whose first non-blank character is ``#`` are comments; blank lines are
      ignored.  Comments may carry any free text (source, units, generator).
    * Header (required): the *last* comment line before the first data line must
      read exactly ``# rho[kg/m^3] u[J/kg] P[Pa] c[m/s]`` (tokens separated by any
      whitespace).  It fixes the column order and the SI units.
    * Data lines: four whitespace-separated numbers ``rho u P c`` (Python float
      syntax), in kg m^-3, J kg^-1, Pa, m s^-1.  All values finite, rho > 0, c >= 0.
    * Rectilinear grid, u fastest: all u values for the first rho, then all u values
      for the next rho, ...  rho strictly increases from block to block; within a
      block u strictly increases; every block lists the same u values (equal to
      1e-12 relative) in the same order; at least 2 rho and 2 u values.  Node
      spacing is free (uniform or logarithmic).
    Every format error is a ValueError naming the file, the line and the column.

    Interpolation: bilinear in (rho, u) themselves on the given nodes (on a log-spaced
    grid this is still linear in rho between neighbouring nodes).  The error inside a
    cell of size h_rho x h_u is at most h_rho^2/8 max|P_rho rho| + h_u^2/8 max|P_uu|
    (same for c).  Outside the table, rho and u are clamped to the edge nodes, so P
    and c take their edge values and dP/drho, dP/du are zero there (jittable: no
    error can be raised under jit; check the range with :meth:`in_table`).
    The sound speed is the interpolated c column (not autodiff of the interpolated
    P, which is piecewise linear and noisy), floored at ``c_min`` (m/s).

    From a material dict: ``{kind = "table", file = "path", c_min = 0.0}``; a
    relative ``file`` is relative to the current working directory.
    """

    rho: Float[Array, " nr"]
    u: Float[Array, " nu"]
    P: Float[Array, "nr nu"]
    c: Float[Array, "nr nu"]
    c_min: float = eqx.field(static=True, default=0.0)
    source: str = eqx.field(static=True, default="")

    def __check_init__(self):
        for name, nd in (("rho", 1), ("u", 1), ("P", 2), ("c", 2)):
            if jnp.ndim(getattr(self, name)) != nd:
                raise ValueError(f"Tabulated EOS {name!r}: expected a {nd}-d array, got shape "
                                 f"{jnp.shape(getattr(self, name))}")
        shape = (jnp.shape(self.rho)[0], jnp.shape(self.u)[0])
        if shape[0] < 2 or shape[1] < 2:
            raise ValueError(f"Tabulated EOS needs at least 2 rho and 2 u nodes, got {shape}")
        for name in ("P", "c"):
            if jnp.shape(getattr(self, name)) != shape:
                raise ValueError(f"Tabulated EOS {name!r}: shape {jnp.shape(getattr(self, name))}, expected {shape}")
        for name in ("rho", "u"):
            nodes = getattr(self, name)
            _require_static(jnp.all(jnp.diff(nodes) > 0), name, "nodes", "must be strictly increasing")
        _require_static(self.c_min >= 0.0, "c_min", self.c_min, "must be >= 0")

    @classmethod
    def from_file(cls, path, *, c_min: float = 0.0) -> "Tabulated":
        """Read a table file (format in the class docstring); relative paths from the cwd."""
        rho, u, p, c = read_table(path)
        return cls(rho=jnp.asarray(rho), u=jnp.asarray(u), P=jnp.asarray(p), c=jnp.asarray(c), c_min=c_min,
                   source=str(path))

    @classmethod
    def from_eos(cls, eos: EquationOfState, rho, u, *, c_min: float = 0.0) -> "Tabulated":
        """Tabulate an analytic EOS (P and its floored sound speed) on the nodes ``rho`` x ``u``."""
        rho, u = jnp.asarray(rho), jnp.asarray(u)
        p, c = eos.pressure_and_sound_speed(rho[:, None], u[None, :])
        return cls(rho=rho, u=u, P=p, c=c, c_min=c_min, source=type(eos).__name__)

    def write(self, path, comment: str = "", digits: int = 17) -> None:
        """Write this table in the documented format (``digits`` significant digits)."""
        write_table(path, self.rho, self.u, self.P, self.c, comment=comment or f"tabulated from {self.source}",
                    digits=digits)

    def in_table(self, rho, u):
        """True where (rho, u) lies inside the table (no clamping)."""
        return (rho >= self.rho[0]) & (rho <= self.rho[-1]) & (u >= self.u[0]) & (u <= self.u[-1])

    def _interpolate(self, tables, rho, u):
        rho, u = jnp.broadcast_arrays(jnp.asarray(rho), jnp.asarray(u))
        i, tr = _cell(self.rho, rho)
        j, tu = _cell(self.u, u)
        out = []
        for t in tables:
            out.append((1 - tr) * (1 - tu) * t[i, j] + tr * (1 - tu) * t[i + 1, j]
                       + (1 - tr) * tu * t[i, j + 1] + tr * tu * t[i + 1, j + 1])
        return out

    def pressure(self, rho, u):
        return self._interpolate((self.P,), rho, u)[0]

    def sound_speed_floor(self):
        return self.c_min

    def pressure_and_sound_speed(self, rho, u):
        p, c = self._interpolate((self.P, self.c), rho, u)
        return p, jnp.maximum(c, self.c_min)


def _cell(nodes, x):
    """Index i of the cell [x_i, x_i+1] holding x and the weight t in [0, 1] (clamped at the edges)."""
    i = jnp.clip(jnp.searchsorted(nodes, x, side="right") - 1, 0, nodes.shape[0] - 2)
    x0, x1 = nodes[i], nodes[i + 1]
    return i, jnp.clip((x - x0) / (x1 - x0), 0.0, 1.0)


def read_table(path):
    """Parse and validate a table file; returns numpy (rho[nr], u[nu], P[nr, nu], c[nr, nu])."""
    path = pathlib.Path(path)
    where = str(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ValueError(f"EOS table {where!r}: cannot read it ({exc.strerror}); a relative path is taken "
                         f"from the current working directory {os.getcwd()!r}") from None
    last_comment = None
    rows, lines = [], []
    for lineno, line in enumerate(text.splitlines(), 1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            if not rows:
                last_comment = (lineno, stripped)
            continue
        if not rows:
            if last_comment is None:
                raise ValueError(f"{where}:{lineno}: missing header: the last comment line before the data "
                                 f"must be {TABLE_HEADER!r}")
            if tuple(last_comment[1][1:].split()) != TABLE_COLUMNS:
                raise ValueError(f"{where}:{last_comment[0]}: wrong header {last_comment[1]!r}: expected "
                                 f"{TABLE_HEADER!r} (the last comment line before the data)")
        tokens = stripped.split()
        if len(tokens) != len(TABLE_COLUMNS):
            raise ValueError(f"{where}:{lineno}: expected {len(TABLE_COLUMNS)} columns "
                             f"({' '.join(TABLE_COLUMNS)}), found {len(tokens)}")
        vals = []
        for k, tok in enumerate(tokens):
            col = f"{where}:{lineno}, column {k + 1} ({TABLE_COLUMNS[k]})"
            try:
                v = float(tok)
            except ValueError:
                raise ValueError(f"{col}: cannot read {tok!r} as a number") from None
            if not math.isfinite(v):
                raise ValueError(f"{col}: non-finite value {tok!r}")
            vals.append(v)
        if vals[0] <= 0.0:
            raise ValueError(f"{where}:{lineno}, column 1 ({TABLE_COLUMNS[0]}): rho = {vals[0]!r} must be > 0")
        if vals[3] < 0.0:
            raise ValueError(f"{where}:{lineno}, column 4 ({TABLE_COLUMNS[3]}): negative sound speed {vals[3]!r}")
        rows.append(vals)
        lines.append(lineno)
    if not rows:
        raise ValueError(f"{where}: no data lines (expected a header {TABLE_HEADER!r} and rows of 4 numbers)")

    rho_nodes, u_nodes, block_start = [], [], []
    pos = 0  # position of the row inside its rho block
    prev_e = None
    for (r, e, _, _), lineno in zip(rows, lines):
        if rho_nodes and r == rho_nodes[-1]:
            pos += 1
        else:
            if rho_nodes:
                if r < rho_nodes[-1]:
                    raise ValueError(f"{where}:{lineno}, column 1 ({TABLE_COLUMNS[0]}): rho = {r!r} after rho = "
                                     f"{rho_nodes[-1]!r}: rho must increase from one block to the next")
                if pos + 1 != len(u_nodes):
                    raise ValueError(f"{where}:{block_start[-1]}: the block rho = {rho_nodes[-1]!r} has {pos + 1} "
                                     f"rows but the first block has {len(u_nodes)}: the grid is not rectilinear")
            rho_nodes.append(r)
            block_start.append(lineno)
            pos = 0
        col = f"{where}:{lineno}, column 2 ({TABLE_COLUMNS[1]})"
        if len(rho_nodes) == 1:
            if u_nodes and e <= u_nodes[-1]:
                raise ValueError(f"{col}: u = {e!r} after u = {u_nodes[-1]!r}: u must increase within a rho block")
            u_nodes.append(e)
            prev_e = e
            continue
        if pos >= len(u_nodes):
            raise ValueError(f"{where}:{lineno}: the block rho = {r!r} (from line {block_start[-1]}) has more rows "
                             f"than the {len(u_nodes)} of the first block: the grid is not rectilinear")
        if abs(e - u_nodes[pos]) > 1e-12 * max(abs(u_nodes[pos]), abs(e)):
            if pos > 0 and e <= prev_e:
                raise ValueError(f"{col}: u = {e!r} after u = {prev_e!r}: u must increase within a rho block")
            raise ValueError(f"{col}: u = {e!r} where the first rho block has u = {u_nodes[pos]!r}: the grid is "
                             f"not rectilinear (every rho must list the same u values)")
        prev_e = e
    if pos + 1 != len(u_nodes):
        raise ValueError(f"{where}:{block_start[-1]}: the last block rho = {rho_nodes[-1]!r} has {pos + 1} rows but "
                         f"the first block has {len(u_nodes)}: the grid is not rectilinear")
    if len(rho_nodes) < 2 or len(u_nodes) < 2:
        raise ValueError(f"{where}: a table needs at least 2 rho and 2 u values, found {len(rho_nodes)} x "
                         f"{len(u_nodes)}")
    data = np.asarray(rows).reshape(len(rho_nodes), len(u_nodes), 4)
    return np.asarray(rho_nodes), data[0, :, 1].copy(), data[:, :, 2].copy(), data[:, :, 3].copy()


def write_table(path, rho, u, P, c, comment: str = "", digits: int = 17) -> None:
    """Write a table in the format of :class:`Tabulated` (``comment``: free text, one or more lines)."""
    rho, u, P, c = (np.asarray(x, dtype=float) for x in (rho, u, P, c))
    out = [f"# {line}".rstrip() for line in comment.splitlines()] + [TABLE_HEADER]
    for i, r in enumerate(rho):
        for j, e in enumerate(u):
            out.append(" ".join(f"{v:.{digits}g}" for v in (r, e, P[i, j], c[i, j])))
    pathlib.Path(path).write_text("\n".join(out) + "\n")


def _require_static(ok, name, value, why):
    """Validate a parameter when it is concrete (skip under tracing)."""
    try:
        ok = bool(ok)
    except (jax.errors.TracerBoolConversionError, jax.errors.ConcretizationTypeError):
        return
    if not ok:
        raise ValueError(f"EOS parameter {name!r} = {value!r} {why}")


EOS_KINDS = {"ideal_gas": IdealGas, "murnaghan": Murnaghan, "tillotson": Tillotson, "mie_gruneisen": MieGruneisen,
             "table": Tabulated}
