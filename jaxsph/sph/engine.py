"""One step loop, two policies: how a run advances from ``t`` towards ``t_end``.

Every run of the package -- ``jaxsph run``, the differentiable experiment of
``calibrate`` and ``ensemble``, the verification problems -- takes its steps
through :meth:`Policy.advance`::

    advance(model, stepper, spec, state, nlist, carry, t, t_end, step0)
        -> (state, nlist, carry, Status)

Each step of either policy does the same four things: rebuild the Verlet list
when it is stale (:func:`_list_for`), cap the step at the list's budget, take
the stepper's step, and judge it (:func:`_judge`: the list still exact after
the step, every field finite, no capacity overflowed).  They differ in what a
bad step costs:

* :class:`Adaptive` (production): a ``lax.while_loop`` of at most ``steps``
  steps.  A step that left the list stale is *rejected* and retried from a
  fresh list with a halved cap, so steps are as long as the model's criteria
  allow.  It stops at the first overflow (the driver,
  :func:`jaxsph.sph.simulate.simulate`, re-allocates and continues), a
  non-finite field or a step below ``dt_min``.
* :class:`FixedSteps` (differentiable): a ``lax.scan`` of a fixed capacity of
  ``n_steps`` steps with per-step (and optionally chunked) checkpointing, for
  reverse mode and ``vmap``.  A scan cannot go back, so it looks ahead
  instead: it rebuilds when the coming step (guessed as 1.5 x the last) would
  leave the list stale, caps every step at ``list_limit`` of the particles'
  skin crossing time, and redoes a step that still went stale from a fresh
  list within the same scan step.  Steps after ``t_end`` are no-ops; at the
  first bad step the state freezes at the last good one and ``Status.code``
  says why, so the same driver can re-allocate and go on.

:class:`Lockstep` is :class:`Adaptive` for a batch of members (a leading axis on the state) in one
loop, with the list-rebuild decision made once for the batch, for accelerators: the driver is
:func:`jaxsph.sph.simulate.simulate_lockstep` (``jaxsph ensemble --batch``; on a CPU the members run
one after another by default, which is faster there).

Both report one :class:`Status`.  The codes are :data:`OK`, :data:`OVERFLOW`,
:data:`NONFINITE`, :data:`DT_TOO_SMALL` and :data:`STALE` (a fixed-step list
that went stale even when rebuilt: a particle crosses its skin in one step).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxsph.sph import neighbors
from jaxsph.sph.integrate import Stepper
from jaxsph.sph.model import Model
from jaxsph.sph.neighbors import CellListSpec, NeighborList
from jaxsph.state import ParticleState

OK, OVERFLOW, NONFINITE, DT_TOO_SMALL, STALE = 0, 1, 2, 3, 4
REBUILD_AT = 0.75  # fraction of the skin used up that triggers a rebuild (exactness is checked after the step)


class Status(eqx.Module):
    """Where a call of :meth:`Policy.advance` stopped."""

    t: Float[Array, ""]  # time reached [s]
    step: Int[Array, ""]  # accepted steps since the run's start
    dt: Float[Array, ""]  # last accepted step [s]
    code: Int[Array, ""]  # OK or why it stopped
    bad: Int[Array, ""]  # first offending particle for NONFINITE, else -1
    rebuilds: Int[Array, ""]  # Verlet-list rebuilds in this call
    rejects: Int[Array, ""]  # steps taken again (rejected, or redone from a fresh list)

    @staticmethod
    def start(t, step0) -> "Status":
        return Status(t=t, step=step0, dt=jnp.zeros_like(t), code=jnp.int32(OK), bad=jnp.int32(-1),
                      rebuilds=jnp.int32(0), rejects=jnp.int32(0))


def _finite(state: ParticleState) -> Bool[Array, " n"]:
    ok = jnp.ones(state.n, bool)
    for f in (state.x, state.v, state.rho, state.u, state.h, state.S, state.damage):
        if f is None:
            continue
        g = jnp.isfinite(f).reshape(state.n, -1)
        ok = ok & g.all(axis=1)
    return ok | ~state.active


def _select(pred, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(pred, x, y), a, b)


def _cut_tangent(pred, tree):
    """``tree`` with its reverse-mode dependence on earlier steps cut where ``pred`` (values unchanged)."""
    def cut(a):
        if isinstance(a, jax.Array) and jnp.issubdtype(a.dtype, jnp.inexact):
            return jnp.where(pred, jax.lax.stop_gradient(a), a)
        return a
    return jax.tree_util.tree_map(cut, tree)


def crossing(state: ParticleState, length=None) -> Float[Array, ""]:
    """min_i length_i / |v_i| [s] over active particles (default length h; smooth away from the
    minimiser).  With a list's ``budget`` it is the longest step that keeps a fresh list exact at
    constant velocity."""
    v2 = jnp.sum(state.v * state.v, axis=1)
    moving = state.active & (v2 > 0)
    speed = jnp.sqrt(jnp.where(moving, v2, 1.0))
    return jnp.min(jnp.where(moving, (state.h if length is None else length) / speed, jnp.inf))


def _list_for(model: Model, spec: CellListSpec, state: ParticleState, nlist: NeighborList, rebuild) -> NeighborList:
    """``nlist``, or a fresh list of ``state`` where ``rebuild``."""
    return jax.lax.cond(rebuild, lambda: neighbors.build(spec, model.space, state.x, state.h, state.active),
                        lambda: nlist)


def _judge(model: Model, nlist: NeighborList, new: ParticleState):
    """(the list still exact for the new state, every field finite, first non-finite particle or -1)."""
    valid = neighbors.staleness(nlist, model.space, new.x, new.h) <= 1.0
    fin = _finite(new)
    allfin = jnp.all(fin)
    return valid, allfin, jnp.where(allfin, -1, jnp.argmin(fin)).astype(jnp.int32)


def _end_time(t, dt, t_end):
    """t + dt, exactly ``t_end`` when the step was limited by it."""
    return jnp.where(dt >= t_end - t, t_end, t + dt)


class Policy(eqx.Module):
    """How :meth:`advance` spends its steps (module docstring)."""

    def advance(self, model: Model, stepper: Stepper, spec: CellListSpec, state: ParticleState,
                nlist: NeighborList, carry, t, t_end, step0) -> tuple[ParticleState, NeighborList, object, Status]:
        raise NotImplementedError


def _wants_list(model: Model, state: ParticleState, nlist: NeighborList, force) -> Bool[Array, ""]:
    """Whether :class:`Adaptive` rebuilds the list before its next step: mostly used up, or forced
    (the last step from this list went stale)."""
    return force | (neighbors.staleness(nlist, model.space, state.x, state.h) > REBUILD_AT)


def _adaptive_step(model: Model, stepper: Stepper, dt_min, t_end, c, nlist: NeighborList, stale):
    """One step of :class:`Adaptive` from the loop carry ``c`` with the list ``nlist`` (fresh where
    ``stale``): the step taken, judged, and accepted or rejected; returns the next carry."""
    state, _, carry, st, force, cap = c
    # The physical criteria need not bound |v| dt (OpenSPH's Courant step uses the sound speed
    # only), so a fast particle could leave even a fresh list stale in one step and the redo
    # below would repeat forever: cap the step at the list's own budget, and halve the cap
    # whenever a step from a fresh list still goes stale (an acceleration the cap did not see).
    limit = jnp.minimum(jnp.minimum(t_end - st.t, cap), crossing(state, nlist.budget))
    new, new_carry, dt, accepted = stepper.step(model, state, nlist, carry, limit)
    valid, allfin, bad = _judge(model, nlist, new)
    ok = accepted & valid & allfin & ~nlist.overflow
    code = jnp.where(nlist.overflow, OVERFLOW, jnp.where(~allfin, NONFINITE, OK)).astype(jnp.int32)
    code = jnp.where((code == OK) & (dt <= dt_min) & (st.t + dt < t_end), DT_TOO_SMALL, code).astype(jnp.int32)
    state = _select(ok, new, state)
    # a step the adaptive controller rejected still brings its smaller proposal
    carry = _select(ok | (~accepted & valid & allfin & ~nlist.overflow), new_carry, carry)
    st = Status(t=jnp.where(ok, _end_time(st.t, dt, t_end), st.t), step=st.step + ok.astype(st.step.dtype),
                dt=jnp.where(ok, dt, st.dt), code=code, bad=bad,
                rebuilds=st.rebuilds + stale.astype(st.rebuilds.dtype),
                rejects=st.rejects + (~ok).astype(st.rejects.dtype))
    cap = jnp.where(ok, jnp.inf, jnp.where(stale & ~valid, 0.5 * dt, cap)).astype(cap.dtype)
    return state, nlist, carry, st, ~valid, cap


def _adaptive_start(state, nlist, carry, t, step0):
    return (state, nlist, carry, Status.start(t, step0), jnp.array(False), jnp.full((), jnp.inf, t.dtype))


class Adaptive(Policy):
    """Production stepping: at most ``steps`` steps per call, bad steps rejected and retried."""

    steps: int = eqx.field(static=True, default=200)  # steps per compiled call (between progress lines)
    dt_min: float = 0.0  # [s] a step below this (before the end) stops the run with DT_TOO_SMALL

    @eqx.filter_jit
    def advance(self, model, stepper, spec, state, nlist, carry, t, t_end, step0):
        t = jnp.asarray(t, state.x.dtype)
        t_end = jnp.asarray(t_end, t.dtype)
        step0 = jnp.asarray(step0, jnp.int32)

        def cond(c):
            st = c[3]
            return (st.t < t_end) & (st.code == OK) & (st.step - step0 < self.steps)

        def body(c):
            state, nlist, carry, st, force, cap = c
            stale = _wants_list(model, state, nlist, force)
            nlist = _list_for(model, spec, state, nlist, stale)
            return _adaptive_step(model, stepper, self.dt_min, t_end, c, nlist, stale)

        state, nlist, carry, st, _, _ = jax.lax.while_loop(cond, body, _adaptive_start(state, nlist, carry, t, step0))
        return state, nlist, carry, st


def _select_members(pred, a, b):
    """Member by member (the leading axis): ``a`` where ``pred``, else ``b``."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(pred.reshape(pred.shape + (1,) * (x.ndim - 1)), x, y),
                                  a, b)


