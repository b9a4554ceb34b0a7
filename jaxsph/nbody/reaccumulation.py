"""The N-body phase: self-gravitating hard spheres, kick-drift-kick leapfrog with
collisions in the drift (pkdgrav's scheme, Richardson et al. 2000).

One step of length dt:

    v <- v + a(x) dt/2                     (kick)
    x <- x + v dt, colliding on the way    (drift, :func:`collisions.drift`)
    v <- v + a(x) dt/2                     (kick)

with dt = min(dt_max, f min_i sqrt(r_i / |a_i|)) over the active bodies (the
time to fall through one's own radius, OpenSPH's acceleration criterion with
f = 0.2), cut to land on the segment's end.  Collision candidates come from
the tree (:func:`tree.contact_candidates`); if a body has more than
``capacity`` of them the step is retried with dt halved (``retries`` times),
and after that the segment stops with ``overflow`` so the driver raises the
capacity and redoes it.  The compiled loop is a ``lax.while_loop`` over steps
up to the segment's end time; the driver (:func:`run`) goes in segments
of ``check_steps`` steps (and at outputs); in between it sets escaping bodies
aside, compacts the arrays when few slots are still active and checks the
energy.  The arrays hold ``spheres.slots_for(n)`` slots, a fixed ladder of
sizes (the rest dead, empty slots): a compaction, or another run of similar
size, reuses the compiled programs of its slot count instead of compiling anew.

Energy bookkeeping: E = K + W + E_dissipated + E_absorbed + E_removed stays at its
initial value up to the integrator's error, where K includes spin, W = 1/2
sum m phi over active bodies, E_dissipated is what collisions turned into
heat, E_absorbed the jump of W at mergers (the merged pair's mutual energy,
now the merged body's self-gravity, which W does not count, and the change of
the neighbours' softened interaction with the new, larger body) and E_removed
the energy (kinetic plus binding to the rest, W before minus W
after) of bodies set aside.  Measured: |dE| ~ 1e-7 of the budget in the seed
run; 8e-5 through a cold collapse with elastic bounces; up to 3.4e-2 through
the merger cascade of the same collapse (the neighbour term covers each
merger's collision candidates only, and the kick-drift-kick velocity at a
contact is off by O(a dt)).

Setting aside (between segments, host side).  Binding is judged against the
largest remnant's bound clump (:func:`bound_clump`: Benz & Asphaug's iteration
over the active bodies, from the heaviest body and from the deepest one in the
potential, the heavier clump kept), in the clump's frame, never in the frame of
the whole system (after an impact its centre of mass moves relative to the
target faster than the target's escape speed).  A body is set aside when it is
outside the clump, unbound from it (two-body energy 1/2 v_rel^2 + phi -
G m / d >= 0, v_rel and d relative to the clump without the body, phi its
potential from the active bodies), receding from the clump's centre and
farther than ``aside_distance`` from it.  It then leaves gravity (it moves in a
straight line at its velocity) and the energy ledger, but not the collisions:
aside bodies keep merging and bouncing among themselves (a second collision
tree; :mod:`jaxsph.nbody.collisions`), their losses booked as ``dissipated_aside``
outside the ledger; they do not collide with active bodies.  Compaction moves an
aside body out of the compiled arrays (into ``Result.escaped``) only once its
straight line cannot bring it into contact with any other aside body's
(:func:`can_touch`); it keeps its place in the outputs.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from typing import Any, Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxsph.capacity import grow_until_fits
from jaxsph.nbody import collisions as col
from jaxsph.nbody import spheres as sp
from jaxsph.gravity import tree as tr


class NBody(eqx.Module):
    """The N-body model: gravity (``field(x, m, h, active)``, softening 1 so eps = r),
    collision rules and time-step controls."""

    gravity: Any
    rules: col.CollisionRules
    dt_max: float = 10.0          # s
    accel_factor: float = 0.2     # dt <= f sqrt(r / |a|)
    capacity: int = eqx.field(static=True, default=32)
    retries: int = eqx.field(static=True, default=4)


class Carry(eqx.Module):
    s: sp.Spheres
    acc: jax.Array
    pot: jax.Array
    t: jax.Array
    step: jax.Array
    dissipated: jax.Array
    absorbed: jax.Array
    dissipated_aside: jax.Array  # lost in collisions among aside bodies (outside the ledger) [J]
    merges: jax.Array
    bounces: jax.Array
    pending: jax.Array   # largest number of events left pending in one step
    overflow: jax.Array
    dt: jax.Array        # last step


# Steps between two k-d orderings of the trees inside a segment.  An ordering costs about a late
# step's walks (11-14 ms at 23 000 slots), and an old one stays correct, only looser (tr.build), so
# it is reused; BENCHMARKS.md (2026-12-21, "A k-d tree for the N-body phase") compares 1 and 8.
REORDER_STEPS = 8
# Slots per bucket of the contact trees, and of the gravity tree where a segment reuses their order
BUCKET = 8


class Orders(eqx.Module):
    """The k-d orders (:func:`tree.kd_order`) of the active bodies and of the aside bodies."""

    active: jax.Array
    aside: jax.Array


def orders(s: sp.Spheres) -> Orders:
    L = tr.levels_for(s.n, BUCKET)
    act = tr.kd_order(s.x, s.active, L, BUCKET)
    escaping = s.alive & s.aside
    # the aside population's order only while some body is aside
    aside = jax.lax.cond(jnp.any(escaping), lambda: tr.kd_order(s.x, escaping, L, BUCKET), lambda: act)
    return Orders(active=act, aside=aside)


def field(model: NBody, s: sp.Spheres, order=None):
    """Acceleration [m/s^2] and potential [J/kg] at the active bodies (zero elsewhere); ``order``:
    the tree's slot order to reuse (tree gravity with ``BUCKET`` slots per bucket only; None: a fresh one)."""
    g = model.gravity
    if order is not None and isinstance(g, tr.TreeGravity) and g.bucket == BUCKET:
        a, p = g.field_from(g.tree(s.x, s.m, s.r, s.active, order), s.n)
    else:
        a, p = g.field(s.x, s.m, s.r, s.active)
    act = s.active
    return jnp.where(act[:, None], a, 0.0), jnp.where(act, p, 0.0)


