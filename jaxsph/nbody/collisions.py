"""Collisions of hard spheres during a drift: contact times, perfect merging and
inelastic bounces (pkdgrav, Richardson et al. 2000, 2009; OpenSPH's rules).

Within a drift of length dt every body moves in a straight line.  For a
candidate pair (from :func:`jaxsph.gravity.tree.contact_candidates`) with relative
position d, relative velocity u and contact distance s = r_i + r_j the
contact time is the first root of |d + u t| = s with d.u < 0.

Outcomes (``CollisionRules``):

* ``mode = "merge"`` -- perfect merging, the seed's and pkdgrav's: every
  contact merges.
* ``mode = "merge_or_bounce"`` -- merge when |u| < merge_speed v_esc with the
  mutual escape speed v_esc = sqrt(2 G (m_i + m_j)/(r_i + r_j)) and the merger
  spins below breakup, |w|^2 <= G M / R^3; otherwise bounce with normal and
  tangential restitution (OpenSPH's defaults merge_speed = 0.5, eps_n = 0.5,
  eps_t = 1).
* Spheres that already overlap (the handoff's equal-volume spheres overlap by
  ~10 %) merge if that same speed and spin test passes, and otherwise pass
  through each other (OpenSPH's ``pass_or_merge``).

A merger keeps the summed mass, volume (R^3 = r_i^3 + r_j^3), momentum and
angular momentum (orbital about the new centre plus both spins, put into the
merged body's spin w = L / (2/5 M R^2)); it takes the heavier body's slot and
the other slot dies.  A bounce applies the impulse of Richardson (1994) at
the contact point: the normal relative speed becomes -eps_n times itself, the
tangential surface speed eps_t times itself (2/7 of the tangential impulse
goes into spin), conserving momentum and angular momentum.

Simultaneous collisions with static shapes: each pass resolves every pair
whose members are each other's earliest event -- a matching, so no body takes
part in two events -- at its own contact time, then re-predicts the rest from
the new trajectories (each body carries the time it was last changed and
events before it are ignored).  ``passes`` bounds the passes per step; events
still pending are counted (``pending``) and found again in the next step.
Candidates are searched once per step with the pre-collision velocities: a
body deflected by a bounce may miss a third body within that step.

Two collision populations: the active bodies, and the bodies set aside as
escaping (``Spheres.aside``, see :mod:`jaxsph.nbody.reaccumulation`).  A pair
collides only when both are alive and in the same population: escapers keep
merging and bouncing among themselves (fragments of one ejecta stream still
meet), but they no longer touch the bound bodies, and their energy stays out of
the active bodies' ledger (``dissipated_aside`` instead of ``dissipated``; they
take no part in gravity, so a merger of two escapers absorbs no potential
energy).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxsph.constants import G_SI
from jaxsph.nbody.spheres import INERTIA, Spheres

MODES = ("merge", "merge_or_bounce")


class CollisionRules(eqx.Module):
    mode: str = eqx.field(static=True, default="merge")
    merge_speed: float = 0.5          # fraction of the mutual escape speed
    restitution_normal: float = 0.5   # eps_n in [0, 1]
    restitution_tangential: float = 1.0  # eps_t in [0, 1]
    G: float = G_SI
    passes: int = eqx.field(static=True, default=4)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"collision mode {self.mode!r}: choose one of {MODES}")
        for name in ("restitution_normal", "restitution_tangential"):
            v = getattr(self, name)
            if isinstance(v, (int, float)) and not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} = {v!r}: a restitution coefficient must lie in [0, 1]")
        if isinstance(self.merge_speed, (int, float)) and not self.merge_speed >= 0:
            raise ValueError(f"merge_speed = {self.merge_speed!r}: must be >= 0")


def merger(mi, mj, xi, xj, vi, vj, ri, rj, wi, wj):
    """(M, X, V, R, W) of the merged body; arrays broadcast over leading axes."""
    M = mi + mj
    X = (mi[..., None] * xi + mj[..., None] * xj) / M[..., None]
    V = (mi[..., None] * vi + mj[..., None] * vj) / M[..., None]
    R = jnp.cbrt(ri**3 + rj**3)
    L = (INERTIA * (mi * ri**2)[..., None] * wi + INERTIA * (mj * rj**2)[..., None] * wj
         + mi[..., None] * jnp.cross(xi - X, vi - V) + mj[..., None] * jnp.cross(xj - X, vj - V))
    W = L / (INERTIA * M * R**2)[..., None]
    return M, X, V, R, W


def bounce(mi, mj, xi, xj, vi, vj, ri, rj, wi, wj, eps_n, eps_t):
    """Velocities and spins after an inelastic bounce of touching spheres."""
    n = xj - xi
    n = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
    # velocity of j's contact point relative to i's
    u = vj - vi + jnp.cross(wj, -rj[..., None] * n) - jnp.cross(wi, ri[..., None] * n)
    un = jnp.sum(u * n, -1, keepdims=True) * n
    ut = u - un
    mu = (mi * mj / (mi + mj))[..., None]
    P = -mu * (1.0 + eps_n) * un + (2.0 / 7.0) * mu * (eps_t - 1.0) * ut  # impulse on j
    vi2 = vi - P / mi[..., None]
    vj2 = vj + P / mj[..., None]
    wi2 = wi + jnp.cross(ri[..., None] * n, -P) / (INERTIA * mi * ri**2)[..., None]
    wj2 = wj + jnp.cross(-rj[..., None] * n, P) / (INERTIA * mj * rj**2)[..., None]
    return vi2, vj2, wi2, wj2


def _phi(d, eps):
    """The pair potential per unit G m_i m_j of gravity's uniform-sphere softening."""
    return jnp.where(d >= eps, -1.0 / jnp.maximum(d, eps), -(3.0 * eps**2 - d**2) / (2.0 * eps**3))


