"""Grady-Kipp fracture with Weibull flaws, as Benz & Asphaug (1994, 1995).

Flaws (pre-processing, ``weibull_flaws``).  A brittle body of volume V has
n(eps) = k eps^m flaws per m^3 that activate at a strain below eps.  As
Benz & Asphaug, N_f = floor(N ln N) flaws are dealt out, flaw j = 1..N_f to
a random particle (probability proportional to its volume; equal volumes
give BA's uniform pick), with activation strain

    eps_j = (j / (k V))^(1/m)                                   (k in m^-3, SI)

A particle that already holds ``max_flaws`` refuses further flaws, which are
dealt again (miluphcuda's weibullit ``-M``); particles left without a flaw
then get one each, j = N_f + 1, ... .  Each particle keeps its own sorted
set.  The state stores ln(j / V) rather than eps_j, so the thresholds are
recomputed from (k, m) inside the model and gradients with respect to the
Weibull parameters exist.

Local strain (miluphcuda's src/internal_forces.cu): eps_i = sigma_max / ((1 - D) E), sigma_max
the largest principal value of the damage-reduced stress, E = 9 K mu /
(3 K + mu) of the intact material.

Crack growth (miluphcuda's src/damage.cu), the evolved variable being d = D^(1/3):

    "flaws" (default, BA95 / miluphcuda)   dd/dt = n_act^p c_g / R_s
    "continuum" (the seed's Grady-Kipp)   dd/dt = [(c_g/R_s)^3 + ((m+3)/3 alpha^(1/3) eps^(m/3))^3]^(1/3)
                                           alpha = 8 pi c_g^3 k / ((m+1)(m+2)(m+3))

with c_g = 0.4 sqrt((K + 4/3 (1 - D) mu) / rho), R_s = 2h (the kernel
support), p = 1 (BA, miluphcuda; OpenSPH uses p = 1/3), n_act the number of
the particle's flaws with eps_j < eps_i.  The continuum rate acts only once
the particle's weakest flaw is active.  After every step d is limited to
d^3 = D <= n_max / n_flaws (n_max the largest count so far, so D never
decreases) and to [0, 1].

Integration over a step (``integration``).  The predictor-corrector's trapezoid averages
the rate at the step's two ends.  n_act is a step function of the strain, and with Weibull
m ~ 9 the flaws of one particle activate in bunches (ranks 1..10 span 29 % in strain), so the
trapezoid errs by up to half a step's growth per flaw that activates inside the step.
``integration = "activation"`` instead takes the strain linear over the step, from eps_0 to
eps_1 (the activation strains the two rate evaluations saw), and integrates the count exactly:
flaw j is active during the fraction

    f_j = clip((max(eps_0, eps_1) - eps_j) / |eps_1 - eps_0|, 0, 1)

of the step, the active set is always a prefix of the sorted flaws, and

    <n_act^p> = sum_k (k^p - (k - 1)^p) f_k                      (``mean_flaw_count``)

so that  d_1 = d_0 + dt <n_act^p> (c_g/R_s)_mean.  The flaw count then enters d continuously
(piecewise linearly) in the strain.  Only for the "flaws" rate and the discrete count.

Smooth relaxation (``width``): the step functions [eps_j < eps] are replaced by
sigmoid((ln eps - ln eps_j) / width), i.e. a relative strain window of about
+-width around each threshold.  Gradients with respect to k, m, mu, Y then
exist; as width -> 0 the count returns to the discrete one (tests check both).
Without it, d n_act / d(anything) = 0 almost everywhere.

How damage enters the stress (7.5, the seed's form): ``reduce_stress``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from jaxsph.solids import tensor


def default_flaw_count(n_particles: int) -> int:
    return max(1, int(math.floor(n_particles * math.log(max(n_particles, 1)))))


def weibull_flaws(key: jax.Array, volume, *, max_flaws: int = 40, n_flaws: int | None = None):
    """Deal Weibull flaws over the particles of one brittle body.

    ``volume`` (N,) particle volumes m/rho [m^3].  Returns ``(log_rank, count)``:
    ``log_rank`` (N, max_flaws) = ln(j / V) sorted per particle, +inf padding;
    ``count`` (N,) flaws per particle.  Eager (pre-processing, not traced);
    randomness only from ``key``.
    """
    vol = np.asarray(volume, np.float64)
    n = vol.shape[0]
    if vol.ndim != 1 or n == 0:
        raise ValueError(f"weibull_flaws: volume must be a non-empty 1-D array, got shape {vol.shape}")
    if not np.all(np.isfinite(vol)) or np.any(vol <= 0):
        raise ValueError("weibull_flaws: particle volumes must be finite and > 0")
    if int(max_flaws) < 1:
        raise ValueError(f"max_flaws = {max_flaws}: must be >= 1")
    n_total = default_flaw_count(n) if n_flaws is None else int(n_flaws)
    if n_total < 1:
        raise ValueError(f"n_flaws = {n_flaws}: must be >= 1")
    if n_total > max_flaws * n:
        raise ValueError(f"max_flaws = {max_flaws} is too small for n_flaws = {n_total} over {n} particles: "
                         f"the cap allows at most {max_flaws * n}; use max_flaws >= {-(-n_total // n)} "
                         f"(with headroom for the random deal, about {int(1.5 * n_total / n) + 8})")
    V = float(vol.sum())
    prob = vol / V
    counts = np.zeros(n, np.int64)
    owner = np.full(n_total, -1, np.int64)
    pending = np.arange(n_total)
    for _ in range(200):
        if pending.size == 0:
            break
        key, sub = jax.random.split(key)
        pick = np.asarray(jax.random.choice(sub, n, (pending.size,), p=jnp.asarray(prob)))
        # accept, per particle, as many of its new flaws (lowest j first) as its room allows
        order = np.lexsort((pending, pick))
        p_sorted, j_sorted = pick[order], pending[order]
        first = np.searchsorted(p_sorted, p_sorted, side="left")
        rank = np.arange(p_sorted.size) - first
        ok = rank < (max_flaws - counts[p_sorted])
        owner[j_sorted[ok]] = p_sorted[ok]
        np.add.at(counts, p_sorted[ok], 1)
        pending = np.sort(j_sorted[~ok])
    if pending.size:
        raise ValueError(f"weibull_flaws: could not place {pending.size} flaws under max_flaws = {max_flaws}; "
                         f"raise max_flaws")
    empty = np.nonzero(counts == 0)[0]
    key, sub = jax.random.split(key)
    empty = empty[np.asarray(jax.random.permutation(sub, empty.size))] if empty.size else empty
    extra_j = n_total + np.arange(empty.size)
    js = np.concatenate([np.arange(n_total), extra_j])  # 0-based index, flaw number j = index + 1
    owners = np.concatenate([owner, empty])
    counts[empty] = 1
    order = np.lexsort((js, owners))
    js, owners = js[order], owners[order]
    first = np.searchsorted(owners, owners, side="left")
    slot = np.arange(owners.size) - first
    log_rank = np.full((n, max_flaws), np.inf)
    log_rank[owners, slot] = np.log((js + 1.0) / V)
    return log_rank, counts.astype(np.int32)


def assign_flaws(state, key: jax.Array, materials, *, max_flaws: int = 40, body=None, n_flaws=None):
    """Return ``state`` with Weibull flaws for every particle of a material with a
    ``fracture`` entry; each body (``body`` ids, default: one body per material)
    gets its own N ln N flaws over its own volume.  Particles of other materials
    get none (they never damage)."""
    mat = np.asarray(state.material)
    act = np.asarray(state.active)
    vol = np.asarray(state.m / state.rho, np.float64)
    body = mat if body is None else np.asarray(body)
    log_rank = np.full((state.n, max_flaws), np.inf)
    counts = np.zeros(state.n, np.int32)
    for b in np.unique(body[act]):
        sel = np.nonzero((body == b) & act)[0]
        mids = np.unique(mat[sel])
        brittle = [bool(materials.materials[int(i)].fracture) for i in mids]
        if not any(brittle):
            continue
        if not all(brittle):
            raise ValueError(f"body {b} mixes brittle and non-brittle materials {mids.tolist()}")
        key, sub = jax.random.split(key)
        lr, c = weibull_flaws(sub, vol[sel], max_flaws=max_flaws, n_flaws=n_flaws)
        log_rank[sel], counts[sel] = lr, c
    dtype = state.x.dtype
    return dataclasses.replace(state, flaw_log_rank=jnp.asarray(log_rank, dtype), n_flaws=jnp.asarray(counts),
                               n_active=jnp.zeros(state.n, dtype),
                               damage=jnp.zeros(state.n, dtype) if state.damage is None else state.damage)


def activation_thresholds(log_rank: Float[Array, "n F"], k, m) -> Float[Array, "n F"]:
    """eps_j = (j / (k V))^(1/m) from the stored ln(j/V); +inf for padding slots."""
    k = jnp.asarray(k)[..., None] if jnp.ndim(k) else k
    m = jnp.asarray(m)[..., None] if jnp.ndim(m) else m
    return jnp.exp((log_rank - jnp.log(k)) / m)


def active_flaws(strain: Float[Array, " n"], log_rank: Float[Array, "n F"], count: Int[Array, " n"], k, m,
                 width: float | None = None) -> Float[Array, " n"]:
    """Number of the particle's flaws active at ``strain``: sum_j [eps_j < eps]
    (``width`` None) or its sigmoid relaxation (see the module docstring)."""
    pos = strain > 0
    log_eps = jnp.log(jnp.where(pos, strain, 1.0))
    # ln(k eps^m) - ln(j/V) = m (ln eps - ln eps_j)
    z = (jnp.log(k) + m * log_eps)[..., None] - log_rank
    slot = jnp.arange(log_rank.shape[-1]) < count[..., None]
    if width is None:
        n = jnp.sum(slot & (z > 0), axis=-1).astype(strain.dtype)
    else:
        mw = (m * width)[..., None] if jnp.ndim(m) else m * width
        # padding (z = -inf) replaced before dividing: d(-inf / mw)/d mw would be inf * 0 = NaN
        s = jax.nn.sigmoid(jnp.where(slot, z, 0.0) / mw)
        n = jnp.sum(jnp.where(slot, s, 0.0), axis=-1)
    return jnp.where(pos, n, 0.0)


def mean_flaw_count(strain0: Float[Array, " n"], strain1: Float[Array, " n"], log_rank: Float[Array, "n F"],
                    count: Int[Array, " n"], k, m, exponent=1.0) -> Float[Array, " n"]:
    """The time average of n_act^p over a step in which the strain goes linearly from ``strain0``
    to ``strain1`` (module docstring, "Integration over a step"); equal to ``active_flaws`` ** p
    when the two are equal.  The flaws of a particle must be sorted (``weibull_flaws`` deals
    them so), padding slots (+inf) never activate."""
    slot = jnp.arange(log_rank.shape[-1]) < count[..., None]
    # padding (+inf) replaced before the exponential: its cotangent, 0 x inf, would be NaN
    eps_j = activation_thresholds(jnp.where(slot, log_rank, 0.0), k, m)
    hi = jnp.maximum(strain0, strain1)[..., None]
    span = jnp.abs(strain1 - strain0)[..., None]
    tiny = jnp.finfo(eps_j.dtype).tiny
    # span = 0: huge or <= 0 before the clip, i.e. the flaw is active at that strain or not (strictly)
    frac = jnp.where(slot, jnp.clip((hi - eps_j) / jnp.maximum(span, tiny), 0.0, 1.0), 0.0)
    kk = jnp.arange(1, log_rank.shape[-1] + 1, dtype=eps_j.dtype)
    weight = kk**exponent - (kk - 1.0) ** exponent
    return jnp.sum(weight * frac, axis=-1)


def reduce_stress(p, S, D, on_deviator=True):
    """Damage-reduced stress sigma = -p~ I + S~ (Benz & Asphaug 1994; the seed):
    p~ = p for p >= 0, (1 - D) p in tension; S~ = (1 - D) S (``on_deviator``,
    Benz & Asphaug, the seed) or S (OpenSPH, miluphcuda default).
    ``on_deviator`` is a bool or a per-particle mask."""
    pt = jnp.where(p >= 0, p, (1.0 - D) * p)
    if isinstance(on_deviator, bool):
        St = (1.0 - D)[..., None, None] * S if on_deviator else S
    else:
        St = jnp.where(on_deviator[..., None, None], (1.0 - D)[..., None, None] * S, S)
    return St - pt[..., None, None] * jnp.eye(3, dtype=S.dtype)


def local_strain(sigma, D, E):
    """eps = sigma_max / ((1 - D) E) with the largest principal stress of ``sigma``."""
    smax = tensor.largest_eigenvalue(sigma)
    return smax / (jnp.maximum(1.0 - D, 1e-6) * E)


class GradyKipp(eqx.Module):
    """Crack-growth rule and its options (module docstring).  ``width``: None for
    the discrete flaw count, or the relative strain width of the smooth one.
    ``integration``: how a predictor-corrector step integrates d, "trapezoid" (the
    two ends' rates) or "activation" (the flaw count followed through the step)."""

    rate: Literal["flaws", "continuum"] = eqx.field(static=True, default="flaws")
    growth_factor: float = 0.4
    count_exponent: float = 1.0
    width: float | None = eqx.field(static=True, default=None)
    integration: Literal["trapezoid", "activation"] = eqx.field(static=True, default="trapezoid")

    def __check_init__(self):
        if self.rate not in ("flaws", "continuum"):
            raise ValueError(f"fracture.rate = {self.rate!r}: choose 'flaws' or 'continuum'")
        if self.integration not in ("trapezoid", "activation"):
            raise ValueError(f"fracture.integration = {self.integration!r}: choose 'trapezoid' or 'activation'")
        if self.integration == "activation" and (self.rate != "flaws" or self.width is not None):
            raise ValueError(f"fracture.integration = 'activation' integrates the discrete flaw count of the "
                             f"'flaws' rate; got rate = {self.rate!r}, width = {self.width!r}")
        if self.width is not None and not self.width > 0:
            raise ValueError(f"fracture.width = {self.width!r}: must be > 0 (or None for the discrete count)")
        gf = self.growth_factor
        if isinstance(gf, (int, float)) and not gf > 0:
            raise ValueError(f"fracture.growth_factor = {gf!r}: must be > 0")

    def crack_speed(self, K, mu, rho, D):
        return self.growth_factor * jnp.sqrt((K + 4.0 / 3.0 * (1.0 - D) * mu) / rho)

    def crack_rate(self, c_g, h):
        """c_g / R_s [1/s], R_s = 2h the kernel support: dd/dt of one active flaw."""
        return c_g / (2.0 * h)

    def damage_rate(self, n_act, strain, d, c_g, h, k, m):
        """dd/dt (d = D^(1/3)); zero with no active flaw.  It is not zeroed at
        d = 1 (the limiter clamps d instead): a rate that drops to zero at the
        clamp makes a predictor-corrector subtract half a step's growth and
        never reach D = 1 (OpenSPH keeps a large rate there for the same reason)."""
        rs = 2.0 * h
        if self.rate == "flaws":
            n = jnp.maximum(n_act, 0.0)
            rate = jnp.where(n > 0, jnp.where(n > 0, n, 1.0) ** self.count_exponent, 0.0) * c_g / rs
        else:
            alpha = 8.0 * jnp.pi * c_g**3 * k / ((m + 1.0) * (m + 2.0) * (m + 3.0))
            eps = jnp.maximum(strain, 0.0)
            b = (m + 3.0) / 3.0 * alpha ** (1.0 / 3.0) * jnp.where(eps > 0, eps, 1.0) ** (m / 3.0)
            b = jnp.where(eps > 0, b, 0.0)
            rate = ((c_g / rs) ** 3 + b**3) ** (1.0 / 3.0) * jnp.minimum(n_act, 1.0)
        return rate

    def limit(self, d, n_max, n_flaws):
        """d <= (n_max / n_flaws)^(1/3) ("flaws" rate) and d in [0, 1]."""
        if self.rate == "flaws":
            frac = jnp.where(n_flaws > 0, n_max / jnp.maximum(n_flaws, 1), 0.0)
            cap = jnp.where(frac > 0, jnp.where(frac > 0, frac, 1.0) ** (1.0 / 3.0), 0.0)
            d = jnp.minimum(d, cap)
        return jnp.clip(d, 0.0, 1.0)
