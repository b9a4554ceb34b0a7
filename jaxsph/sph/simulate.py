"""The run driver: a policy's steps between output times, with re-allocation and progress.

``simulate`` calls :meth:`jaxsph.sph.engine.Policy.advance` until each output
time: :class:`~jaxsph.sph.engine.Adaptive` for production runs (the default),
:class:`~jaxsph.sph.engine.FixedSteps` for the same run as the differentiable
experiment steps it.  There is no Python loop per step: each call of
``advance`` is one compiled loop of many steps.  When a neighbour capacity
overflows, the call stops at the last good state, the driver re-allocates
larger capacities (:func:`jaxsph.capacity.grow_until_fits`) and goes on; a non-finite field
or an unusable step raises :class:`SimulationError` with the last good state.

:func:`simulate_lockstep` is the same driver for a batch of runs stepped together by
:class:`~jaxsph.sph.engine.Lockstep` (one segment per call; the accelerator path of ``jaxsph
ensemble``, through :func:`jaxsph.impact.runner.run_lockstep`): shared capacities that grow for the
whole batch, and a member that fails reported while the others go on.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, Iterable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxsph.capacity import grow_until_fits
from jaxsph.logs import Progress
from jaxsph.sph import neighbors
from jaxsph.sph.engine import DT_TOO_SMALL, NONFINITE, OK, OVERFLOW, STALE, Adaptive, Lockstep, Policy
from jaxsph.sph.integrate import Stepper
from jaxsph.sph.model import Model
from jaxsph.sph.neighbors import CellListSpec
from jaxsph.state import ParticleState


class SimulationError(RuntimeError):
    """A run produced a non-finite value or an unusable step; ``state`` is the last good one."""

    def __init__(self, msg, state=None, t=None, step=None, particles=None):
        super().__init__(msg)
        self.state, self.t, self.step, self.particles = state, t, step, particles


# Compiled, not dispatched op by op: eagerly, the first derivative evaluation of a 1e4-particle solid
# took 0.8 s (10 s on its first call) against 0.1 s compiled, once per output segment of a run.
@eqx.filter_jit
def _first_carry(model: Model, stepper: Stepper, state: ParticleState, nlist):
    return stepper.init(model, state, nlist)


def simulate(model: Model, stepper: Stepper, state: ParticleState, t_end: float, *, t0: float = 0.0,
             output_times: Iterable[float] = (), on_output: Callable | None = None, skin: float = 0.2,
             steps_per_report: int = 200, progress: bool | Progress = True, max_reallocs: int = 20,
             dt_min: float = 0.0, spec: CellListSpec | None = None, policy: Policy | None = None):
    """Run from ``t0`` to ``t_end``; call ``on_output(t, step, state, nlist)`` at each output time.

    ``policy`` chooses how steps are taken (:mod:`jaxsph.sph.engine`); the
    default is ``Adaptive(steps=steps_per_report, dt_min=dt_min)``.  A
    :class:`~jaxsph.sph.engine.FixedSteps` policy runs ``n_steps`` steps per
    compiled call, as the differentiable experiment does.  ``spec`` reuses
    the capacities of an earlier call (no re-allocation, no recompilation
    while they suffice); ``progress`` may be a shared :class:`Progress`.
    Returns ``(state, info)`` where info has steps, rebuilds, reallocations,
    wall time and the final ``spec``.
    """
    policy = Adaptive(steps=steps_per_report, dt_min=dt_min) if policy is None else policy
    outs = sorted(set(float(t) for t in output_times) | {float(t_end)})
    if outs[0] < t0 or outs[-1] > t_end:
        raise ValueError(f"output times must lie in [{t0}, {t_end}], got {outs[0]} .. {outs[-1]}")
    nlist = None
    if spec is not None:
        # neighbors.build is compiled on its own (the program allocate compiled for this spec)
        nlist = neighbors.build(spec, model.space, state.x, state.h, state.active)
    if nlist is None or bool(nlist.overflow):
        spec, nlist = neighbors.allocate(model.space, state.x, state.h, state.active, skin_fraction=skin,
                                         batch_size=model.batch_size, minimum=spec)
    carry = _first_carry(model, stepper, state, nlist)
    dtype = state.x.dtype
    t = jnp.asarray(t0, dtype)
    step = jnp.int32(0)
    reallocs, rebuilds = 0, 0
    prog = progress if isinstance(progress, Progress) else Progress(t0, t_end, enabled=progress)
    wall0 = time.perf_counter()

    def run(at):
        spec, nlist, state, carry, t, step = at
        return policy.advance(model, stepper, spec, state, nlist, carry, t, t_next, step)

    def reallocate(at, result):
        # the call stopped at its last good state: go on from there with lists sized for it
        nonlocal rebuilds
        state, nlist, carry, st = result
        rebuilds += int(st.rebuilds)
        spec, nlist = neighbors.allocate(model.space, state.x, state.h, state.active, skin_fraction=skin,
                                         batch_size=model.batch_size, minimum=at[0])
        return spec, nlist, state, carry, st.t, st.step

    def overflowed(result, at, grows):
        return SimulationError(f"neighbour capacity overflowed {reallocs + grows + 1} times; last spec {at[0]}",
                               result[0], float(result[3].t), int(result[3].step))

    if on_output is not None and outs and outs[0] == t0:
        on_output(t0, 0, state, nlist)
        outs = outs[1:]
    for t_out in outs:
        # t_out as an array: a Python float would be a static argument and recompile per output
        t_next = jnp.asarray(t_out, dtype)
        # against the end as the state's precision holds it: in float32 the loop stops at float32(t_out),
        # which may lie below t_out (0.005, 0.01), and a float64 test would call it again forever
        t_stop = float(t_next)
        while float(t) < t_stop:
            (state, nlist, carry, st), (spec, *_), grows = grow_until_fits(
                run, (spec, nlist, state, carry, t, step), fits=lambda r: int(r[3].code) != OVERFLOW,
                grow=reallocate, limit=max_reallocs - reallocs, fail=overflowed)
            reallocs += grows
            t, step = st.t, st.step
            rebuilds += int(st.rebuilds)
            code = int(st.code)
            if code == NONFINITE:
                bad = int(st.bad)
                raise SimulationError(
                    f"non-finite field at step {int(step) + 1}, t = {float(t):.6e} s, first particle {bad} "
                    f"(the state returned with this error is the last good one, at step {int(step)})",
                    state, float(t), int(step), [bad])
            if code == DT_TOO_SMALL:
                raise SimulationError(f"time step {float(st.dt):.3e} s fell below dt_min = {policy.dt_min:.3e} s "
                                      f"at t = {float(t):.6e} s, step {int(step)}", state, float(t), int(step))
            if code == STALE:
                raise SimulationError(f"the neighbour list went stale within one step from a fresh list at "
                                      f"t = {float(t):.6e} s, step {int(step)}: a particle crosses its skin in one "
                                      f"step; raise the skin (now {spec.skin_fraction}) or lower the policy's "
                                      f"list_limit", state, float(t), int(step))
            prog(float(t), int(step), float(st.dt), rebuilds)
        if on_output is not None:
            on_output(t_out, int(step), state, nlist)
    info = dict(steps=int(step), rebuilds=rebuilds, reallocations=reallocs, wall=time.perf_counter() - wall0,
                spec=spec)
    return state, info


# -- a batch of runs in lockstep ----------------------------------------------------------------------

@eqx.filter_jit
def _first_carries(model: Model, stepper: Stepper, state: ParticleState, nlist):
    return jax.vmap(lambda s, nl: stepper.init(model, s, nl))(state, nlist)


@eqx.filter_jit
def _build_all(spec: CellListSpec, space, state: ParticleState):
    return jax.vmap(lambda s: neighbors.build(spec, space, s.x, s.h, s.active))(state)


def stack_members(trees):
    """One batched pytree from equally shaped members (a leading member axis on every leaf)."""
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *trees)


def member(tree, k: int):
    """Member ``k`` of a batched pytree (the inverse of ``stack_members``)."""
    return jax.tree_util.tree_map(lambda a: a[k], tree)


def _covering_lists(model: Model, spec: CellListSpec, state: ParticleState, members, skin: float,
                    limit: int = 10):
    """(spec, lists) of the batched ``state`` that fit every one of the ``members`` (indices): ``spec``
    where it does, else grown to the covering of ``spec`` and the capacities allocated for each member
    that overflowed, with the candidate ranges and counts measured again on the covering grid (there
    a member's ranges can be longer than on its own), and checked again, at most ``limit`` times."""
    for _ in range(limit):
        nlist = _build_all(spec, model.space, state)
        over = [k for k in members if bool(nlist.overflow[k])]
        if not over:
            return spec, nlist
        grown = spec
        for s in (member(state, k) for k in over):
            own = neighbors.allocate(model.space, s.x, s.h, s.active, skin_fraction=skin,
                                     batch_size=model.batch_size, minimum=spec)[0]
            cov = neighbors.covering(model.space, [grown, own])
            longest = int(neighbors.longest_range(cov, model.space, s.x, s.h, s.active))
            most = int(neighbors.max_count(cov, model.space, s.x, s.h, s.active))
            grown = dataclasses.replace(cov, range_capacity=max(cov.range_capacity, math.ceil(1.25 * longest)),
                                        max_neighbors=max(cov.max_neighbors, math.ceil(1.25 * most)))
        if grown == spec:
            raise SimulationError(f"the batch's neighbour lists overflow in a capacity that re-allocation does not "
                                  f"grow (members {over} of the padded batch; spec {spec})")
        spec = grown
    raise SimulationError(f"the batch's shared neighbour capacities still overflow after {limit} re-allocations "
                          f"(members {over} of the padded batch); last spec {spec}")


@dataclasses.dataclass
class LockstepResult:
    """What :func:`simulate_lockstep` returns, member by member (the padding left out)."""

    states: list  # final (last good) state of each member
    lists: list  # its neighbour list at that state (built with ``spec``)
    steps: list[int]  # accepted steps of each member in this call
    rebuilds: list[int]
    errors: list  # None, or the SimulationError that stopped the member (its state is the last good one)
    reallocations: int  # re-allocations of the batch's shared capacities
    spec: CellListSpec  # the shared capacities at the end
    wall: float


def simulate_lockstep(model: Model, stepper: Stepper, states: Sequence[ParticleState], t0: Sequence[float],
                      t_end: Sequence[float], *, spec: CellListSpec, skin: float = 0.2, steps_per_report: int = 200,
                      progress: Progress | None = None, max_reallocs: int = 20, dt_min: float = 0.0,
                      pad_to: int | None = None, sharding=None, step0: Sequence[int] | None = None) -> LockstepResult:
    """Run every member k of a batch from ``t0[k]`` to ``t_end[k]`` with :class:`~jaxsph.sph.engine.Lockstep`
    (one compiled loop for the batch; the accelerator path of ``jaxsph ensemble``).

    The members share ``model``, ``stepper`` and the capacities: ``spec`` covers every member's
    (:func:`jaxsph.sph.neighbors.covering`) and grows, for the whole batch, when a member's list
    overflows; the batch then goes on from each member's last good state, as :func:`simulate` does
    for one run (at most ``max_reallocs`` times per call, for the batch).  Each member starts from a
    fresh list and a fresh stepper carry, as a :func:`simulate` call does, and takes the steps
    ``Adaptive`` would take for it alone with those capacities -- except after a re-allocation in
    the middle of the call, which rebuilds every member's list (the lists share their shapes) off
    the others' own schedule, and a fresh list's budget caps the next step differently: a
    difference of the size of the time-stepping error, not of round-off.  A member that stops with
    a non-finite field or too small a step is reported in ``errors`` and idles; the others go on.  ``pad_to`` >= len(states) pads the batch
    with idle copies of member 0 (so that a shrinking batch compiles for few sizes);
    ``sharding`` (a ``jax.sharding.Sharding`` of the member axis) places the batch on devices.
    ``step0``: each member's steps before this call (progress and messages count from them).
    """
    B = len(states)
    pad = B if pad_to is None else pad_to
    if pad < B:
        raise ValueError(f"pad_to = {pad_to}: less than the {B} members")
    which = list(range(B)) + [0] * (pad - B)
    dtype = states[0].x.dtype
    state = stack_members([states[k] for k in which])
    t = np.asarray([t0[k] for k in which], np.float64)
    # the end as the state's precision holds it: the loop stops at float32(t_end), which may lie below t_end
    te = np.asarray([t_end[k] if j < B else t0[k] for j, k in enumerate(which)], dtype).astype(np.float64)
    if sharding is not None:
        state = jax.device_put(state, sharding)
    spec, nlist = _covering_lists(model, spec, state, range(B), skin)
    carry = _first_carries(model, stepper, state, nlist)  # from lists that fit: no overflowed derivative
    first = np.asarray([0 if step0 is None else step0[k] for k in which], np.int64)
    step = first.copy()
    rebuilds = np.zeros(pad, np.int64)
    errors = [None] * pad
    policy = Lockstep(steps=steps_per_report, dt_min=dt_min)
    reallocs = 0
    wall0 = time.perf_counter()

    def put(a, dt):
        a = jnp.asarray(a, dt)
        return a if sharding is None else jax.device_put(a, sharding)

    def run(at):
        spec, nlist, state, carry, t, t_stop, step = at
        return policy.advance(model, stepper, spec, state, nlist, carry, put(t, dtype), put(t_stop, dtype),
                              put(step, jnp.int32))

    def note_failures(state, st):
        """Record the members that stopped for another reason than an overflow; they idle from now on."""
        t, step = np.asarray(st.t, np.float64), np.asarray(st.step, np.int64)
        codes, dts = np.asarray(st.code), np.asarray(st.dt)
        for k in np.flatnonzero((codes != OK) & (codes != OVERFLOW)).tolist():
            at = f"at t = {t[k]:.6e} s, step {step[k]}"
            if codes[k] == NONFINITE:
                msg = (f"non-finite field at {at}, first particle {int(st.bad[k])} (the state kept is the last "
                       f"good one)")
            elif codes[k] == DT_TOO_SMALL:
                msg = f"time step {dts[k]:.3e} s fell below dt_min = {dt_min:.3e} s {at}"
            else:
                msg = f"stopped with code {int(codes[k])} {at}"
            errors[k] = SimulationError(msg, member(state, k), float(t[k]), int(step[k]))

    def stops(t):
        return np.where([e is None for e in errors], te, t)  # a failed member idles where it stopped

    def reallocate(at, result):
        # the overflowed members stopped at their last good state; the others may have gone on
        state, nlist, carry, st = result
        nonlocal rebuilds
        rebuilds += np.asarray(st.rebuilds)
        note_failures(state, st)  # a member that failed in the same call must not run again
        # every member's list is rebuilt with the grown spec, so every one is checked (the finished ones'
        # lists go into their snapshots)
        spec, nlist = _covering_lists(model, at[0], state, range(pad), skin)
        t = np.asarray(st.t, np.float64)
        return spec, nlist, state, carry, t, stops(t), np.asarray(st.step, np.int64)

    def overflowed(result, at, grows):
        return SimulationError(f"neighbour capacity overflowed {reallocs + grows + 1} times in one segment of the "
                               f"batch (the limit is shared by its members); last spec {at[0]}")

    while True:
        t_stop = stops(t)
        if not np.any(t < t_stop):
            break
        (state, nlist, carry, st), (spec, *_), grows = grow_until_fits(
            run, (spec, nlist, state, carry, t, t_stop, step),
            fits=lambda r: not np.any(np.asarray(r[3].code) == OVERFLOW), grow=reallocate,
            limit=max_reallocs - reallocs, fail=overflowed)
        reallocs += grows
        t, step = np.asarray(st.t, np.float64), np.asarray(st.step, np.int64)
        rebuilds += np.asarray(st.rebuilds)
        note_failures(state, st)
        if progress is not None:
            on = (t < te) & np.asarray([e is None for e in errors])
            lag = int(np.argmin(np.where(on, t, np.inf))) if on.any() else 0
            progress(float(t[lag]), int(step[lag]), float(np.asarray(st.dt)[lag]), int(rebuilds[:B].sum()))
    return LockstepResult(states=[member(state, k) for k in range(B)], lists=[member(nlist, k) for k in range(B)],
                          steps=(step - first)[:B].tolist(), rebuilds=rebuilds[:B].tolist(), errors=errors[:B],
                          reallocations=reallocs, spec=spec, wall=time.perf_counter() - wall0)


__all__ = ["simulate", "simulate_lockstep", "LockstepResult", "SimulationError"]