def _energy(m, v, r, w):
    return 0.5 * m * jnp.sum(v * v, -1) + 0.5 * INERTIA * m * r**2 * jnp.sum(w * w, -1)


class Outcome(eqx.Module):
    merges: jax.Array
    bounces: jax.Array
    pending: jax.Array
    dissipated: jax.Array  # kinetic + spin energy lost in this drift by active bodies [J]
    absorbed: jax.Array    # the jump of W at mergers [J]: the pair's mutual energy (now self-gravity)
                           # and the change of the neighbours' softened interaction
    dissipated_aside: jax.Array  # kinetic + spin energy lost in collisions among aside bodies [J]


class _Passes(eqx.Module):
    """The carry of :func:`drift`'s collision passes: each body's state at its last event, and the tallies."""

    x0: Float[Array, "n 3"]  # position extrapolated back to the start of the step [m] (x = x0 + v t)
    v: Float[Array, "n 3"]  # velocity [m/s]
    m: Float[Array, " n"]  # mass [kg]
    r: Float[Array, " n"]  # radius [m]
    w: Float[Array, "n 3"]  # spin [rad/s]
    alive: Bool[Array, " n"]
    tau: Float[Array, " n"]  # time of the body's last event within the step [s]
    surv: Int[Array, " n"]  # the body a merged one lives on in (itself while alive)
    lost: Float[Array, ""]  # kinetic energy dissipated by active bodies [J]
    absorbed: Float[Array, ""]  # gravitational energy booked at mergers (mutual and neighbours) [J]
    merges: Int[Array, ""]
    bounces: Int[Array, ""]
    pending: Int[Array, ""]  # events found but not mutual in the last pass
    resolved: Int[Array, ""]  # events resolved in the last pass
    passes: Int[Array, ""]
    lost_aside: Float[Array, ""]  # kinetic energy dissipated among aside bodies [J]