def timestep(model: NBody, s: sp.Spheres, acc) -> jax.Array:
    a = jnp.linalg.norm(acc, axis=1)
    ok = s.active & (a > 0)
    cand = jnp.where(ok, model.accel_factor * jnp.sqrt(s.r / jnp.where(ok, a, 1.0)), jnp.inf)
    return jnp.minimum(jnp.asarray(model.dt_max, s.x.dtype), jnp.min(cand))


def init(model: NBody, s: sp.Spheres, t: float = 0.0) -> Carry:
    acc, pot = field(model, s)
    z = jnp.int32(0)
    dtype = s.x.dtype
    zero = jnp.zeros((), dtype)
    return Carry(s=s, acc=acc, pot=pot, t=jnp.asarray(t, dtype), step=z, dissipated=zero, absorbed=zero,
                 dissipated_aside=zero, merges=z, bounces=z, pending=z, overflow=jnp.array(False), dt=zero)


def step(model: NBody, c: Carry, t_end, order: Orders | None = None) -> Carry:
    s = c.s
    order = orders(s) if order is None else order
    act = s.active[:, None]
    # equal steps that land exactly on t_end (no sliver of a step before an output)
    left = t_end - c.t
    n_left = jnp.maximum(jnp.ceil(left / timestep(model, s, c.acc)), 1.0)
    dt0 = left / n_left
    # two collision populations, each with its own tree: the active bodies, and the bodies set
    # aside (they collide among themselves only).  One tree over both would span the escapers'
    # whole diverging flow, and every walk would have to prune the other population's nodes.
    t_tree = tr.build(s.x, s.m, s.r, s.active, bucket=BUCKET, order=order.active)
    escaping = s.alive & s.aside
    any_aside = jnp.any(escaping)

    def candidates(dt):
        v_half = jnp.where(act, s.v + 0.5 * dt * c.acc, s.v)
        mo = tr.motion(t_tree, v_half, s.r)
        idx, _, ovf = tr.contact_candidates(t_tree, mo, dt, model.capacity)

        def aside_candidates(_):
            # built only while some body is aside (the cond skips it otherwise)
            a_tree = tr.build(s.x, s.m, s.r, escaping, bucket=BUCKET, order=order.aside)
            mo_a = tr.motion(a_tree, v_half, s.r)
            return tr.contact_candidates(a_tree, mo_a, dt, model.capacity)

        none = (jnp.broadcast_to(jnp.arange(s.n, dtype=idx.dtype)[:, None], idx.shape),
                jnp.zeros(s.n, jnp.int32), jnp.array(False))
        idx_a, _, ovf_a = jax.lax.cond(any_aside, aside_candidates, lambda _: none, None)
        # rows of bodies outside a tree are padded with the body itself (no candidate)
        idx = jnp.where(escaping[:, None], idx_a, idx)
        return v_half, idx, ovf | ovf_a

    v_half, idx, ovf = candidates(dt0)

    def retry(a):
        dt, _, _, _, k = a
        dt = 0.5 * dt
        v_half, idx, ovf = candidates(dt)
        return dt, v_half, idx, ovf, k + 1

    dt, v_half, idx, ovf, _ = jax.lax.while_loop(lambda a: a[3] & (a[4] < model.retries), retry,
                                                 (dt0, v_half, idx, ovf, jnp.int32(0)))

    def advance(_):
        s2, out = col.drift(dataclasses.replace(s, v=v_half), idx, dt, model.rules, c.acc)
        acc, pot = field(model, s2, order.active)
        v = jnp.where(s2.active[:, None], s2.v + 0.5 * dt * acc, s2.v)
        s2 = dataclasses.replace(s2, v=v)
        landed = (dt == dt0) & (n_left == 1.0)
        return Carry(s=s2, acc=acc, pot=pot, t=jnp.where(landed, t_end, c.t + dt), step=c.step + 1,
                     dissipated=c.dissipated + out.dissipated, absorbed=c.absorbed + out.absorbed,
                     dissipated_aside=c.dissipated_aside + out.dissipated_aside,
                     merges=c.merges + out.merges, bounces=c.bounces + out.bounces,
                     pending=jnp.maximum(c.pending, out.pending),
                     overflow=jnp.array(False), dt=dt)

    return jax.lax.cond(ovf, lambda _: dataclasses.replace(c, overflow=jnp.array(True)), advance, None)