class Lockstep(Policy):
    """:class:`Adaptive` stepping of a batch of members in one loop, for accelerators.

    ``state``, ``nlist``, ``carry``, ``t``, ``t_end`` and ``step0`` carry a leading member axis (the
    members share ``model``, ``stepper`` and ``spec``: equal shapes and capacities; ``t``, ``t_end`` and
    ``step0`` may also be scalars); each member takes the decisions :class:`Adaptive` would take
    for it alone (to round-off: the batched program may fuse differently).  What vmapping
    ``Adaptive.advance`` would get wrong is the list rebuild: its ``cond`` on a batched predicate
    becomes a ``select``, so every member would rebuild at every step.  Here the decision is made
    once per step for the batch -- when any live member's list is stale, every member's list is
    built in one vmapped build and only the stale members take theirs -- so a rebuild costs the
    batch one build, and a member's list is still rebuilt exactly when its own is stale.  Members
    that reach their ``t_end``, stop with a code, or use up their ``steps`` idle (masked) until the
    last member of the call is done; the loop ends when none is live.  Returns the batched
    ``(state, nlist, carry, Status)``.

    On a CPU the batch is slower than the members one after another (each member waits for the
    slowest, and XLA:CPU gains nothing from the wider arrays; BENCHMARKS.md), which is why
    ``jaxsph ensemble`` batches its members (:func:`jaxsph.sph.simulate.simulate_lockstep`) by
    default only on accelerators.
    """

    steps: int = eqx.field(static=True, default=200)
    dt_min: float = 0.0

    @eqx.filter_jit
    def advance(self, model, stepper, spec, state, nlist, carry, t, t_end, step0):
        members = (state.x.shape[0],)
        t = jnp.broadcast_to(jnp.asarray(t, state.x.dtype), members)
        t_end = jnp.broadcast_to(jnp.asarray(t_end, t.dtype), members)
        step0 = jnp.broadcast_to(jnp.asarray(step0, jnp.int32), members)

        def live(c):
            st = c[3]
            return (st.t < t_end) & (st.code == OK) & (st.step - step0 < self.steps)

        def body(c):
            state, nlist, carry, st, force, cap = c
            on = live(c)
            stale = on & jax.vmap(lambda s, nl, f: _wants_list(model, s, nl, f))(state, nlist, force)

            def build_all():
                return jax.vmap(lambda s: neighbors.build(spec, model.space, s.x, s.h, s.active))(state)

            nlist = _select_members(stale, jax.lax.cond(jnp.any(stale), build_all, lambda: nlist), nlist)
            new = jax.vmap(lambda c, nl, s, te: _adaptive_step(model, stepper, self.dt_min, te, c, nl, s))(
                (state, nlist, carry, st, force, cap), nlist, stale, t_end)
            return _select_members(on, new, c)

        c0 = jax.vmap(_adaptive_start)(state, nlist, carry, t, step0)
        state, nlist, carry, st, _, _ = jax.lax.while_loop(lambda c: jnp.any(live(c)), body, c0)
        return state, nlist, carry, st


