"""Time steppers behind one interface.

A stepper is a small module with

    init(model, state, nlist)                    -> carry
    step(model, state, nlist, carry, dt_limit)   -> (state, carry, dt, accepted)

``carry`` holds whatever the scheme reuses between steps (the derivative at
the last evaluation for the one-evaluation-per-step schemes, the proposed
step of an adaptive controller).  ``dt`` is chosen inside the step from the
model's criteria (``Hydro.time_step``), capped by ``dt_limit`` (the time left
to the next output).  The compiled loop that calls steps lives in
``simulate``.
"""

from __future__ import annotations

import dataclasses

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from jaxsph.state import Fields, ParticleState


def _advance(model, state: ParticleState, nlist, fields: Fields, stage: ParticleState | None = None
             ) -> ParticleState:
    """The state with ``fields``, constrained; ``state`` (the step's start) is
    passed as ``previous`` for constraints that must not undo history (damage).

    ``stage``: the step's intermediate (predicted) state, whose non-evolved
    fields are kept instead of the start's.  Those fields hold history that
    every derivative evaluation must add to -- the largest active-flaw count
    ``n_active``: the damage rate of the corrector comes from the predicted
    state, so the cap D <= n_max / n_flaws must include that state's count
    (miluphcuda keeps the maximum over every RHS evaluation too)."""
    base = state if stage is None else stage
    return model.constrain(base.with_evolved(fields), nlist, previous=state)


class Stepper(eqx.Module):
    """A time stepper: ``init`` gives the carry of the first step; ``step(model, state, nlist, carry, dt_limit)``
    returns (new state, carry, dt, accepted)."""

    def init(self, model, state, nlist):
        return None

    def step(self, model, state, nlist, carry, dt_limit):
        raise NotImplementedError


class _OneEvaluation(Stepper):
    """Steppers with one RHS evaluation per step: the derivative at the end of a step is carried to the
    next, which takes its time step from it."""

    def init(self, model, state, nlist):
        return model.rhs(state, nlist)

    @staticmethod
    def _time_step(model, state, carry, dt_limit):
        d0, aux0 = carry
        return d0, jnp.minimum(model.time_step(state, d0, aux0), dt_limit)


class Euler(Stepper):
    """Explicit Euler, y1 = y0 + dt f(y0): the seed's first scheme (first order)."""

    def step(self, model, state, nlist, carry, dt_limit):
        deriv, aux = model.rhs(state, nlist)
        dt = jnp.minimum(model.time_step(state, deriv, aux), dt_limit)
        new = _advance(model, state, nlist, state.evolved().axpy(dt, deriv))
        return new, carry, dt, jnp.array(True)


class PredictorCorrector(_OneEvaluation):
    """Second-order predictor-corrector with one derivative evaluation per step.

    As OpenSPH's scheme (and the seed's "predictor/corrector"): with a, q'
    the derivatives from the previous evaluation,

        predict  x* = x + v dt + a dt^2/2,  v* = v + a dt,  q* = q + q' dt
        evaluate a*, q*' = f(y*)
        correct  v = v* + (a* - a) dt/2,  x = x* + (a* - a) dt^2/6,  q = q* + (q*' - q') dt/2

    and a*, q*' are kept for the next step's predictor and time step.  A model
    may integrate some field better than the trapezoid q* + (q*' - q') dt/2:
    its optional ``refine_corrector(corrected, start, dt, aux, aux*)`` returns
    the corrected fields (the solids' damage, ``fracture.integration``).  The
    position correction is the one that makes the step exact when a varies
    linearly over it, a(t) = a + (a* - a) t/dt: integrating twice gives
    x(dt) = x + v dt + a dt^2/2 + (a* - a) dt^2/6 (OpenSPH's corrector,
    (1/3) (a* - a) dt^2/2).  The earlier dt^2/3 doubled that term and left a
    first-order-in-jerk error in every step.
    """

    def step(self, model, state, nlist, carry, dt_limit):
        d0, dt = self._time_step(model, state, carry, dt_limit)
        y = state.evolved()
        pred = y.axpy(dt, d0)
        pred = dataclasses.replace(pred, x=y.x + dt * y.v + 0.5 * dt * dt * d0.v)
        pstate = _advance(model, state, nlist, pred)
        d1, aux1 = model.rhs(pstate, nlist)
        pred = pstate.evolved()
        corr = pred.axpy(0.5 * dt, jax.tree_util.tree_map(lambda a, b: a - b, d1, d0))
        corr = dataclasses.replace(corr, x=pred.x + (dt * dt / 6.0) * (d1.v - d0.v))
        refine = getattr(model, "refine_corrector", None)
        if refine is not None:
            corr = refine(corr, state, dt, carry[1], aux1)
        new = _advance(model, state, nlist, corr, stage=pstate)
        return new, (d1, aux1), dt, jnp.array(True)