@eqx.filter_jit
def segment(model: NBody, c: Carry, t_end, max_steps) -> Carry:
    """Steps until t_end (or max_steps steps, or a capacity overflow)."""
    start = c.step

    def cond(a):
        c = a[0]
        return (c.t < t_end) & ~c.overflow & (c.step - start < max_steps) & jnp.any(c.s.active)

    def body(a):
        c, o = a
        due = (c.step > start) & ((c.step - start) % REORDER_STEPS == 0)
        o = jax.lax.cond(due, lambda: orders(c.s), lambda: o)
        return step(model, c, t_end, o), o

    return jax.lax.while_loop(cond, body, (c, orders(c.s)))[0]


def energy(c: Carry) -> dict:
    """Kinetic (with spin) and potential energy of the active bodies [J]."""
    s = c.s
    act = s.active
    K = float(sp.kinetic_energy(s, act))
    W = float(0.5 * jnp.sum(jnp.where(act, s.m * c.pot, 0.0)))
    return {"kinetic": K, "potential": W, "dissipated": float(c.dissipated), "absorbed": float(c.absorbed),
            "dissipated_aside": float(c.dissipated_aside)}


@dataclasses.dataclass
class Clump:
    """The bound clump around the largest remnant (host-side numpy): ``member`` mask, mass M
    [kg], centre X [m] and velocity V [m/s], and per body the two-body quantities against the
    clump without that body: specific energy ``e`` [J/kg], offset ``dx`` [m], velocity ``dv`` [m/s]."""

    member: np.ndarray
    M: float
    X: np.ndarray
    V: np.ndarray
    e: np.ndarray
    dx: np.ndarray
    dv: np.ndarray


