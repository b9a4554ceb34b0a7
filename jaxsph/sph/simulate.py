"""The run loop: compiled stepping with neighbour-list maintenance and guards.

``advance`` is one jitted ``lax.while_loop`` that steps until the end time
(or a step budget, for progress output), rebuilding the Verlet list when the
skin is half used, and stops early -- keeping the last good state -- when a
capacity overflows (the driver re-allocates and continues) or a field turns
non-finite (the driver raises :class:`SimulationError`).  ``simulate`` is the
Python driver over output times; there is no Python loop per step.

``integrate_steps`` is the differentiable path: a fixed number of steps in
``lax.scan`` with ``jax.checkpoint`` per step, for gradients.
"""

from __future__ import annotations

import math
import time
from typing import Callable, Iterable

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxsph.logs import Progress
from jaxsph.sph import neighbors
from jaxsph.sph.integrate import Stepper
from jaxsph.sph.model import Model
from jaxsph.sph.neighbors import CellListSpec, NeighborList
from jaxsph.state import ParticleState

OK, OVERFLOW, NONFINITE, DT_TOO_SMALL = 0, 1, 2, 3
REBUILD_AT = 0.75  # fraction of the skin used up that triggers a rebuild (exactness is checked after the step)


class SimulationError(RuntimeError):
    """A run produced a non-finite value or an unusable step; ``state`` is the last good one."""

    def __init__(self, msg, state=None, t=None, step=None, particles=None):
        super().__init__(msg)
        self.state, self.t, self.step, self.particles = state, t, step, particles


class Status(eqx.Module):
    t: jax.Array
    step: jax.Array
    dt: jax.Array
    code: jax.Array
    bad: jax.Array  # first offending particle for NONFINITE
    rebuilds: jax.Array
    rejects: jax.Array


def _finite(state: ParticleState):
    ok = jnp.ones(state.n, bool)
    for f in (state.x, state.v, state.rho, state.u, state.h, state.S, state.damage):
        if f is None:
            continue
        g = jnp.isfinite(f).reshape(state.n, -1)
        ok = ok & g.all(axis=1)
    return ok | ~state.active


def _select(pred, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(pred, x, y), a, b)


@eqx.filter_jit
def advance(model: Model, stepper: Stepper, spec: CellListSpec, state: ParticleState, nlist: NeighborList, carry, t,
            t_end, max_steps: int, step0, dt_min: float = 0.0):
    """Step from ``t`` towards ``t_end`` (at most ``max_steps`` steps)."""
    t_end = jnp.asarray(t_end, t.dtype)

    def cond(c):
        state, nlist, carry, st, force, cap = c
        return (st.t < t_end) & (st.code == OK) & (st.step - step0 < max_steps)

    def body(c):
        state, nlist, carry, st, force, cap = c
        stale = force | (neighbors.staleness(nlist, model.space, state.x, state.h) > REBUILD_AT)
        nlist = jax.lax.cond(stale, lambda: neighbors.build(spec, model.space, state.x, state.h, state.active),
                             lambda: nlist)
        rebuilds = st.rebuilds + stale.astype(st.rebuilds.dtype)
        # The physical criteria need not bound |v| dt (OpenSPH's Courant step uses the sound speed
        # only), so a fast particle could leave even a fresh list stale in one step and the redo
        # below would repeat forever: cap the step at the list's own budget, and halve the cap
        # whenever a step from a fresh list still goes stale (an acceleration the cap did not see).
        limit = jnp.minimum(jnp.minimum(t_end - st.t, cap), _crossing(state, nlist.budget))

        new, new_carry, dt, accepted = stepper.step(model, state, nlist, carry, limit)
        valid = neighbors.staleness(nlist, model.space, new.x, new.h) <= 1.0
        fin = _finite(new)
        allfin = jnp.all(fin)
        ok = accepted & valid & allfin & ~nlist.overflow
        code = jnp.where(nlist.overflow, OVERFLOW, jnp.where(~allfin, NONFINITE, OK)).astype(jnp.int32)
        code = jnp.where((code == OK) & (dt <= dt_min) & (st.t + dt < t_end), DT_TOO_SMALL, code).astype(jnp.int32)
        bad = jnp.where(allfin, -1, jnp.argmin(fin)).astype(jnp.int32)
        state = _select(ok, new, state)
        # a step the adaptive controller rejected still brings its smaller proposal
        carry = _select(ok | (~accepted & valid & allfin & ~nlist.overflow), new_carry, carry)
        # an exact end time: snap to t_end when the step was limited by it
        t_new = jnp.where(ok, jnp.where(dt >= t_end - st.t, t_end, st.t + dt), st.t)
        st = Status(t=t_new, step=st.step + ok.astype(st.step.dtype), dt=jnp.where(ok, dt, st.dt), code=code,
                    bad=bad, rebuilds=rebuilds, rejects=st.rejects + (~ok).astype(st.rejects.dtype))
        cap = jnp.where(ok, jnp.inf, jnp.where(stale & ~valid, 0.5 * dt, cap)).astype(cap.dtype)
        return state, nlist, carry, st, ~valid, cap

    st0 = Status(t=t, step=step0, dt=jnp.zeros_like(t), code=jnp.int32(OK), bad=jnp.int32(-1),
                 rebuilds=jnp.int32(0), rejects=jnp.int32(0))
    c0 = (state, nlist, carry, st0, jnp.array(False), jnp.full((), jnp.inf, t.dtype))
    state, nlist, carry, st, _, _ = jax.lax.while_loop(cond, body, c0)
    return state, nlist, carry, st