def drift(s: Spheres, idx, dt, rules: CollisionRules, acc=None) -> tuple[Spheres, Outcome]:
    """Move every body by v dt, resolving the collisions among candidate pairs ``idx``
    (pairs of alive bodies of one population: both active, or both aside).

    In a kick-drift-kick step ``s.v`` is the half-kicked velocity; with the step's
    acceleration ``acc`` the energy booked at an event at time t uses the velocity
    v + acc (t - dt/2) the body has there, so the ledger agrees with the kicks to O(dt^2).
    """
    acc = jnp.zeros_like(s.v) if acc is None else acc
    n = s.n
    me = jnp.arange(n)[:, None]
    inf = jnp.asarray(jnp.inf, s.x.dtype)
    active = s.active
    aside = s.aside  # static through the drift: a merger keeps both members' population
    G = rules.G

    def events(c: _Passes):
        x0, v, m, r, w, alive, tau, surv = c.x0, c.v, c.m, c.r, c.w, c.alive, c.tau, c.surv
        j = idx
        for _ in range(rules.passes + 1):
            j = surv[j]
        ok = (j != me) & alive[:, None] & alive[j] & (aside[:, None] == aside[j])
        t0 = jnp.maximum(tau[:, None], tau[j])
        xi = x0[:, None] + v[:, None] * t0[..., None]
        xj = x0[j] + v[j] * t0[..., None]
        d = xj - xi
        u = v[j] - v[:, None]
        sr = r[:, None] + r[j]
        dd = jnp.sum(d * d, -1)
        b = jnp.sum(d * u, -1)
        a = jnp.sum(u * u, -1)
        overlap = dd < sr * sr
        disc = b * b - a * (dd - sr * sr)
        tc = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.where(a > 0, a, 1.0)
        contact = ~overlap & (b < 0) & (disc >= 0) & (t0 + jnp.maximum(tc, 0.0) <= dt)
        mi, mj = m[:, None], m[j]
        vesc2 = 2.0 * G * (mi + mj) / sr
        M, X, V, R, W = merger(mi, mj, xi, xj, v[:, None], v[j], r[:, None], r[j], w[:, None], w[j])
        gentle = (a < rules.merge_speed**2 * vesc2) & (jnp.sum(W * W, -1) <= G * M / R**3)
        te = jnp.where(contact, t0 + jnp.maximum(tc, 0.0), jnp.where(overlap & gentle, t0, inf))
        te = jnp.where(ok, te, inf)
        merge = overlap | gentle | (rules.mode == "merge")
        k = jnp.argmin(te, axis=1)
        rows = jnp.arange(n)
        return te[rows, k], j[rows, k], merge[rows, k]

    def _neighbour_change(x0, v, m, r, alive, surv, q, t, xi, xq, X, M, R):
        """sum_k m_k [M phi(k, merged) - m_i phi(k, i) - m_q phi(k, q)] over the candidates of i
        and q (each once; potential per unit G)."""
        rows = jnp.arange(n)
        ki, kq = idx, idx[q]
        for _ in range(rules.passes + 1):
            ki, kq = surv[ki], surv[kq]
        kq_new = ~jnp.any(kq[:, :, None] == ki[:, None, :], axis=2)
        k = jnp.concatenate([ki, kq], axis=1)
        use = jnp.concatenate([jnp.ones_like(ki, bool), kq_new], axis=1)
        use = use & (k != rows[:, None]) & (k != q[:, None]) & (alive & active)[k]
        xk = x0[k] + v[k] * t[:, None, None]
        mk, rk = m[k], r[k]
        d = lambda y: jnp.linalg.norm(xk - y[:, None, :], axis=-1)
        ch = (M[:, None] * _phi(d(X), 0.5 * (rk + R[:, None])) - m[:, None] * _phi(d(xi), 0.5 * (rk + r[:, None]))
              - m[q][:, None] * _phi(d(xq), 0.5 * (rk + r[q][:, None])))
        return jnp.sum(jnp.where(use, mk * ch, 0.0), axis=1)

    def one_pass(c: _Passes) -> _Passes:
        x0, v, m, r, w, alive, tau, surv = c.x0, c.v, c.m, c.r, c.w, c.alive, c.tau, c.surv
        lost, absorbed, lost_a = c.lost, c.absorbed, c.lost_aside
        te, partner, merge = events(c)
        has = jnp.isfinite(te)
        rows = jnp.arange(n)
        q = partner
        mutual = has & (q[q] == rows)
        t = jnp.where(mutual, te, 0.0)
        xi = x0 + v * t[:, None]
        xq = x0[q] + v[q] * t[:, None]
        M, X, V, R, W = merger(m, m[q], xi, xq, v, v[q], r, r[q], w, w[q])
        keeper = (m > m[q]) | ((m == m[q]) & (rows < q))
        eps_n = jnp.asarray(rules.restitution_normal, s.x.dtype)
        eps_t = jnp.asarray(rules.restitution_tangential, s.x.dtype)
        vb, vbq, wb, wbq = bounce(m, m[q], xi, xq, v, v[q], r, r[q], w, w[q], eps_n, eps_t)
        do_m = mutual & merge
        do_b = mutual & ~merge
        keep = do_m & keeper
        die = do_m & ~keeper
        once = keep | (do_b & (rows < q))  # each event counted by one of its two bodies
        # energies with the velocities at the event time (see the docstring)
        lag = (t - 0.5 * dt)[:, None]
        vi_t, vq_t = v + acc * lag, v[q] + acc[q] * lag
        e_before = _energy(m, vi_t, r, w) + _energy(m[q], vq_t, r[q], w[q])
        V_t = (m[:, None] * vi_t + m[q][:, None] * vq_t) / M[:, None]
        vb_t, vbq_t = vb + acc * lag, vbq + acc[q] * lag
        e_after = jnp.where(do_m, _energy(M, V_t, R, W),
                            _energy(m, vb_t, r, wb) + _energy(m[q], vbq_t, r[q], wbq))
        lost = lost + jnp.sum(jnp.where(once & ~aside, e_before - e_after, 0.0))
        lost_a = lost_a + jnp.sum(jnp.where(once & aside, e_before - e_after, 0.0))
        # W (a sum over distinct bodies, softened with eps = (r_i + r_j)/2) jumps at a merger:
        # the pair's mutual energy becomes the merged body's self-gravity, and its neighbours now
        # see one body of radius R at X.  Book the jump (neighbours: both bodies' candidates).
        absorbed = absorbed + jnp.sum(jnp.where(keep & ~aside, G * (m * m[q] * _phi(jnp.linalg.norm(xq - xi, axis=-1),
                                                                             0.5 * (r + r[q]))
                                                           - _neighbour_change(x0, v, m, r, alive, surv, q, t, xi,
                                                                               xq, X, M, R)), 0.0))
        v_new = jnp.where(keep[:, None], V, jnp.where(do_b[:, None], vb, v))
        w_new = jnp.where(keep[:, None], W, jnp.where(do_b[:, None], wb, w))
        x_at = jnp.where(keep[:, None], X, xi)
        x0 = jnp.where((keep | do_b)[:, None], x_at - v_new * t[:, None], x0)
        m = jnp.where(keep, M, jnp.where(die, 0.0, m))
        r = jnp.where(keep, R, jnp.where(die, 0.0, r))
        tau = jnp.where(keep | do_b, t, tau)
        alive = alive & ~die
        surv = jnp.where(die, q, surv)
        resolved = jnp.sum(once, dtype=jnp.int32)
        pending = jnp.sum(has & ~mutual, dtype=jnp.int32)
        return _Passes(x0, v_new, m, r, w_new, alive, tau, surv, lost, absorbed,
                       c.merges + jnp.sum(keep, dtype=jnp.int32),
                       c.bounces + jnp.sum(do_b & (rows < q), dtype=jnp.int32),
                       pending, resolved, c.passes + 1, lost_a)

    z = jnp.int32(0)
    zero = jnp.zeros((), s.x.dtype)
    c0 = _Passes(s.x, s.v, s.m, s.r, s.w, s.alive, jnp.zeros(n, s.x.dtype), jnp.arange(n), zero, zero, z, z, z, z, z,
                 zero)
    # a pass that resolves nothing leaves the state unchanged: stop there
    c = jax.lax.while_loop(lambda c: (c.passes < rules.passes) & ((c.passes == 0) | (c.resolved > 0)), one_pass, c0)
    x = jnp.where(s.alive[:, None], c.x0 + c.v * dt, s.x + s.v * dt)
    out = dataclasses.replace(s, x=x, v=c.v, m=c.m, r=c.r, w=c.w, alive=c.alive)
    return out, Outcome(merges=c.merges, bounces=c.bounces, pending=c.pending, dissipated=c.lost,
                        absorbed=c.absorbed, dissipated_aside=c.lost_aside)
