"""The particle state: a pytree of structure-of-arrays fields, in SI units.

Static shapes: a run has a fixed particle capacity ``n``; padding particles
have ``active = False``, carry no mass in any sum and get zero derivatives.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int


class Fields(eqx.Module):
    """The evolved fields, or their time derivatives (same structure).

    x [m], v [m/s], rho [kg/m^3], u [J/kg], h [m] (textbook smoothing length,
    kernel support 2h).  ``S`` (deviatoric stress, Pa) and ``damage``
    (D^(1/3)) are reserved for the solid model and ``None`` for fluids.
    """

    x: Float[Array, "n 3"]
    v: Float[Array, "n 3"]
    rho: Float[Array, " n"]
    u: Float[Array, " n"]
    h: Float[Array, " n"]
    S: Optional[Float[Array, "n 3 3"]] = None
    damage: Optional[Float[Array, " n"]] = None

    def axpy(self, a, other: "Fields") -> "Fields":
        """self + a * other, field by field."""
        return jax.tree_util.tree_map(lambda s, o: s + a * o, self, other)


class ParticleState(eqx.Module):
    """Particles of all bodies in one run.

    Fields: ``x``, ``v`` (n, 3) in m and m/s; ``m`` (n,) kg; ``rho`` (n,)
    kg m^-3; ``u`` (n,) specific internal energy J kg^-1; ``h`` (n,)
    smoothing length m; ``material`` (n,) int index into the run's
    ``MaterialSet``; ``active`` (n,) bool, False for padding.

    Solids add ``S`` (n, 3, 3) deviatoric stress, Pa; ``damage`` (n,)
    d = D^(1/3) (miluphcuda's DIM_root_of_damage_tensile); and the Weibull
    flaws of ``fracture.assign_flaws``: ``flaw_log_rank`` (n, F) holds
    ln(j / V) [ln m^-3] of each particle's flaws j (sorted, +inf padding), so
    that the activation strain (j / (k V))^(1/m) stays a differentiable
    function of the Weibull k and m; ``n_flaws`` (n,) the count;
    ``n_active`` (n,) the largest number of flaws active so far.
    """

    x: Float[Array, "n 3"]
    v: Float[Array, "n 3"]
    m: Float[Array, " n"]
    rho: Float[Array, " n"]
    u: Float[Array, " n"]
    h: Float[Array, " n"]
    material: Int[Array, " n"]
    active: Bool[Array, " n"]
    S: Optional[Float[Array, "n 3 3"]] = None
    damage: Optional[Float[Array, " n"]] = None
    flaw_log_rank: Optional[Float[Array, "n F"]] = None
    n_flaws: Optional[Int[Array, " n"]] = None
    n_active: Optional[Float[Array, " n"]] = None

    @property
    def n(self) -> int:
        return self.x.shape[0]

    @property
    def D(self) -> Optional[Float[Array, " n"]]:
        """The scalar tensile damage D in [0, 1] (``damage`` holds its cube root d = D^(1/3), the evolved
        variable of Benz & Asphaug 1994); None without fracture."""
        return None if self.damage is None else self.damage**3

    def evolved(self) -> Fields:
        return Fields(self.x, self.v, self.rho, self.u, self.h, self.S, self.damage)

    def with_evolved(self, f: Fields) -> "ParticleState":
        return dataclasses.replace(self, x=f.x, v=f.v, rho=f.rho, u=f.u, h=f.h, S=f.S, damage=f.damage)


def make_state(x, v, m, rho, u, h, material=None, active=None, dtype=None) -> ParticleState:
    """Build and validate a state from array-likes (eager; errors name the field)."""
    x = np.asarray(x)
    n = x.shape[0] if x.ndim == 2 else -1
    dtype = jnp.zeros((), dtype or float).dtype  # float64 only where jax_enable_x64 is on

    def vec(name, a):
        a = np.asarray(a, dtype=np.float64)
        if a.shape != (n, 3):
            raise ValueError(f"state field {name!r}: expected shape ({n}, 3), got {a.shape}")
        return a

    def sca(name, a):
        a = np.broadcast_to(np.asarray(a, dtype=np.float64), (n,)) if np.ndim(a) == 0 else np.asarray(a, np.float64)
        if a.shape != (n,):
            raise ValueError(f"state field {name!r}: expected shape ({n},), got {a.shape}")
        return a

    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"state field 'x': expected shape (n, 3), got {x.shape}")
    arrs = dict(x=vec("x", x), v=vec("v", v), m=sca("m", m), rho=sca("rho", rho), u=sca("u", u), h=sca("h", h))
    material = np.zeros(n, np.int32) if material is None else np.asarray(material)
    if material.shape != (n,):
        raise ValueError(f"state field 'material': expected shape ({n},), got {material.shape}")
    active = np.ones(n, bool) if active is None else np.asarray(active, bool)
    if active.shape != (n,):
        raise ValueError(f"state field 'active': expected shape ({n},), got {active.shape}")
    state = ParticleState(**{k: jnp.asarray(a, dtype) for k, a in arrs.items()},
                          material=jnp.asarray(material, jnp.int32), active=jnp.asarray(active))
    validate(state)
    return state


def validate(state: ParticleState, n_materials: int | None = None) -> None:
    """Eager checks before any compile: finite values, positive m, rho, h."""
    act = np.asarray(state.active)
    for name in ("x", "v", "m", "rho", "u", "h"):
        a = np.asarray(getattr(state, name))
        bad = ~np.isfinite(a)
        if a.ndim == 2:
            bad = bad.any(axis=1)
        bad &= act
        if bad.any():
            i = int(np.nonzero(bad)[0][0])
            raise ValueError(f"state field {name!r} is not finite at particle {i} ({int(bad.sum())} particles)")
    for name in ("m", "rho", "h"):
        a = np.asarray(getattr(state, name))
        bad = (a <= 0) & act
        if bad.any():
            i = int(np.nonzero(bad)[0][0])
            raise ValueError(f"state field {name!r} must be > 0: particle {i} has {a[i]!r} "
                             f"({int(bad.sum())} particles)")
    if n_materials is not None:
        mat = np.asarray(state.material)
        bad = ((mat < 0) | (mat >= n_materials)) & act
        if bad.any():
            i = int(np.nonzero(bad)[0][0])
            raise ValueError(f"state field 'material': particle {i} has id {mat[i]} but the run has "
                             f"{n_materials} materials")
