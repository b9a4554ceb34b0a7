"""Self-gravitating bodies that start in hydrostatic equilibrium, and a damped
stabilisation stage (SI units).

Why.  A body of R >~ 10 km carries an overburden pressure comparable to the
tensile strengths that decide its fragmentation (Durda et al. 2007's SPH3D runs
start from "overburden stress").  Started at rho = rho0 and P = 0 with gravity
on, a target falls inward, rings, and sends the rebound through itself as
tension before any projectile arrives.

The profile.  For a homogeneous sphere of density rho0, dP/dr = -G M(r) rho0 / r^2
with P(R) = 0 gives

    P(r) = (2 pi / 3) G rho0^2 (R^2 - r^2),

1.02e7 Pa at the centre of a 100 km-radius basalt body (R = 100 km, rho0 = 2700).
Under a bulk modulus of 2.67e10 Pa that compresses the centre by 0.04 %, so the
uniform-density profile is the self-consistent one to O(P_c / K).
:func:`hydrostatic_density` keeps the lattice positions and masses and gives each
particle the density at which its EOS, at its specific energy u, yields P(r)
(Newton's method on P(rho, u) - P(r), checked to converge); the deviatoric
stress stays zero, so the initial stress is lithostatic (isotropic).  The
profile survives only with ``density = "continuity"`` (the default): a summed
density (masses kept at rho0 V / N) would overwrite it at the first step.  In
float32 the convergence check can only resolve P to ~1e-4 K (~3 MPa for
basalt): prepare a hydrostatic body in float64.

The discrete body is not exactly in equilibrium: the SPH estimate of grad P is
first-order near the free surface, where the kernel is truncated.  A
stabilisation stage (:func:`stabilise`, OpenSPH's approach) runs the body alone
with a velocity damping dv/dt = ... - delta v (``Hydro.damping``), then resets
damage and the flaw history, so the impact meets a settled, undamaged target;
its cost and residual speeds are returned.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxsph.constants import G_SI
from jaxsph.state import ParticleState


class EquilibriumError(ValueError):
    """The EOS cannot carry the overburden pressure (no density found)."""


def overburden_pressure(r: Float[Array, " n"], radius: float, rho0: float, G: float = G_SI) -> Float[Array, " n"]:
    """P(r) = (2 pi/3) G rho0^2 (R^2 - r^2) [Pa] inside a homogeneous sphere of radius R [m], 0 outside."""
    r = jnp.asarray(r)
    return jnp.where(r < radius, 2.0 * math.pi / 3.0 * G * rho0**2 * (radius**2 - r**2), 0.0)


def density_at_pressure(eos, p: Float[Array, " n"], u: Float[Array, " n"], rho0: float,
                        iterations: int = 40, rtol: float | None = None) -> Float[Array, " n"]:
    """The density [kg/m^3] at which ``eos`` gives pressure ``p`` [Pa] at specific energy ``u`` [J/kg].

    Newton's method from rho0 with dP/drho at constant u by forward-mode
    autodiff; raises :class:`EquilibriumError` where it has not converged to
    |P(rho) - p| <= rtol (|p| + rho dP/drho), i.e. to a relative density error
    of about rtol (default 1000 x the machine epsilon of ``p``'s dtype: a stiff
    EOS cannot resolve P much finer than K eps).  Eager, before any run."""
    p = jnp.asarray(p)
    u = jnp.broadcast_to(jnp.asarray(u, p.dtype), p.shape)

    def pressure(rho):
        return eos.pressure_and_sound_speed(rho, u)[0]

    def newton(rho, _):
        f, df = jax.jvp(pressure, (rho,), (jnp.ones_like(rho),))
        ok = df > 0
        step = jnp.where(ok, (f - p) / jnp.where(ok, df, 1.0), 0.0)
        # at most 10 % per iteration: Newton from rho0 must not jump into another EOS branch
        step = jnp.clip(step, -0.1 * rho, 0.1 * rho)
        return rho - step, None

    rho, _ = jax.lax.scan(newton, jnp.full_like(p, rho0), None, length=iterations)
    f, df = jax.jvp(pressure, (rho,), (jnp.ones_like(rho),))
    residual = jnp.abs(f - p)
    if rtol is None:
        rtol = 1e3 * float(jnp.finfo(p.dtype).eps)
    bad = ~(residual <= rtol * (jnp.abs(p) + rho * jnp.abs(df)))
    if bool(jnp.any(bad)):
        i = int(jnp.argmax(bad))
        raise EquilibriumError(f"no density gives P = {float(p[i]):.4g} Pa at u = {float(u[i]):.4g} J/kg with this "
                               f"EOS (residual {float(residual[i]):.3g} Pa after {iterations} Newton steps)")
    return rho


def hydrostatic_density(x: np.ndarray, u: np.ndarray, centre, radius: float, eos, rho0: float,
                        G: float = G_SI) -> np.ndarray:
    """Densities [kg/m^3] of the particles at ``x`` [m] of a homogeneous sphere (centre, radius)
    in hydrostatic equilibrium under its own gravity (module docstring)."""
    r = np.linalg.norm(np.asarray(x) - np.asarray(centre), axis=1)
    p = overburden_pressure(jnp.asarray(r), radius, rho0, G)
    return np.asarray(density_at_pressure(eos, p, jnp.asarray(u, p.dtype), rho0))


@dataclasses.dataclass(frozen=True)
class Stabilised:
    """What :func:`stabilise` returns: the settled state and the cost of settling it."""

    state: ParticleState
    steps: int
    wall: float  # s
    rms_speed: float  # m/s, mass-weighted, at the end (before the velocities are zeroed)
    max_speed: float  # m/s
    free_fall_speed: float  # m/s, sqrt(G M / R): the scale of the motion an unsettled body makes


def stabilise(model, stepper, state: ParticleState, duration: float, damping: float, *, radius: float,
              skin: float = 0.2, progress: bool = False, zero_velocities: bool = True) -> Stabilised:
    """Run ``state`` (one body, at rest) for ``duration`` [s] with velocity damping ``damping``
    [1/s], then reset damage and the flaw history to their initial values.

    With ``zero_velocities`` the residual motion is removed at the end (the
    residual speeds are still reported), so the impact starts from rest.  The
    specific energy the damping took out of the flow is not restored: it is
    the work of the fictitious drag, of order the residual kinetic energy.
    """
    from jaxsph.sph.simulate import simulate  # the run loop sits above the initial conditions

    if not (duration > 0 and math.isfinite(duration)):
        raise ValueError(f"stabilisation duration = {duration!r}: must be a positive number of seconds")
    if not (damping > 0 and math.isfinite(damping)):
        raise ValueError(f"stabilisation damping = {damping!r}: must be a positive rate (1/s)")
    damped = dataclasses.replace(model, damping=float(damping))
    t0 = time.perf_counter()
    out, info = simulate(damped, stepper, state, duration, progress=progress, skin=skin)
    m = np.asarray(out.m)[np.asarray(out.active)]
    v = np.linalg.norm(np.asarray(out.v)[np.asarray(out.active)], axis=1)
    rms = float(np.sqrt(np.sum(m * v**2) / np.sum(m)))
    settled = dataclasses.replace(out, damage=state.damage, n_active=state.n_active)
    if zero_velocities:
        settled = dataclasses.replace(settled, v=jnp.zeros_like(out.v))
    G = G_SI if model.gravity is None else model.gravity.G
    return Stabilised(state=settled, steps=info["steps"], wall=time.perf_counter() - t0, rms_speed=rms,
                      max_speed=float(v.max()), free_fall_speed=math.sqrt(G * float(m.sum()) / radius))