def _grow_clump(seed: int, act, m, x, v, r, pot, G: float, max_iter: int) -> Clump:
    """Benz & Asphaug's iteration from body ``seed``: members are the bodies with e_i < 0,

        e_i = 1/2 |v_i - V_c\\i|^2 + phi_i - G m_i / max(|x_i - X_c\\i|, r_i),

    with (X, V)_c\\i the centre and velocity of the clump without body i (a body does not bind
    itself) and phi_i its potential from the active bodies.  Far from the clump phi_i ->
    -G M_c / d, so e_i is the two-body energy per reduced mass, 1/2 v_rel^2 - G (M_c + m_i)/d, in
    the clump's frame; phi_i also holds the (small) pull of bodies outside the clump, which only
    makes the test keep more bodies.  The seed stays a member."""
    member = np.zeros(len(m), bool)
    member[seed] = True
    for _ in range(max_iter):
        M = m[member].sum()
        P = (m[member, None] * v[member]).sum(0)
        Q = (m[member, None] * x[member]).sum(0)
        own = np.where(member, m, 0.0)
        Mi = M - own
        solo = Mi <= 0.0  # the seed alone: measure against itself (it is kept anyway)
        Mi_s = np.where(solo, M, Mi)
        Xi = np.where(solo[:, None], Q / M, (Q - own[:, None] * x) / Mi_s[:, None])
        Vi = np.where(solo[:, None], P / M, (P - own[:, None] * v) / Mi_s[:, None])
        dx, dv = x - Xi, v - Vi
        d = np.linalg.norm(dx, axis=1)
        e = 0.5 * np.sum(dv * dv, 1) + pot - G * m / np.maximum(d, np.maximum(r, 1e-300))
        new = act & (e < 0.0)
        new[seed] = True
        if np.array_equal(new, member):
            break
        member = new
    return Clump(member=member, M=float(M), X=Q / M, V=P / M, e=e, dx=dx, dv=dv)


def bound_clump(model: NBody, c: Carry, max_iter: int = 50) -> Clump:
    """The clump the largest remnant belongs to, among the active bodies (see :func:`_grow_clump`).

    Two seeds, the heaviest body and the body deepest in the potential (min phi); the heavier
    clump wins.  The heaviest body alone is a poor seed while the remnant is still rubble of
    equal spheres (right after the handoff it is one sphere among thousands, perhaps an
    escaping one); the deepest body is a poor seed for a lone big body, whose own phi is shallow."""
    s = c.s
    act = np.asarray(s.active)
    m = np.where(act, np.asarray(s.m, np.float64), 0.0)
    x, v = np.asarray(s.x, np.float64), np.asarray(s.v, np.float64)
    r = np.asarray(s.r, np.float64)
    pot = np.where(act, np.asarray(c.pot, np.float64), 0.0)
    G = float(getattr(model.gravity, "G", model.rules.G))
    seeds = {int(np.argmax(np.where(act, m, -1.0))), int(np.argmin(np.where(act, pot, np.inf)))}
    clumps = [_grow_clump(k, act, m, x, v, r, pot, G, max_iter) for k in sorted(seeds)]
    return max(clumps, key=lambda cl: cl.M)


