"""Smooth observables of an SPH state and the losses built from them.

Every function here is jittable and vmappable; the ones marked *smooth* are
differentiable with respect to positions, velocities and damage, so gradients
reach the material and impact parameters through ``experiment.Experiment``.
Each smooth observable has a discrete counterpart in ``fragments`` /
``analysis``; the relaxation and what carries the gradient are stated per
function.

Fragments are discrete: :func:`fragment_labels` (friends of friends by label
propagation over the neighbour list, as ``fragments.friends_of_friends``)
returns integer labels, a piecewise-constant function of the state with no
derivative.  The smooth SFD therefore differentiates *within* a fixed
partition: through each particle's smooth intact weight (its damage) and
through the smooth bin counts of the fragment sizes.  A change of the
partition itself (two fragments separating) is a jump the gradient does not
see; the tests check gradients at fixed labels and that the labels did not
change across the finite-difference stencil.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxsph.constants import G_SI
from jaxsph.gravity import DirectGravity


def _safe_log(a):
    """ln a with a floor at the dtype's smallest normal number (1e-300 would be 0 in float32)."""
    return jnp.log(jnp.maximum(a, jnp.finfo(jnp.result_type(a)).tiny))


def _safe_div(num, den):
    """num / den, and 0 where den = 0 (an empty clump), finite in both modes and dtypes."""
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def _norm(d):
    s2 = jnp.sum(d * d, axis=-1)
    return jnp.where(s2 > 0, jnp.sqrt(jnp.where(s2 > 0, s2, 1.0)), 0.0)


def fragment_labels(x: Float[Array, "n 3"], h: Float[Array, " n"], active: Bool[Array, " n"],
                    idx: Int[Array, "n k"], *, link: float = 1.0, linkable: Bool[Array, " n"] | None = None
                    ) -> Int[Array, " n"]:
    """Friends-of-friends labels (not differentiable): i, j are friends when
    |x_i - x_j| < link (h_i + h_j) and both are ``linkable`` (e.g. intact);
    a label is the smallest particle index of its component (-1: inactive).

    ``idx`` is a neighbour list whose cutoff covers the link length (the SPH
    list, 2 max(h)(1 + skin) >= h_i + h_j for link <= 1).  Label propagation
    with pointer jumping in a ``while_loop``; converges in O(log diameter)
    sweeps for compact fragments."""
    x, h = jax.lax.stop_gradient(x), jax.lax.stop_gradient(h)
    n = x.shape[0]
    ok = active if linkable is None else active & linkable
    d = _norm(x[:, None, :] - x[idx])
    friend = (d < link * (h[:, None] + h[idx])) & ok[:, None] & ok[idx] & (idx != jnp.arange(n)[:, None])
    big = jnp.int32(n)

    def sweep(lab):
        nb = jnp.where(friend, lab[idx], big)
        lab = jnp.minimum(lab, jnp.min(nb, axis=1))
        return lab[lab]

    def cond(c):
        return c[1]

    def body(c):
        lab, _ = c
        new = sweep(lab)
        return new, jnp.any(new != lab)

    lab0 = jnp.arange(n, dtype=jnp.int32)
    lab, _ = jax.lax.while_loop(cond, body, (sweep(lab0), jnp.array(True)))
    return jnp.where(active, lab, -1)


def intact_weight(damage: Float[Array, " n"], threshold: float = 0.5, width: float = 0.05) -> Float[Array, " n"]:
    """*Smooth* g = sigmoid((D_c - D) / w): 1 for intact, 0 for fractured material (D = d^3)."""
    return jax.nn.sigmoid((threshold - damage) / width)


def fragment_masses(labels: Int[Array, " n"], m: Float[Array, " n"], weight: Float[Array, " n"] | None = None
                    ) -> Float[Array, " n"]:
    """*Smooth in the weights*: M_f = sum_{i in f} m_i g_i, stored at the label's slot (0 elsewhere)."""
    w = m if weight is None else m * weight
    return jax.ops.segment_sum(jnp.where(labels >= 0, w, 0.0), jnp.maximum(labels, 0), num_segments=m.shape[0])


