"""One step loop, two policies (``jaxsph.sph.engine``), one driver, one grow-and-retry helper.

What would break if the production run and the differentiable experiment drifted apart again:
the two policies must take the same steps where neither has to reject or redo one; the driver
must run either policy and re-allocate when a capacity overflows mid-run (the fixed-capacity
policy freezing at its last good state, as the adaptive one stops there); and the experiment
must step with the integrator its config names.
"""

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import lattice
from jaxsph.capacity import grow_until_fits
from jaxsph.impact import config
from jaxsph.materials.library import MaterialSet, gas
from jaxsph.space import Space
from jaxsph.sph import neighbors
from jaxsph.sph.engine import OK, OVERFLOW, Adaptive, FixedSteps
from jaxsph.sph.equations import Hydro, TimeStepCriteria
from jaxsph.sph.integrate import Leapfrog, PredictorCorrector
from jaxsph.sph.simulate import member, simulate, stack_members
from jaxsph.state import make_state
from test_integrate import sound_waves as periodic_sound_waves


def sound_waves():
    """test_integrate's periodic box of sound waves, with its gas model."""
    st, space = periodic_sound_waves()
    return st, Hydro(MaterialSet((gas(5 / 3),)), space=space, timestep=TimeStepCriteria(courant=0.2))


def test_the_two_policies_take_the_same_steps():
    # Where no step goes stale, the adaptive policy never rejects and the fixed one never redoes:
    # both take the model's own step sizes, so they agree to round-off (the lists they rebuild
    # may order neighbours differently: sums in another order, 1e-13 relative measured).
    st, model = sound_waves()
    pc = PredictorCorrector()
    a, ia = simulate(model, pc, st, 0.2, progress=False)
    f, fi = simulate(model, pc, st, 0.2, progress=False, policy=FixedSteps(n_steps=500))
    assert ia["steps"] == fi["steps"] > 10
    for name in ("x", "v", "rho", "u", "h"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(f, name))
        assert np.max(np.abs(x - y)) <= 1e-10 * max(1.0, np.max(np.abs(x))), name


def test_driver_and_experiment_run_the_same_fixed_policy_bit_for_bit():
    st, model = sound_waves()
    pc = PredictorCorrector()
    policy = FixedSteps(n_steps=400, chunk=20, list_limit=0.5)
    via_driver, info = simulate(model, pc, st, 0.15, progress=False, policy=policy)
    spec, nl = neighbors.allocate(model.space, st.x, st.h, st.active, skin_fraction=0.2, batch_size=model.batch_size)
    assert spec == info["spec"]
    # the driver compiles the first derivative evaluation, so the comparison must too (eager and
    # compiled evaluations differ at round-off: XLA fuses)
    carry = eqx.filter_jit(pc.init)(model, st, nl)
    alone, _, _, status = policy.advance(model, pc, spec, st, nl, carry, 0.0, 0.15, 0)
    assert int(status.code) == OK and float(status.t) == 0.15 and int(status.step) == info["steps"]
    for name in ("x", "v", "rho", "u", "h"):
        assert np.array_equal(np.asarray(getattr(via_driver, name)), np.asarray(getattr(alone, name))), name


def _collapsing_cube(n=6):
    """A cube of gas falling inwards at fixed h: neighbour counts grow ~8x by t = 0.1."""
    dx = 1.0 / n
    x = lattice.cubic_box((0, 0, 0), (1, 1, 1), dx) - 0.5
    v = -5.0 * x
    model = Hydro(MaterialSet((gas(5 / 3),)), space=Space(), smoothing="fixed",
                  timestep=TimeStepCriteria(courant=0.2))
    return make_state(x, v, dx**3, 1.0, 1e-4, 1.3 * dx), model


# the fixed-step policy is slow (~45 s on 2 cores) and the default set keeps to ~15 minutes
@pytest.mark.parametrize("policy", [Adaptive(steps=50), pytest.param(FixedSteps(n_steps=50), marks=pytest.mark.slow)],
                         ids=["adaptive", "fixed"])
def test_driver_reallocates_when_the_list_overflows_mid_run(policy):
    st, model = _collapsing_cube()
    pc = PredictorCorrector()
    spec, nl = neighbors.allocate(model.space, st.x, st.h, st.active, skin_fraction=0.2, batch_size=model.batch_size)
    # on its own, the policy stops at the overflow and keeps the last good state
    s, nl2, _, status = policy.advance(model, pc, spec, st, nl, pc.init(model, st, nl), 0.0, 0.1, 0)
    assert int(status.code) == OVERFLOW and 0.0 < float(status.t) < 0.1
    assert bool(jnp.all(jnp.isfinite(s.x)))
    # the driver re-allocates and goes on to the end
    out, info = simulate(model, pc, st, 0.1, progress=False, policy=policy)
    assert info["reallocations"] >= 1 and info["spec"].max_neighbors > spec.max_neighbors
    r0 = np.linalg.norm(np.asarray(st.x), axis=1).max()
    r1 = np.linalg.norm(np.asarray(out.x), axis=1).max()
    assert 0.3 * r0 < r1 < 0.8 * r0  # it did collapse (free fall at -5 x would give 0.5)


