"""The run driver: a policy's steps between output times, with re-allocation and progress.

``simulate`` calls :meth:`jaxsph.sph.engine.Policy.advance` until each output
time: :class:`~jaxsph.sph.engine.Adaptive` for production runs (the default),
:class:`~jaxsph.sph.engine.FixedSteps` for the same run as the differentiable
experiment steps it.  There is no Python loop per step: each call of
``advance`` is one compiled loop of many steps.  When a neighbour capacity
overflows, the call stops at the last good state, the driver re-allocates
larger capacities (:func:`jaxsph.capacity.grow_until_fits`) and goes on; a non-finite field
or an unusable step raises :class:`SimulationError` with the last good state.
"""

from __future__ import annotations

import time
from typing import Callable, Iterable

import equinox as eqx
import jax.numpy as jnp

from jaxsph.capacity import grow_until_fits
from jaxsph.logs import Progress
from jaxsph.sph import neighbors
from jaxsph.sph.engine import DT_TOO_SMALL, NONFINITE, OVERFLOW, STALE, Adaptive, Policy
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
        while float(t) < t_out:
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


__all__ = ["simulate", "SimulationError"]