def largest_group(labels: Int[Array, " n"], m: Float[Array, " n"]) -> Bool[Array, " n"]:
    """Members of the most massive component (not differentiable)."""
    mass = fragment_masses(labels, jax.lax.stop_gradient(m))
    return labels == jnp.argmax(mass)


def cumulative_sfd(masses: Float[Array, " F"], rho0: float, diameters: Float[Array, " B"], width: float = 0.1
                   ) -> Float[Array, " B"]:
    """*Smooth* cumulative count N(> D_b) = sum_f sigmoid((ln D_f - ln D_b) / width), D_f the
    diameter of a sphere of mass M_f at density ``rho0`` [kg m^-3]; empty slots (M = 0) count 0.
    ``width`` is in ln D (0.1: a +-10 % blur of each bin edge)."""
    has = masses > 0
    ln_d = (jnp.log(6.0 / jnp.pi / rho0) + jnp.log(jnp.where(has, masses, 1.0))) / 3.0
    s = jax.nn.sigmoid((ln_d[:, None] - jnp.log(diameters)[None, :]) / width)
    return jnp.sum(jnp.where(has[:, None], s, 0.0), axis=0)


class BoundClump(eqx.Module):
    fraction: Float[Array, ""]  # M_bound / M_total
    weight: Float[Array, " n"]  # membership in [0, 1]
    velocity: Float[Array, " 3"]  # centre-of-mass velocity of the clump [m/s]
    position: Float[Array, " 3"]


def bound_clump(x: Float[Array, "n 3"], v: Float[Array, "n 3"], m: Float[Array, " n"], active: Bool[Array, " n"],
                seed: Float[Array, " n"], *, energy_scale, softening: Float[Array, " n"] | None = None,
                G: float = G_SI, iterations: int = 30, temperature: float = 0.1) -> BoundClump:
    """*Smooth* iterated bound mass, the relaxation of Benz & Asphaug (1999) as
    ``fragments.bound_mass`` computes it.

    From the membership w (start: ``seed``, e.g. the largest fragment), the
    clump's velocity V = sum w m v / sum w m and its *own* potential at every
    particle, phi_i = sum_{j != i} w_j m_j phi_ij (a direct sum over the
    weighted members, each a uniform sphere of radius ``softening``_j [m] --
    pass the smoothing length, as ``analysis`` does for the discrete estimate;
    None = point masses; :class:`jaxsph.gravity.direct.DirectGravity`); each
    particle's specific energy e_i = |v_i - V|^2 / 2 + phi_i (a member does not
    bind itself); then w_i = sigmoid(-e_i / (temperature x energy_scale)),
    repeated ``iterations`` times (a fixed count, so reverse mode works).
    Treating the clump as a point mass at its centre instead (the version
    before issue 14) diverges there and binds a fast particle near the centre
    whatever its speed.  Unlike the discrete estimate, whose first frame is the
    seed's mass-weighted *median* velocity, every sweep here uses the weighted
    mean (a median has no useful gradient): a seed holding a few fast particles
    drags V along, so seed with a damage-aware fragment or a settled clump.
    ``energy_scale`` [J/kg] sets what "near zero" means,
    e.g. G M_tot / R_target.  As temperature -> 0 each sweep is the discrete
    test e_i < 0.  Cost: one O(n^2) direct sum per sweep.  Each sweep is
    rematerialised in reverse mode, so only w is stored per sweep, but the
    backward pass of one sweep holds the direct sum's pair temporaries,
    O(n^2) (measured: 25 MiB at n = 1000, 229 MiB at 4000, so ~6 GB at 2e4):
    differentiate it at calibration sizes, not at production resolution."""
    act = active.astype(m.dtype)
    mt = jnp.sum(m * act)
    eps = jnp.zeros_like(m) if softening is None else jnp.broadcast_to(softening, m.shape).astype(m.dtype)
    direct = DirectGravity(G=G, softening=1.0)

    @jax.checkpoint
    def sweep(w, _):
        mw = m * w * act
        V = _safe_div(jnp.sum(mw[:, None] * v, axis=0), jnp.sum(mw))
        _, phi = direct.field(x, mw, eps, active)
        e = 0.5 * jnp.sum((v - V) ** 2, axis=1) + phi
        return jax.nn.sigmoid(-e / (temperature * energy_scale)) * act, None

    w, _ = jax.lax.scan(sweep, seed.astype(m.dtype) * act, None, length=iterations)
    mw = m * w
    M = jnp.sum(mw)
    return BoundClump(fraction=M / mt, weight=w, velocity=_safe_div(jnp.sum(mw[:, None] * v, axis=0), M),
                      position=_safe_div(jnp.sum(mw[:, None] * x, axis=0), M))