def test_grow_until_fits_grows_then_refuses():
    calls = []

    def run(cap):
        calls.append(cap)
        return cap >= 10

    result, cap, grows = grow_until_fits(run, 2, fits=bool, grow=lambda c, r: 2 * c, limit=5,
                                         fail=lambda r, c, g: RuntimeError(f"{c} after {g}"))
    assert result and cap == 16 and grows == 3 and calls == [2, 4, 8, 16]
    with pytest.raises(RuntimeError, match="8 after 2"):
        grow_until_fits(run, 2, fits=bool, grow=lambda c, r: 2 * c, limit=2,
                        fail=lambda r, c, g: RuntimeError(f"{c} after {g}"))


# slow: 35 s on 2 cores; the default run stays under ~15 minutes, .ci/run runs it
@pytest.mark.slow
def test_experiment_steps_with_the_configs_integrator():
    from jaxsph.fit.experiment import make_experiment

    raw = config.preset("seed-1km", particles=60)
    raw["run"]["integrator"] = "leapfrog"
    exp = make_experiment(config.validate(raw), end_time=0.01)
    assert isinstance(exp.stepper, Leapfrog)
    s, diag = exp.run({})
    assert not bool(diag["bad"]) and not bool(diag["shortened"]) and bool(jnp.all(jnp.isfinite(s.x)))


def test_the_validated_config_is_typed_and_frozen():
    cfg = config.loads(config.preset_text("seed-1km"))
    assert cfg.run.end_time == "auto" and cfg.run.settle.min_crossings == 5.0
    assert cfg.body("projectile").radius == 37.0 and cfg.target == "target"
    assert cfg.bodies[0].position == (0.0, 0.0, 0.0)  # lists become tuples
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.run.seed = 3
    changed = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, seed=3))
    assert changed.run.seed == 3 and cfg.run.seed == 0 and changed != cfg
    # the record's docstring is generated from the schema, with units
    assert "end_time [s]" in config.Run.__doc__ and "speed [m/s]" in config.ImpactConfig.__doc__


@pytest.mark.slow  # three mesh-gravity settling runs: ~3 min on 2 cores
def test_experiment_starts_from_the_runs_settled_target(tmp_path):
    # [run.stabilisation] reaches the experiment: it starts from the target the production run settles
    from jaxsph import io
    from jaxsph.fit.experiment import make_experiment
    from jaxsph.impact import runner

    # the seed's 100 km comparison: hydrostatic bodies under mesh gravity, the target settled first
    raw = config.preset("seed-100km", particles=60)
    raw["run"].update({"end_time": 1e-2, "output_interval": 1e-2, "stabilisation": {"crossings": 0.5}})
    cfg = config.validate(raw)
    runner.run(cfg, config.to_text(raw), str(tmp_path / "run"), progress=False)
    settled, _ = io.read_snapshot(io.snapshots(str(tmp_path / "run"))[0])
    exp = make_experiment(cfg, end_time=1e-2)
    plain = make_experiment(config.validate(dict(raw, run=dict(raw["run"], stabilisation={}))), end_time=1e-2)
    target = ~np.asarray(exp.geometry.is_projectile)
    rho_run, rho_exp = np.asarray(settled.rho)[target], np.asarray(exp.state.rho)[target]
    # the run settles in the centre-of-mass frame, the experiment in the target's: round-off apart
    assert np.max(np.abs(rho_exp - rho_run)) <= 1e-9 * rho_run.max()
    assert np.max(np.abs(np.asarray(plain.state.rho)[target] - rho_run)) > 1e-6 * rho_run.max()  # it settled


def _impact_members(angles, seeds, particles=200):
    """Initial states of the seed-1km impact at ``particles`` and each (angle, seed), with their shared
    model and stepper."""
    from jaxsph.impact import model as impact_model, sweep

    base = config.to_text(config.preset("seed-1km", particles=particles))
    states, models = [], []
    for k, (angle, seed) in enumerate(zip(angles, seeds)):
        text = sweep.member_text(base, sweep.Member(k, angle, 5000.0, seed))
        cfg = config.loads(text)
        p = impact_model.plan(cfg, text)
        state = impact_model.scene_of(cfg, p, dtype=np.float64).state
        states.append(state)
        models.append(impact_model.model_of(cfg, p.materials, float(np.max(np.asarray(state.h)))))
    return states, models[0], impact_model.stepper_of(cfg)