class Leapfrog(_OneEvaluation):
    """Kick-drift-kick leapfrog, one evaluation per step (GADGET-style).

    v and the thermodynamic fields q (rho, u, h) get half kicks; positions drift
    with the half-step velocity; q and v are predicted to the end of the drift
    for the force evaluation.  Symplectic for the conservative part.
    """

    def step(self, model, state, nlist, carry, dt_limit):
        d0, dt = self._time_step(model, state, carry, dt_limit)
        y = state.evolved()
        half = y.axpy(0.5 * dt, d0)
        half = dataclasses.replace(half, x=y.x)
        drift = dataclasses.replace(half.axpy(0.5 * dt, d0), x=y.x + dt * half.v)
        pstate = _advance(model, state, nlist, drift)
        d1, aux1 = model.rhs(pstate, nlist)
        kick = dataclasses.replace(half.axpy(0.5 * dt, d1), x=pstate.x)
        new = _advance(model, state, nlist, kick, stage=pstate)
        return new, (d1, aux1), dt, jnp.array(True)


class Diffrax(Stepper):
    """Any ``diffrax`` Runge-Kutta solver, fixed step or adaptive.

    Fixed step (``controller=None``): dt from the model's criteria evaluated on
    the last accepted step's derivatives (one extra RHS at start-up).
    Adaptive: a ``diffrax.PIDController`` proposes dt from the solver's
    embedded error estimate; the proposal is capped by the same criteria
    (diffrax has no state-dependent cap of its own) and rejected steps are
    retried with the controller's smaller step.

    diffrax evaluates its stages internally, so history fields (the largest
    active-flaw count) see only the step's start and end states, not its
    stages; the one-evaluation schemes above see every evaluation.
    """

    solver: diffrax.AbstractSolver = diffrax.Heun()
    controller: diffrax.PIDController | None = None

    def _terms(self, model, state, nlist):
        def vf(t, y, args):
            return model.rhs(state.with_evolved(y), nlist)[0]

        return diffrax.ODETerm(vf)

    def init(self, model, state, nlist):
        deriv, aux = model.rhs(state, nlist)
        dt = model.time_step(state, deriv, aux)
        return deriv, aux, dt

    def step(self, model, state, nlist, carry, dt_limit):
        d0, aux0, proposal = carry
        dt_crit = model.time_step(state, d0, aux0)
        dt = jnp.minimum(dt_crit, dt_limit)
        if self.controller is not None:
            dt = jnp.minimum(dt, proposal)
        terms = self._terms(model, state, nlist)
        y0 = state.evolved()
        t0 = jnp.zeros((), dt.dtype)
        sstate = self.solver.init(terms, t0, dt, y0, None)
        y1, y_err, _, _, _ = self.solver.step(terms, t0, dt, y0, None, sstate, made_jump=False)
        new = _advance(model, state, nlist, y1)
        if self.controller is None:
            accepted = jnp.array(True)
            next_prop = proposal
        else:
            order = self.solver.order(terms)
            err_order = order + 1 if y_err is not None else order
            cstate = self.controller.init(terms, t0, dt, y0, dt, None, terms.vf, err_order)[1]
            accepted, _, t_next, _, _, _ = self.controller.adapt_step_size(
                t0, dt, y0, y1, None, y_err, err_order, cstate)
            next_prop = t_next - jnp.where(accepted, dt, 0.0)
        d1, aux1 = jax.lax.cond(accepted, lambda: model.rhs(new, nlist), lambda: (d0, aux0))
        return new, (d1, aux1, next_prop), dt, accepted


STEPPERS = {"euler": Euler, "predictor_corrector": PredictorCorrector, "leapfrog": Leapfrog}


def make_stepper(name: str, **kwargs) -> Stepper:
    """'euler', 'predictor_corrector', 'leapfrog', 'heun', 'bosh3', 'tsit5', 'dopri5'
    (the last four through diffrax; pass rtol/atol for adaptive stepping)."""
    if name in STEPPERS:
        if kwargs:
            raise ValueError(f"integrator {name!r} takes no options, got {sorted(kwargs)}")
        return STEPPERS[name]()
    solvers = {"heun": diffrax.Heun, "bosh3": diffrax.Bosh3, "tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5}
    if name not in solvers:
        raise ValueError(f"integrator = {name!r}: choose one of {sorted(STEPPERS) + sorted(solvers)}")
    controller = None
    if "rtol" in kwargs or "atol" in kwargs:
        controller = diffrax.PIDController(rtol=kwargs.pop("rtol", 1e-4), atol=kwargs.pop("atol", 1e-6),
                                           pcoeff=kwargs.pop("pcoeff", 0.0), icoeff=kwargs.pop("icoeff", 1.0))
    if kwargs:
        raise ValueError(f"integrator {name!r}: unknown options {sorted(kwargs)}")
    return Diffrax(solver=solvers[name](), controller=controller)