def set_aside(model: NBody, c: Carry, distance: float) -> tuple[Carry, np.ndarray, float]:
    """Mark escaping bodies as aside; returns (carry with the field recomputed, mask, energy
    they took away from the active bodies' ledger [J]).

    Escaping, judged against the bound clump of the largest remnant (:func:`bound_clump`), in
    its frame: unbound (two-body energy e_i >= 0), receding from it (dx . dv > 0) and farther
    than ``distance`` [m] from its centre.  Clump members are bound, so never set aside; the
    clump's seed is always a member.  Aside bodies leave gravity (they move in straight lines)
    but keep colliding among themselves (:mod:`jaxsph.nbody.collisions`)."""
    s = c.s
    act = np.asarray(s.active)
    if act.sum() < 2:
        return c, np.zeros(s.n, bool), 0.0
    cl = bound_clump(model, c)
    receding = np.sum(cl.dx * cl.dv, 1) > 0
    far = np.linalg.norm(cl.dx, axis=1) > distance
    go = act & ~cl.member & (cl.e >= 0) & receding & far
    if not go.any():
        return c, go, 0.0
    before = energy(c)
    s2 = dataclasses.replace(s, aside=s.aside | jnp.asarray(go))
    acc, p2 = field(model, s2)
    c2 = dataclasses.replace(c, s=s2, acc=acc, pot=p2)
    after = energy(c2)
    removed = (before["kinetic"] - after["kinetic"]) + (before["potential"] - after["potential"])
    return c2, go, removed