def speed_histogram(v: Float[Array, "n 3"], m: Float[Array, " n"], weight: Float[Array, " n"],
                    reference_velocity: Float[Array, " 3"], edges: Float[Array, " E"], width: float = 0.1
                    ) -> Float[Array, " E-1"]:
    """*Smooth* mass fraction of the weighted particles (e.g. 1 - bound weight: the
    ejecta) per speed bin [edges_b, edges_b+1) [m/s], speeds relative to
    ``reference_velocity``; each edge is a sigmoid of width ``width`` in ln s.
    Normalised by the total mass, so the bins sum to the ejected fraction inside
    the edges."""
    s = _norm(v - reference_velocity)
    ln_s = _safe_log(s)
    above = jax.nn.sigmoid((ln_s[:, None] - jnp.log(edges)[None, :]) / width)
    inside = above[:, :-1] - above[:, 1:]
    return jnp.sum((m * weight)[:, None] * inside, axis=0) / jnp.sum(m)


def damage_histogram(damage: Float[Array, " n"], m: Float[Array, " n"], edges: Float[Array, " E"],
                     width: float = 0.02) -> Float[Array, " E-1"]:
    """*Smooth* mass fraction per damage bin (D = d^3 in [0, 1]), edges blurred by ``width``."""
    above = jax.nn.sigmoid((damage[:, None] - edges[None, :]) / width)
    return jnp.sum(m[:, None] * (above[:, :-1] - above[:, 1:]), axis=0) / jnp.sum(m)


class Observation(eqx.Module):
    """Which observables :func:`observe` computes, and their bins (SI).

    ``sfd_diameters`` [m]: the D_b of N(> D_b); ``speed_edges`` [m/s];
    ``damage_edges`` [-].  Widths and thresholds as in the functions above."""

    sfd_diameters: Float[Array, " B"]
    speed_edges: Float[Array, " E"]
    damage_edges: Float[Array, " K"]
    intact_threshold: float = 0.5
    intact_width: float = 0.05
    sfd_width: float = 0.1
    speed_width: float = 0.1
    damage_width: float = 0.02
    bound_temperature: float = 0.1
    bound_iterations: int = eqx.field(static=True, default=30)


def default_observation(target_radius: float, dtype=jnp.float64) -> Observation:
    """Bins for a target of ``target_radius`` [m]: D/D_t from 0.02 to 1 (10 log bins),
    speeds 0.1 m/s .. 10 km/s (10 log bins), damage in 5 bins."""
    d_t = 2.0 * target_radius
    return Observation(sfd_diameters=jnp.asarray(d_t * jnp.logspace(jnp.log10(0.02), 0.0, 10), dtype),
                       speed_edges=jnp.asarray(jnp.logspace(-1.0, 4.0, 11), dtype),
                       damage_edges=jnp.asarray([-0.5, 0.01, 0.25, 0.5, 0.75, 0.99, 1.5], dtype))