def simulate(model: Model, stepper: Stepper, state: ParticleState, t_end: float, *, t0: float = 0.0,
             output_times: Iterable[float] = (), on_output: Callable | None = None, skin: float = 0.2,
             steps_per_report: int = 200, progress: bool | Progress = True, max_reallocs: int = 20,
             dt_min: float = 0.0, spec: CellListSpec | None = None):
    """Run from ``t0`` to ``t_end``; call ``on_output(t, step, state, nlist)`` at each output time.

    ``spec`` reuses the capacities of an earlier call (no re-allocation, no
    recompilation while they suffice); ``progress`` may be a shared
    :class:`Progress`.  Returns ``(state, info)`` where info has steps,
    rebuilds, reallocations, wall time and the final ``spec``.
    """
    outs = sorted(set(float(t) for t in output_times) | {float(t_end)})
    if outs[0] < t0 or outs[-1] > t_end:
        raise ValueError(f"output times must lie in [{t0}, {t_end}], got {outs[0]} .. {outs[-1]}")
    nlist = None
    if spec is not None:
        nlist = neighbors.build(spec, model.space, state.x, state.h, state.active)
    if nlist is None or bool(nlist.overflow):
        spec, nlist = neighbors.allocate(model.space, state.x, state.h, state.active, skin_fraction=skin,
                                         batch_size=model.batch_size, minimum=spec)
    carry = stepper.init(model, state, nlist)
    dtype = state.x.dtype
    t = jnp.asarray(t0, dtype)
    step = jnp.int32(0)
    reallocs, rebuilds = 0, 0
    prog = progress if isinstance(progress, Progress) else Progress(t0, t_end, enabled=progress)
    wall0 = time.perf_counter()
    if on_output is not None and outs and outs[0] == t0:
        on_output(t0, 0, state, nlist)
        outs = outs[1:]
    for t_out in outs:
        while float(t) < t_out:
            # t_out as an array: a Python float would be a static argument and recompile per output
            state, nlist, carry, st = advance(model, stepper, spec, state, nlist, carry, t,
                                              jnp.asarray(t_out, dtype), steps_per_report, step, dt_min)
            t, step = st.t, st.step
            rebuilds += int(st.rebuilds)
            code = int(st.code)
            if code == OVERFLOW:
                reallocs += 1
                if reallocs > max_reallocs:
                    raise SimulationError(f"neighbour capacity overflowed {reallocs} times; last spec {spec}",
                                          state, float(t), int(step))
                spec, nlist = neighbors.allocate(model.space, state.x, state.h, state.active,
                                                 skin_fraction=skin, batch_size=model.batch_size, minimum=spec)
                continue
            if code == NONFINITE:
                bad = int(st.bad)
                raise SimulationError(
                    f"non-finite field at step {int(step) + 1}, t = {float(t):.6e} s, first particle {bad} "
                    f"(the state returned with this error is the last good one, at step {int(step)})",
                    state, float(t), int(step), [bad])
            if code == DT_TOO_SMALL:
                raise SimulationError(f"time step {float(st.dt):.3e} s fell below dt_min = {dt_min:.3e} s at "
                                      f"t = {float(t):.6e} s, step {int(step)}", state, float(t), int(step))
            prog(float(t), int(step), float(st.dt), rebuilds)
        if on_output is not None:
            on_output(t_out, int(step), state, nlist)
    info = dict(steps=int(step), rebuilds=rebuilds, reallocations=reallocs, wall=time.perf_counter() - wall0,
                spec=spec)
    return state, info