# slow: ~30 s of compilation (both policies, three members); the default set runs Lockstep through
# runner.run_lockstep (tests/test_sweep.py)
@pytest.mark.slow
def test_lockstep_members_take_the_steps_they_take_alone():
    """A batch of members stepped together (``Lockstep``: one list-rebuild decision for the batch,
    members of unequal length masked) takes, member by member, the steps ``Adaptive`` takes alone:
    the same accepted and rejected steps and rebuilds, the same state to round-off (a vmapped
    program may fuse differently; 1e-12 relative is far below any physical difference after
    ~40 steps of the projectile entering the target)."""
    from jaxsph.sph.engine import Lockstep

    states, model, stepper = _impact_members([15.0, 60.0, 45.0], [0, 1, 2])
    specs = [neighbors.allocate(model.space, s.x, s.h, s.active, skin_fraction=0.2, batch_size=model.batch_size)[0]
             for s in states]
    spec = neighbors.covering(model.space, specs)
    lists = [neighbors.build(spec, model.space, s.x, s.h, s.active) for s in states]
    carries = [eqx.filter_jit(stepper.init)(model, s, nl) for s, nl in zip(states, lists)]
    t_end = jnp.asarray([0.1, 0.05, 0.1])  # member 1 stops first and idles while the others go on
    alone = [Adaptive(steps=400).advance(model, stepper, spec, s, nl, c, 0.0, te, 0)
             for s, nl, c, te in zip(states, lists, carries, t_end)]
    state, nlist, carry, status = Lockstep(steps=400).advance(model, stepper, spec, stack_members(states), stack_members(lists),
                                                              stack_members(carries), jnp.zeros(3), t_end, jnp.zeros(3, int))
    steps = [int(a[3].step) for a in alone]
    assert steps[1] < steps[0] and min(steps) > 15
    # the lists were rebuilt and steps rejected, at different steps in different members
    assert min(int(a[3].rebuilds) for a in alone) >= 1 and sum(int(a[3].rejects) for a in alone) >= 3
    for k, (s, nl, c, st) in enumerate(alone):
        mine = member(status, k)
        assert int(st.code) == int(mine.code) == OK
        for f in ("step", "rebuilds", "rejects"):
            assert int(getattr(st, f)) == int(getattr(mine, f)), (k, f)
        assert float(mine.t) == float(st.t) == float(t_end[k])
        got = member(state, k)
        for name in ("x", "v", "rho", "u", "h", "S", "damage"):
            a, b = np.asarray(getattr(s, name)), np.asarray(getattr(got, name))
            assert np.max(np.abs(a - b)) <= 1e-12 * max(1e-300, np.max(np.abs(a))), (k, name)
        assert np.array_equal(np.asarray(nl.idx), np.asarray(member(nlist, k).idx)), k


# slow: ~30 s of compilation (two specs of the batch)
@pytest.mark.slow
def test_simulate_lockstep_grows_too_small_capacities_and_isolates_a_failing_member():
    """simulate_lockstep given capacities too small for the members grows them before the first
    derivative (no step from an overflowed list): the result equals the batch given the right ones.
    A member whose state holds a NaN stops with a non-finite error naming it; the other member's
    run is unchanged."""
    import dataclasses

    from jaxsph.sph.simulate import simulate_lockstep

    states, model, stepper = _impact_members([15.0, 60.0], [0, 1])
    spec = neighbors.covering(model.space, [neighbors.allocate(model.space, s.x, s.h, s.active, skin_fraction=0.2,
                                                               batch_size=model.batch_size)[0] for s in states])
    ref = simulate_lockstep(model, stepper, states, [0.0, 0.0], [0.02, 0.02], spec=spec)
    small = dataclasses.replace(spec, max_neighbors=16)
    got = simulate_lockstep(model, stepper, states, [0.0, 0.0], [0.02, 0.02], spec=small)
    assert got.spec.max_neighbors >= spec.max_neighbors // 2 and got.errors == [None, None]
    assert got.steps == ref.steps and min(ref.steps) > 5
    for a, b in zip(ref.states, got.states):
        for name in ("x", "v", "rho", "u", "S", "damage"):
            x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
            assert np.max(np.abs(x - y)) <= 1e-12 * max(1e-300, np.max(np.abs(x))), name
    bad = dataclasses.replace(states[1], u=states[1].u.at[7].set(jnp.nan))
    res = simulate_lockstep(model, stepper, [states[0], bad], [0.0, 0.0], [0.02, 0.02], spec=spec)
    assert res.errors[0] is None and "non-finite field" in str(res.errors[1])
    assert res.steps[0] == ref.steps[0] and res.steps[1] == 0
    assert np.array_equal(np.asarray(res.states[0].x), np.asarray(ref.states[0].x))


# slow: a fresh process with four host devices compiles both policies (~40 s on 2 cores)
@pytest.mark.slow
def test_lockstep_sharded_over_devices_equals_its_members_alone(tmp_path):
    """The batch's member axis placed over four (host) devices with jax.sharding: every member still
    takes its own steps, and the final states equal the members' runs alone."""
    import json
    import os
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4")
    out = subprocess.run([sys.executable, os.path.join(root, "benchmarks", "bench_lockstep.py"), "--members", "4",
                          "--particles", "200", "--end-time", "0.1", "--shard"], env=env, capture_output=True,
                         text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    row = json.loads(out.stdout.strip().splitlines()[-1])
    assert row["devices"] == 4 and row["steps"] == row["steps_lockstep"] and min(row["steps"]) > 15
    assert row["max_rel_diff"] <= 1e-12