def observe(state, idx: Int[Array, "n k"], obs: Observation, *, rho0: float, energy_scale,
            link_h: Float[Array, " n"], G: float = G_SI) -> dict:
    """The observables of a final state (module docstring), given a neighbour list ``idx``
    whose cutoff covers 2 max(``link_h``).

    Fragments link over ``link_h`` [m], the *initial* smoothing length h0 of each particle
    (``Experiment.observe`` passes its initial state's h), as ``fragments.friends_of_friends``
    does in ``analysis``: a length tied to the initial spacing, because the evolved h grows
    to ~10 h0 in expanding debris and links separated fragments into one.  The bound clump
    is softened over the evolved h (as ``analysis``'s discrete estimate).

    ``largest_remnant`` M_bound / M_tot (smooth bound clump seeded by the largest
    geometric fragment, in its own potential), the gravity-regime M_LR of Benz & Asphaug (1999);
    ``largest_intact`` M_intact / M_tot, the most massive intact fragment (the
    strength-regime M_LR, where nothing is bound: the largest entry of the SFD
    masses below, smooth through its members' intact weights); ``sfd`` N(> D_b) of intact fragments (labels linking
    particles with D below ``intact_threshold``, masses weighted by the smooth
    intact weight); ``speeds`` the ejecta (1 - bound weight) mass fraction per
    speed bin relative to the clump; ``damage`` the mass fraction per damage bin;
    ``mean_damage`` the mass-weighted mean D; ``fragments`` the number of labels
    holding mass (not differentiable, for reports)."""
    D = jnp.zeros_like(state.m) if state.D is None else state.D
    act = state.active
    m = jnp.where(act, state.m, 0.0)
    geometric = fragment_labels(state.x, link_h, act, idx)
    intact = D < obs.intact_threshold
    labels = fragment_labels(state.x, link_h, act, idx, linkable=intact)
    # fractured particles are dust, not fragments: only intact particles form SFD entries
    labels = jnp.where(intact, labels, -1)
    masses = fragment_masses(labels, m, intact_weight(D, obs.intact_threshold, obs.intact_width))
    mt = jnp.sum(m)
    clump = bound_clump(state.x, state.v, m, act, largest_group(geometric, m), energy_scale=energy_scale,
                        softening=state.h, G=G, iterations=obs.bound_iterations, temperature=obs.bound_temperature)
    return {"largest_remnant": clump.fraction,
            "largest_intact": jnp.max(masses) / mt,
            "sfd": cumulative_sfd(masses, rho0, obs.sfd_diameters, obs.sfd_width),
            "speeds": speed_histogram(state.v, m, 1.0 - clump.weight, clump.velocity, obs.speed_edges,
                                      obs.speed_width),
            "damage": damage_histogram(D, m, obs.damage_edges, obs.damage_width),
            "mean_damage": jnp.sum(m * D) / mt,
            "fragments": jnp.sum(masses > 0)}


TERMS = ("largest_remnant", "largest_intact", "sfd", "speeds", "damage")


HISTOGRAM_FLOOR = 1e-4  # mass fraction below which a histogram bin's misfit saturates


def loss_terms(pred: dict, ref: dict) -> dict:
    """Dimensionless squared misfits per observable:
    largest_remnant and largest_intact (f - f_ref)^2; sfd mean_b (ln(1 + N) - ln(1 + N_ref))^2;
    speeds and damage mean_b (ln(h + f) - ln(h_ref + f))^2 with f =
    ``HISTOGRAM_FLOOR``: histograms span decades, so each bin's misfit is
    relative, and bins holding less than ~1e-4 of the mass do not dominate."""
    out = {}
    for k in ("largest_remnant", "largest_intact"):
        if k in ref:
            out[k] = (pred[k] - ref[k]) ** 2
    if "sfd" in ref:
        out["sfd"] = jnp.mean((jnp.log1p(pred["sfd"]) - jnp.log1p(ref["sfd"])) ** 2)
    for k in ("speeds", "damage"):
        if k in ref:
            out[k] = jnp.mean((jnp.log(pred[k] + HISTOGRAM_FLOOR) - jnp.log(ref[k] + HISTOGRAM_FLOOR)) ** 2)
    return out


__all__ = ["Observation", "default_observation", "observe", "loss_terms", "TERMS","fragment_labels", "intact_weight", "fragment_masses", "largest_group", "cumulative_sfd",
           "BoundClump", "bound_clump", "speed_histogram", "damage_histogram"]