def _crossing(state, length=None):
    """min_i length_i / |v_i| [s] over active particles (default length h; smooth away from the
    minimiser).  With a list's ``budget`` it is the longest step that keeps a fresh list exact at
    constant velocity."""
    v2 = jnp.sum(state.v * state.v, axis=1)
    moving = state.active & (v2 > 0)
    speed = jnp.sqrt(jnp.where(moving, v2, 1.0))
    return jnp.min(jnp.where(moving, (state.h if length is None else length) / speed, jnp.inf))


def integrate_steps(model: Model, stepper: Stepper, spec: CellListSpec, state: ParticleState, nlist: NeighborList,
                    n_steps: int, checkpoint: bool = True, chunk: int | None = None, dt_limit=math.inf, t_end=None,
                    list_limit: float | None = None):
    """``n_steps`` steps in a ``lax.scan`` (differentiable).  Returns (state, t, bad).

    The list is rebuilt inside the scan when stale, so results match
    ``simulate`` step for step; ``bad`` flags an overflow or a list gone
    stale.  ``dt_limit`` caps every step (the model's criteria still apply).
    With ``t_end`` the steps stop there (the last one lands on it; later
    steps of the ``n_steps`` are no-ops), so ``n_steps`` is a capacity and the
    time reached is exact unless the capacity ran out (``t < t_end``).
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
    """
    carry0 = stepper.init(model, state, nlist)
    dt_limit = jnp.asarray(dt_limit, state.x.dtype)

    def body(c, _):
        state, nlist, carry, t, bad, k, dt_prev = c
        # there is no rejected step here: rebuild when the list is mostly used up, or
        # when the coming step (guessed as 1.5 x the last one) would leave it stale
        guess = jnp.minimum(dt_limit, 1.5 * dt_prev)
        stale = ((neighbors.staleness(nlist, model.space, state.x, state.h) > REBUILD_AT)
                 | (neighbors.staleness(nlist, model.space, state.x + guess * state.v, state.h) > 1.0))
        nl = jax.lax.cond(stale, lambda: neighbors.build(spec, model.space, state.x, state.h, state.active),
                          lambda: nlist)
        limit = dt_limit if t_end is None else jnp.minimum(dt_limit, t_end - t)
        if list_limit is not None:
            limit = jnp.minimum(limit, list_limit * spec.skin_fraction * _crossing(state))
        new, new_carry, dt, _ = stepper.step(model, state, nl, carry, limit)

        # a step that left the list stale (h growth or an acceleration the look-ahead did not
        # foresee) is redone from a fresh list, as simulate's rejected steps are
        def redo():
            fresh = neighbors.build(spec, model.space, state.x, state.h, state.active)
            n2, c2, dt2, _ = stepper.step(model, state, fresh, carry, limit)
            return n2, c2, dt2, fresh

        went_stale = (neighbors.staleness(nl, model.space, new.x, new.h) > 1.0) & ~stale
        new, new_carry, dt, nl = jax.lax.cond(went_stale, redo, lambda: (new, new_carry, dt, nl))
        new_bad = bad | nl.overflow | (neighbors.staleness(nl, model.space, new.x, new.h) > 1.0)
        live = k < n_steps
        if t_end is not None:
            live = live & (t < t_end)
            dt = jnp.where(dt >= t_end - t, t_end - t, dt)
        out = _select(live, (new, nl, new_carry, t + dt, new_bad, dt), (state, nlist, carry, t, bad, dt_prev))
        return (*out[:5], k + 1, out[5]), None

    if checkpoint:
        body = jax.checkpoint(body)
    zero = jnp.zeros((), state.x.dtype)
    c0 = (state, nlist, carry0, zero, jnp.array(False), jnp.int32(0), zero)
    if chunk is None or chunk >= n_steps:
        c, _ = jax.lax.scan(body, c0, None, length=n_steps)
    else:
        def run_chunk(c, _):
            return jax.lax.scan(body, c, None, length=chunk)[0], None

        c, _ = jax.lax.scan(jax.checkpoint(run_chunk), c0, None, length=-(-n_steps // chunk))
    state, _, _, t, bad, _, _ = c
    return state, t, bad