def can_touch(x, v, r, chunk: int = 4_000_000) -> np.ndarray:
    """Which bodies can still touch another of the given ones when all move in straight lines
    (numpy, O(n^2) in chunks of about ``chunk`` pairs): for a pair with relative position d,
    velocity u and contact distance s = r_i + r_j, min_{t >= 0} |d + u t| < s, i.e. already
    |d| < s, or approaching (d . u < 0) with |d|^2 - (d . u)^2 / |u|^2 < s^2."""
    x, v, r = (np.asarray(a, np.float64) for a in (x, v, r))
    n = len(x)
    out = np.zeros(n, bool)
    if n < 2:
        return out
    x = x - x.mean(0)
    per = max(1, chunk // n)
    for lo in range(0, n, per):
        hi = min(n, lo + per)
        d = x[None, :, :] - x[lo:hi, None, :]
        u = v[None, :, :] - v[lo:hi, None, :]
        s2 = (r[None, :] + r[lo:hi, None]) ** 2
        dd = np.sum(d * d, -1)
        du = np.sum(d * u, -1)
        uu = np.sum(u * u, -1)
        miss2 = dd - np.where(du < 0, du * du / np.where(uu > 0, uu, 1.0), 0.0)
        hit = miss2 < s2
        hit[np.arange(hi - lo), np.arange(lo, hi)] = False
        out[lo:hi] |= hit.any(1)
    return out


def compact(c: Carry, fill: float = 0.3, retire: bool = True) -> tuple[Carry, sp.Spheres]:
    """When fewer than ``fill`` of the slots hold active bodies, drop dead slots and move the
    aside bodies that can no longer collide out of the compiled arrays (a new shape compiles
    anew, so shrink geometrically, only when fewer than ``fill`` of the slots stay):
    (carry, bodies moved out).

    An aside body can leave when its straight line cannot bring it into contact with any other
    aside body's (:func:`can_touch`: exact for the bodies aside now).  Not covered: a body set
    aside later, or a merged escaper's new line, reaching one already moved out (escapers
    recede from the clump in a diverging flow).  ``retire = False`` skips that O(n_aside^2)
    test (the driver backs off after a test that freed too little)."""
    s = c.s
    alive, aside = np.asarray(s.alive), np.asarray(s.aside)
    keep = alive & ~aside
    no = sp.select(s, np.zeros(s.n, bool))
    if keep.sum() >= fill * s.n or not retire:
        return c, no
    esc = np.flatnonzero(alive & aside)
    touch = np.zeros(s.n, bool)
    touch[esc] = can_touch(np.asarray(s.x)[esc], np.asarray(s.v)[esc], np.asarray(s.r)[esc])
    keep = alive & (~aside | touch)
    if keep.sum() >= fill * s.n:
        return c, no
    out = sp.select(s, alive & aside & ~touch)
    slots = sp.slots_for(int(keep.sum()))
    sub = lambda a: sp.to_device(np.concatenate([np.asarray(a)[keep],
                                                 np.zeros((slots - keep.sum(),) + a.shape[1:], a.dtype)]))
    c2 = dataclasses.replace(c, s=sp.pad(sp.select(s, keep), slots), acc=sub(c.acc), pot=sub(c.pot))
    return c2, out


@dataclasses.dataclass
class Result:
    spheres: sp.Spheres          # final state of the active bodies
    escaped: list                # [(t_aside, Spheres)] bodies set aside, at that time
    t: float
    steps: int
    history: list                # diagnostics rows


def final_bodies(res: Result) -> dict:
    """Every surviving body at the end (aside ones drifted in a straight line), numpy arrays."""
    parts = [(res.t, res.spheres)] + list(res.escaped)
    out = {k: [] for k in ("x", "v", "m", "r", "w", "origin", "aside")}
    for t_a, s in parts:
        alive = np.asarray(s.alive)
        x = np.asarray(s.x, np.float64) + np.asarray(s.v, np.float64) * (res.t - t_a)
        out["x"].append(x[alive])
        for k, a in (("v", s.v), ("m", s.m), ("r", s.r), ("w", s.w), ("origin", s.origin), ("aside", s.aside)):
            out[k].append(np.asarray(a)[alive])
    return {k: np.concatenate(v) for k, v in out.items()}


MAX_CAPACITY_DOUBLINGS = 12  # 32 candidates per body at the default -> 131 072

DIAGNOSTICS = ("t", "step", "dt", "active", "aside", "merges", "bounces", "pending", "largest_mass",
               "kinetic", "potential", "dissipated", "absorbed", "removed", "energy_error", "dissipated_aside",
               "clump_mass", "wall")


def run(model: NBody, s: sp.Spheres, t_end: float, *, t_start: float = 0.0, outputs=(),
        aside_distance: float = math.inf, energy_tolerance: float = 1e-2,
        on_output: Callable | None = None, log: Callable = print, check_steps: int = 10,
        report_every_s: float = 30.0) -> Result:
    """Integrate from t_start to t_end [s], stopping at every time in ``outputs``.

    Escapers are set aside every ``check_steps`` steps while some leave (the interval doubles,
    up to 64 x, while none does) and at outputs.
    ``on_output(t, carry, escaped, row)`` is called at each output.  A relative energy
    error |E - E_0| / (K_0 + |W_0| + E_dissipated + |E_absorbed|) above ``energy_tolerance``
    warns (once) with the time interval and step where it happened.
    """
    stops = sorted({float(t) for t in outputs if t_start < t < t_end} | {float(t_end)})
    c = init(model, sp.pad(s, sp.slots_for(s.n)), t_start)
    e0 = energy(c)
    removed = 0.0
    escaped: list = []
    history: list = []
    wall0 = time.time()
    last_report = wall0
    warned = False
    t_prev_check, step_prev = t_start, 0
    k_steps = check_steps
    # the retirement test of aside bodies is O(n_aside^2): after one that freed too few slots
    # to compact, wait 1, 2, 4, ... (at most 64) checks before the next
    retire_wait, retire_in = 1, 0

    def row_of(c):
        e = energy(c)
        scale = e0["kinetic"] + abs(e0["potential"]) + abs(e["dissipated"]) + abs(e["absorbed"])
        err = (e["kinetic"] + e["potential"] + e["dissipated"] + e["absorbed"] + removed
               - e0["kinetic"] - e0["potential"]) / scale
        s_now = c.s
        live = np.asarray(s_now.alive)
        return {"t": float(c.t), "step": int(c.step), "dt": float(c.dt),
                "active": int(np.sum(np.asarray(s_now.active))),
                "aside": int(sum(int(np.asarray(o.alive).sum()) for _, o in escaped))
                + int(np.sum(live & np.asarray(s_now.aside))),
                "merges": int(c.merges), "bounces": int(c.bounces), "pending": int(c.pending),
                "largest_mass": float(np.max(np.where(live, np.asarray(s_now.m), 0.0))) if s_now.n else 0.0,
                "kinetic": e["kinetic"], "potential": e["potential"], "dissipated": e["dissipated"],
                "absorbed": e["absorbed"], "removed": removed, "energy_error": err,
                "dissipated_aside": e["dissipated_aside"],
                "clump_mass": bound_clump(model, c).M if np.any(np.asarray(s_now.active)) else 0.0,
                "wall": time.time() - wall0}

    def report(row):
        log(f"  t = {row['t']:10.4g} s  step {row['step']:7d}  dt {row['dt']:.3g} s  active {row['active']:6d}"
            f"  aside {row['aside']:6d}  merges {row['merges']:6d}  bounces {row['bounces']:6d}"
            f"  |dE|/E {abs(row['energy_error']):.1e}  wall {row['wall']:.0f} s")

    def doubled(model, c_try):
        model = dataclasses.replace(model, capacity=2 * model.capacity)
        log(f"  collision candidates exceeded the capacity at t = {float(c.t):.4g} s; "
            f"capacity -> {model.capacity}, steps redone")
        return model

    def too_many_candidates(c_try, model, grows):
        return RuntimeError(f"N-body phase: more than {model.capacity} collision candidates per body at "
                            f"t = {float(c.t):.4g} s after {grows} doublings of the capacity: the bodies overlap "
                            f"in bulk (check the handoff's radii, reaccumulation.capacity)")

    # the stops as the clock's precision holds them (float32 may round one down: a float64 test would
    # call the segment again forever), once each
    stops = sorted({float(jnp.asarray(t, c.t.dtype)) for t in stops})
    for t_stop in stops:
        while float(c.t) < t_stop and bool(jnp.any(c.s.active)):
            # traced arguments: a new output time or check length must not recompile
            c_try, model, _ = grow_until_fits(
                lambda m: segment(m, c, jnp.asarray(t_stop, c.t.dtype), jnp.asarray(k_steps, jnp.int32)), model,
                fits=lambda r: not bool(r.overflow), grow=doubled, limit=MAX_CAPACITY_DOUBLINGS,
                fail=too_many_candidates)
            c, went, gone = set_aside(model, c_try, aside_distance)
            removed += gone
            # check often while bodies leave, rarely once none does
            k_steps = check_steps if went.any() else min(2 * k_steps, 64 * check_steps)
            n_before = c.s.n
            due = int(np.sum(np.asarray(c.s.active))) < 0.3 * n_before  # compact's fill
            c, out = compact(c, fill=0.3, retire=retire_in <= 0)
            if out.n:
                escaped.append((float(c.t), out))
            if c.s.n < n_before:
                retire_wait, retire_in = 1, 0
            elif due and retire_in <= 0:
                retire_wait = min(2 * retire_wait, 64)
                retire_in = retire_wait
            elif due:
                retire_in -= 1
            row = row_of(c)
            if abs(row["energy_error"]) > energy_tolerance and not warned:
                msg = (f"N-body energy error {row['energy_error']:.2e} exceeds energy_tolerance = "
                       f"{energy_tolerance:g} between t = {t_prev_check:.6g} s and t = {row['t']:.6g} s "
                       f"(steps {step_prev}-{row['step']}); shorten dt_max or lower accel_factor")
                warnings.warn(msg, RuntimeWarning, stacklevel=2)
                log("  WARNING: " + msg)
                warned = True
            t_prev_check, step_prev = row["t"], row["step"]
            if float(c.t) < t_stop and time.time() - last_report > report_every_s:
                report(row)
                last_report = time.time()
        row = row_of(c)
        history.append(row)
        report(row)
        last_report = time.time()
        if on_output is not None:
            on_output(float(c.t), c, escaped, row)
        if not np.any(np.asarray(c.s.active)):
            break
    return Result(spheres=c.s, escaped=escaped, t=float(c.t), steps=int(c.step), history=history)