class FixedSteps(Policy):
    """Differentiable stepping: a scan of ``n_steps`` steps (a capacity; no-ops after ``t_end``).

    ``dt_limit`` [s] caps every step (the model's criteria still apply).
    ``list_limit`` = f caps every step at f skin min_i(h_i / |v_i|): no
    particle moves more than f of its list budget per step, so that the
    look-ahead rebuild keeps the list exact when one fast particle (a
    one-particle projectile) would cross its skin within a Courant step.  A
    step that still leaves the list stale is redone from a fresh list (under
    ``vmap`` that ``cond`` becomes a ``select``: both branches run).

    Memory of reverse mode: ``checkpoint`` alone stores the carry of every
    step (linear in ``n_steps``); with ``chunk`` = c the steps run as
    ceil(n / c) checkpointed chunks of c checkpointed steps, so the backward
    pass holds n / c chunk carries plus the c step carries of the chunk it is
    in, O(n / c + c) states, O(sqrt n) at c ~ sqrt n, for about one extra
    forward pass of compute.  Padding steps beyond ``n_steps`` are no-ops.

    ``truncate`` = K cuts the reverse-mode tangent every K accepted steps (a truncated adjoint:
    the state, the stepper's carry and the clock enter accepted step K j as constants), so a
    gradient sees only the parameters' influence over the last K steps or fewer; the forward values
    are unchanged.  ``window`` = W [s] cuts it at every step that starts before t_end - W, so a
    gradient sees the parameters' influence over the last W seconds only (a last-window adjoint
    measured back from the end; the state entering the window is a constant).  Both are meant for
    measuring the bias of truncated gradients through chaotic damage dynamics (issue 17;
    BENCHMARKS.md), not defaults.
    """

    n_steps: int = eqx.field(static=True)
    checkpoint: bool = eqx.field(static=True, default=True)
    chunk: int | None = eqx.field(static=True, default=None)
    dt_limit: float = math.inf
    list_limit: float | None = eqx.field(static=True, default=None)
    dt_min: float = 0.0
    truncate: int | None = eqx.field(static=True, default=None)
    window: float | None = eqx.field(static=True, default=None)

    def __post_init__(self):
        if self.truncate is not None and not (isinstance(self.truncate, int) and self.truncate >= 1):
            raise ValueError(f"FixedSteps.truncate = {self.truncate!r}: a whole number of steps >= 1, or None")
        if self.window is not None and not (isinstance(self.window, (int, float)) and self.window > 0):
            raise ValueError(f"FixedSteps.window = {self.window!r}: a positive time (s), or None")

    @eqx.filter_jit
    def advance(self, model, stepper, spec, state, nlist, carry, t, t_end, step0):
        dt_limit = jnp.asarray(self.dt_limit, state.x.dtype)
        t_end = jnp.asarray(t_end, state.x.dtype)

        def body(c, _):
            state, nlist, carry, st, k = c
            if self.truncate is not None:
                # by accepted steps, and only while live: a cut among the no-op padding steps would
                # cut the last window too
                done = st.step - step0
                at = (st.t < t_end) & (st.code == OK) & (done > 0) & (done % self.truncate == 0)
                state, carry, st = _cut_tangent(at, (state, carry, st))
            if self.window is not None:
                state, carry, st = _cut_tangent(st.t < t_end - self.window, (state, carry, st))
            # no step is rejected here: rebuild when the list is mostly used up, or when the
            # coming step (guessed as 1.5 x the last one) would leave it stale
            guess = jnp.minimum(dt_limit, 1.5 * st.dt)
            stale = ((neighbors.staleness(nlist, model.space, state.x, state.h) > REBUILD_AT)
                     | (neighbors.staleness(nlist, model.space, state.x + guess * state.v, state.h) > 1.0))
            nl = _list_for(model, spec, state, nlist, stale)
            limit = jnp.minimum(dt_limit, t_end - st.t)
            if self.list_limit is not None:
                limit = jnp.minimum(limit, self.list_limit * spec.skin_fraction * crossing(state))
            new, new_carry, dt, accepted = stepper.step(model, state, nl, carry, limit)
            valid, allfin, bad = _judge(model, nl, new)

            # a step that left the list stale (h growth or an acceleration the look-ahead did not
            # foresee) is redone from a fresh list, as Adaptive's rejected steps are
            def redo():
                fresh = _list_for(model, spec, state, nl, True)
                n2, c2, dt2, acc2 = stepper.step(model, state, fresh, carry, limit)
                return (n2, c2, dt2, acc2, fresh) + _judge(model, fresh, n2)

            went_stale = ~valid & ~stale
            new, new_carry, dt, accepted, nl, valid, allfin, bad = jax.lax.cond(
                went_stale, redo, lambda: (new, new_carry, dt, accepted, nl, valid, allfin, bad))
            code = jnp.where(nl.overflow, OVERFLOW, jnp.where(~valid, STALE, jnp.where(~allfin, NONFINITE, OK)))
            code = jnp.where((code == OK) & (dt <= self.dt_min) & (st.t + dt < t_end), DT_TOO_SMALL, code)
            live = (k < self.n_steps) & (st.t < t_end) & (st.code == OK)
            ok = live & (code == OK) & accepted
            state, nlist = _select(ok, (new, nl), (state, nlist))
            # a step the adaptive controller rejected still brings its smaller proposal
            carry = _select(ok | (live & (code == OK)), new_carry, carry)
            st = Status(t=jnp.where(ok, _end_time(st.t, dt, t_end), st.t), step=st.step + ok.astype(st.step.dtype),
                        dt=jnp.where(ok, dt, st.dt), code=jnp.where(live, code, st.code).astype(jnp.int32),
                        bad=jnp.where(live, bad, st.bad), rebuilds=st.rebuilds + (live & (stale | went_stale)),
                        rejects=st.rejects + (live & (went_stale | ~accepted)))
            return (state, nlist, carry, st, k + 1), None

        if self.checkpoint:
            body = jax.checkpoint(body)
        c0 = (state, nlist, carry, Status.start(jnp.asarray(t, state.x.dtype), jnp.asarray(step0, jnp.int32)),
              jnp.int32(0))
        if self.chunk is None or self.chunk >= self.n_steps:
            c, _ = jax.lax.scan(body, c0, None, length=self.n_steps)
        else:
            def run_chunk(c, _):
                return jax.lax.scan(body, c, None, length=self.chunk)[0], None

            c, _ = jax.lax.scan(jax.checkpoint(run_chunk), c0, None, length=-(-self.n_steps // self.chunk))
        state, nlist, carry, st, _ = c
        return state, nlist, carry, st


__all__ = ["Policy", "Adaptive", "Lockstep", "FixedSteps", "Status", "OK", "OVERFLOW", "NONFINITE", "DT_TOO_SMALL", "STALE",
           "REBUILD_AT", "crossing"]
