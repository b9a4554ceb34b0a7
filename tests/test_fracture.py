"""Weibull flaws, flaw activation (discrete and smooth), crack growth in a pulled bar,
and gradients through the smooth relaxation against finite differences."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph.solids import fracture, tensor
from jaxsph.sph import neighbors
from jaxsph.sph.equations import TimeStepCriteria
from jaxsph.sph.integrate import make_stepper, PredictorCorrector
from jaxsph.materials.library import MaterialSet, elastic_solid, library
from jaxsph.sph.engine import OK, FixedSteps
from jaxsph.sph.simulate import simulate
from jaxsph.solids.solid import Solid
from jaxsph.verify import bar


def fixed_steps(model, spec, state, nlist, n_steps):
    """``n_steps`` predictor-corrector steps of the engine's differentiable policy: (state, t, bad)."""
    pc = PredictorCorrector()
    s, _, _, st = FixedSteps(n_steps=n_steps).advance(model, pc, spec, state, nlist, pc.init(model, state, nlist),
                                                       0.0, jnp.inf, 0)
    return s, st.t, st.code != OK


# -- the flaw generator ----------------------------------------------------------------------
def test_flaw_deal_follows_benz_asphaug_and_the_weibull_law():
    n, k, m = 2000, 1e20, 8.0
    vol = np.full(n, 1e-3)
    V = vol.sum()
    log_rank, count = fracture.weibull_flaws(jax.random.PRNGKey(42), vol, max_flaws=40)
    n_f = fracture.default_flaw_count(n)
    assert n_f == int(np.floor(n * np.log(n)))
    assert np.all(count >= 1) and np.all(count <= 40)
    assert n_f <= count.sum() <= n_f + n  # N ln N dealt, plus one each for particles left without
    eps = np.asarray(fracture.activation_thresholds(jnp.asarray(log_rank), k, m))
    finite = np.isfinite(eps)
    assert finite.sum() == count.sum()
    # each particle's set is sorted, padding after its flaws
    assert np.all(np.diff(np.where(finite, eps, 1e300), axis=1) >= 0)
    # the pooled thresholds are exactly eps_j = (j / (k V))^(1/m), j = 1, 2, ...: n(eps) = k eps^m per m^3
    pooled = np.sort(eps[finite])
    np.testing.assert_allclose(pooled, (np.arange(1, pooled.size + 1) / (k * V)) ** (1 / m), rtol=1e-12)
    # weakest flaw per particle: P(eps_min <= e) = 1 - (1 - 1/N)^floor(k V e^m) (uniform deal);
    # Kolmogorov-Smirnov against it, critical value at the 1 % level 1.63 / sqrt(N)
    emin = np.sort(eps[:, 0])
    cdf = 1.0 - (1.0 - 1.0 / n) ** np.floor(k * V * emin**m + 1e-9)
    ecdf_hi = np.arange(1, n + 1) / n
    ecdf_lo = np.arange(0, n) / n
    ks = max(np.max(np.abs(ecdf_hi - cdf)), np.max(np.abs(cdf - ecdf_lo)))
    assert ks < 1.63 / np.sqrt(n), ks
    # flaws per particle: mean ln N (Poisson), as BA's N ln N deal gives
    assert np.mean(count) == pytest.approx(np.log(n), rel=0.02)


def test_flaws_depend_only_on_the_key():
    vol = np.full(300, 2.0)
    a = fracture.weibull_flaws(jax.random.PRNGKey(1), vol)
    b = fracture.weibull_flaws(jax.random.PRNGKey(1), vol)
    c = fracture.weibull_flaws(jax.random.PRNGKey(2), vol)
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[1], c[1])


def test_flaw_cap_too_small_is_an_error_naming_it():
    with pytest.raises(ValueError, match="max_flaws = 2 is too small"):
        fracture.weibull_flaws(jax.random.PRNGKey(0), np.ones(100), max_flaws=2)


def test_library_weibull_k_is_per_cubic_metre():
    # BA99 basalt: 4e29 cm^-3 = 4e35 m^-3; the cm^-3 slip would show as 4e29
    assert library()["basalt"]["fracture"]["weibull_k"] == pytest.approx(4e35)


# -- activation --------------------------------------------------------------------------------
def test_smooth_activation_converges_to_the_discrete_count():
    rng = np.random.default_rng(0)
    lr, cnt = fracture.weibull_flaws(jax.random.PRNGKey(3), np.ones(500))
    k, m = 1e25, 9.0
    thr = np.asarray(fracture.activation_thresholds(jnp.asarray(lr), k, m))
    lo, hi = np.nanmin(thr[np.isfinite(thr)]), np.max(thr[np.isfinite(thr)])
    strain = jnp.asarray(rng.uniform(0.5 * lo, 1.2 * hi, 500))
    exact = np.asarray(fracture.active_flaws(strain, jnp.asarray(lr), jnp.asarray(cnt), k, m))
    ref = np.sum((thr < np.asarray(strain)[:, None]) & np.isfinite(thr), axis=1)
    np.testing.assert_array_equal(exact, ref)
    # strains farther than 2e-4 (relative) from every threshold of their particle
    far = np.all(~np.isfinite(thr) | (np.abs(np.log(np.asarray(strain))[:, None] - np.log(thr)) > 2e-4), axis=1)
    assert far.sum() > 400
    errs = []
    for w in (1e-1, 1e-2, 1e-3, 1e-5):
        smooth = np.asarray(fracture.active_flaws(strain, jnp.asarray(lr), jnp.asarray(cnt), k, m, width=w))
        errs.append(np.max(np.abs(smooth - exact)[far]))
    assert np.all(np.diff(errs) <= 0) and errs[0] > 0.5
    # a sigmoid 20 widths from its centre is 2e-9: the narrowest relaxation is the step function there
    assert errs[-1] < 1e-6


# -- crack growth in a bar -----------------------------------------------------------------------
BAR_K, BAR_MU = bar.K, bar.MU


def bar_setup(edot=1e-3, width=None, nx=24, ny=6):
    return bar.setup(edot, width, nx, ny)


def test_pulled_bar_damages_after_its_weakest_flaws_and_damage_never_heals():
    model, st, mat = bar_setup()
    eps_min = float(jnp.min(fracture.activation_thresholds(st.flaw_log_rank, 1e18 / st.n, 6.0)))
    rec = []

    def out(t, step, s, nl):
        f = model.snapshot_fields(s, nl)
        D = np.asarray(s.D)
        sig = model.stress(s, f["p"])
        rec.append((t, D, np.asarray(f["local_strain"]), np.asarray(s.n_active), np.asarray(tensor.largest_eigenvalue(sig))))

    simulate(model, make_stepper("predictor_corrector"), st, 8.0, output_times=np.arange(0, 8.01, 0.5), on_output=out,
             progress=False)
    max_strain = 0.0
    prev = np.zeros(st.n)
    for t, D, strain, n_act, smax in rec:
        max_strain = max(max_strain, float(strain.max()))
        if max_strain < eps_min:
            assert np.all(D == 0), t  # no damage before any strain passed the weakest threshold
        assert np.all(n_act[D > 0] >= 1)  # every damaged particle had an active flaw
        assert np.all(D >= prev - 1e-15), t  # D never decreases
        prev = D
    D, smax = rec[-1][1], rec[-1][4]
    assert np.sum(D >= 1.0) > 10  # the bar has broken somewhere
    full = D >= 1.0
    assert np.all(smax[full] <= 1e-12)  # fully damaged material carries no tension
    assert rec[0][0] == 0.0 and np.all(rec[0][1] == 0)


# -- gradients through the smooth relaxation ------------------------------------------------------
@pytest.mark.slow  # 56 s in CI; test_gradients.py keeps a finite-difference check of a run in the default run
def test_gradients_wrt_weibull_k_m_shear_modulus_and_yield_agree_with_finite_differences():
    nx, ny = 8, 3
    _, st, _ = bar_setup(nx=nx, ny=ny)
    n = st.n
    spec, nl = neighbors.allocate(Solid(MaterialSet((elastic_solid(1.0, 1.0),))).space, st.x, st.h, st.active,
                                  skin_fraction=0.3)

    @jax.jit
    def objective(p):
        log_k, m, mu, Y = p
        mat = elastic_solid(BAR_K, mu, 1.0, yield_stress=Y, weibull_k=jnp.exp(log_k), weibull_m=m)
        model = Solid(MaterialSet((mat,)), fracture=fracture.GradyKipp(width=0.1), smoothing="fixed",
                      timestep=TimeStepCriteria(courant=1e6, acceleration=None, damage=None, dt_max=0.05))
        s, t, bad = fixed_steps(model, spec, st, nl, 40)
        return jnp.sum(s.damage) + 1e4 * jnp.sum(s.S**2), bad

    p0 = jnp.asarray([np.log(1e18 / n), 6.0, BAR_MU, 1.2e-3])
    (val, bad), g = jax.value_and_grad(objective, has_aux=True)(p0)
    assert not bool(bad)
    g = np.asarray(g)
    for i, name in enumerate(("log k", "m", "mu", "Y")):
        e = 1e-6 * max(1.0, abs(float(p0[i])))
        dp = jnp.zeros(4).at[i].set(e)
        fd = (float(objective(p0 + dp)[0]) - float(objective(p0 - dp)[0])) / (2 * e)
        assert g[i] != 0.0, name
        assert g[i] == pytest.approx(fd, rel=1e-4), name


@pytest.mark.slow  # 38 s in CI
def test_discrete_damage_is_the_zero_width_limit_of_the_smooth_one():
    """Measured while writing this test (12x4x4 bar, 56 steps): max |D_w - D| =
    0.064, 0.053, 0.051, 0.073 for w = 1e-2 .. 1e-5 (a strain passing within
    w of a threshold shifts that activation by part of a step), 5e-8 at 1e-6,
    0 at 1e-8; the mean damage agreed to 0.2 % at every w."""
    finals = {}
    for w in (None, 1e-2, 1e-6, 1e-8):
        model, st, _ = bar_setup(width=w, nx=12, ny=4)
        fin, _ = simulate(model, make_stepper("predictor_corrector"), st, 4.0, progress=False)
        finals[w] = np.asarray(fin.D)
    ref = finals[None]
    assert ref.max() > 0.05
    assert np.mean(finals[1e-2]) == pytest.approx(np.mean(ref), rel=0.01)
    assert np.max(np.abs(finals[1e-6] - ref)) < 1e-5
    assert np.max(np.abs(finals[1e-8] - ref)) < 1e-10


def test_published_weibull_sets_are_selectable_by_name():
    from jaxsph.materials.library import material

    assert material("basalt", fracture={"set": "ba94_nakamura"}).fracture == {"weibull_k": 5e34, "weibull_m": 8.5}
    assert material("basalt").fracture == {"weibull_k": 4e35, "weibull_m": 9.0}
    with pytest.raises(ValueError, match="fracture.set = 'cgs'"):
        material("basalt", fracture={"set": "cgs"})


def test_continuum_grady_kipp_rate_is_the_seed_formula():
    gk = fracture.GradyKipp(rate="continuum")
    c_g, h, k, m, eps = 1800.0, 10.0, 4e35, 9.0, 2e-4
    alpha = 8 * np.pi * c_g**3 * k / ((m + 1) * (m + 2) * (m + 3))
    expect = ((c_g / (2 * h)) ** 3 + ((m + 3) / 3 * alpha ** (1 / 3) * eps ** (m / 3)) ** 3) ** (1 / 3)
    got = gk.damage_rate(jnp.asarray(3.0), jnp.asarray(eps), jnp.asarray(0.2), c_g, h, k, m)
    assert float(got) == pytest.approx(expect, rel=1e-12)
    # inactive until the particle's weakest flaw is
    assert float(gk.damage_rate(jnp.asarray(0.0), jnp.asarray(eps), jnp.asarray(0.0), c_g, h, k, m)) == 0.0
    # the flaw-count rule: n_act c_g / R_s with R_s = 2h (the kernel support)
    fl = fracture.GradyKipp()
    assert float(fl.damage_rate(jnp.asarray(3.0), jnp.asarray(eps), jnp.asarray(0.2), c_g, h, k, m)) == \
        pytest.approx(3 * c_g / (2 * h))


def test_flaw_count_maximum_includes_the_predicted_state():
    # The predictor-corrector's damage rate for the corrector comes from the predicted state; the cap
    # D <= n_max / n_flaws must therefore include that state's active-flaw count. Before the fix, n_active
    # was the maximum over corrected states only and fell below the predicted count in 14 of 400 steps of
    # this faster pull (edot = 3e-3); now n_active >= n_act(predicted) in every step, exactly.
    model, st, _ = bar_setup(edot=3e-3)
    _, nl = neighbors.allocate(model.space, st.x, st.h, st.active, skin_fraction=0.3)
    pc = make_stepper("predictor_corrector")
    carry = pc.init(model, st, nl)
    step = jax.jit(lambda s, c: pc.step(model, s, nl, c, jnp.inf))
    worst = -np.inf
    for _ in range(400):
        st, carry, _, _ = step(st, carry)
        worst = max(worst, float(jnp.max(carry[1]["n_act"] - st.n_active)))
    assert worst <= 0.0, worst
    assert float(jnp.mean(st.damage**3)) > 0.5  # the bar did break: the check saw growing damage


# -- the damage integrated over a step with the flaw count (fracture.integration) ------------------
@pytest.mark.parametrize("p", [1.0, 1.0 / 3.0])
def test_mean_flaw_count_is_the_time_average_of_the_count_on_a_linear_strain(p):
    # against the count sampled at M midpoints of the step: a midpoint sum of a step function errs by
    # < 1/M per activation, and the weights k^p - (k-1)^p are <= 1 for p <= 1, so |error| < F/M
    rng = np.random.default_rng(3)
    n, F, k, m, M = 300, 12, 1e30, 9.0, 4000
    log_rank = np.sort(rng.uniform(np.log(k) + m * np.log(2e-4), np.log(k) + m * np.log(3e-3), (n, F)), axis=1)
    count = rng.integers(0, F + 1, n)
    log_rank[np.arange(F)[None, :] >= count[:, None]] = np.inf
    e0, e1 = rng.uniform(-1e-3, 3e-3, n), rng.uniform(-1e-3, 3e-3, n)
    e1[:20] = e0[:20]  # no change over the step: the count at that strain
    got = np.asarray(fracture.mean_flaw_count(jnp.asarray(e0), jnp.asarray(e1), jnp.asarray(log_rank),
                                              jnp.asarray(count), k, m, p))
    t = (np.arange(M) + 0.5) / M
    eps = e0[:, None] + (e1 - e0)[:, None] * t[None, :]
    thresholds = np.exp((log_rank - np.log(k)) / m)
    sampled = np.mean(np.sum(eps[:, :, None] > thresholds[:, None, :], axis=2) ** p, axis=1)
    assert np.max(np.abs(got - sampled)) < F / M
    at_e0 = np.asarray(fracture.active_flaws(jnp.asarray(e0[:20]), jnp.asarray(log_rank[:20]), jnp.asarray(count[:20]),
                                             k, m)) ** p
    np.testing.assert_allclose(got[:20], at_e0, rtol=1e-12, atol=0)
    assert np.sum(got > 0) > n // 3  # the strains did cross thresholds
    # piecewise linear in the thresholds, so it has a gradient in the Weibull parameters; padding
    # slots must not make it NaN
    grad = jax.grad(lambda kk, mm: jnp.sum(fracture.mean_flaw_count(jnp.asarray(e0), jnp.asarray(e1),
                                                                     jnp.asarray(log_rank), jnp.asarray(count),
                                                                     kk, mm, p)), argnums=(0, 1))(k, m)
    assert all(np.isfinite(float(g)) for g in grad) and float(grad[1]) != 0.0


def _bar_damage(integration, factor, floor, times, edot=3e-3):
    model, st, _ = bar_setup(edot=edot)
    model = dataclasses.replace(model, fracture=dataclasses.replace(model.fracture, integration=integration),
                                timestep=dataclasses.replace(model.timestep, damage=factor, damage_min=floor))
    rec = {}
    _, info = simulate(model, make_stepper("predictor_corrector"), st, times[-1], output_times=times, progress=False,
                       on_output=lambda t, step, s, nl: rec.__setitem__(round(t, 9), np.asarray(s.damage) ** 3))
    return rec, info["steps"]


@pytest.mark.slow  # 104 s beside another job; the default set checks the count's average itself (above)
def test_activation_integration_follows_the_converged_fracture_history_closer():
    # The pulled bar (edot = 3e-3: cracks from t ~ 1, mean D 0.17 at 1.5 and 0.61 at 2.0), damage
    # step rule (0.7, 0.01) against the same run at (0.1, 0.002).  The two integrations converge to
    # one history at a tight rule (measured at (0.05, 0.002): <|dD|> <= 1e-4); at the default rule
    # the flaw count followed through the step errs ~4x less than the trapezoid at mid-fracture
    # (measured against (0.05, 0.002): 0.0006 / 0.0027 against 0.0026 / 0.0104 at t = 1.5 / 2.0,
    # BENCHMARKS.md): asserted at half, the tight runs' agreement at a tenth of the trapezoid's error.
    times = [1.5, 2.0]
    ref, ref_steps = _bar_damage("activation", 0.1, 0.002, times)
    ref_trap, _ = _bar_damage("trapezoid", 0.1, 0.002, times)
    act, act_steps = _bar_damage("activation", 0.7, 0.01, times)
    trap, _ = _bar_damage("trapezoid", 0.7, 0.01, times)
    err = lambda a, t: float(np.mean(np.abs(a[t] - ref[t])))
    assert np.mean(ref[2.0]) > 0.3  # the bar is mid-fracture
    assert ref_steps > 3 * act_steps
    for t in times:
        assert err(ref_trap, t) < 0.1 * err(trap, t), t
        assert err(act, t) < 0.5 * err(trap, t), (t, err(act, t), err(trap, t))


def test_activation_integration_needs_the_discrete_flaw_count():
    with pytest.raises(ValueError, match="fracture.integration = 'activation'"):
        fracture.GradyKipp(integration="activation", width=0.1)
    with pytest.raises(ValueError, match="fracture.integration = 'exact'"):
        fracture.GradyKipp(integration="exact")


# -- the nonlocal activation strain (Solid.strain_average_passes) ---------------------------------
def _dense_average(model, s, q, weight=None):
    """The Shepard kernel average over all pairs, O(N^2), self term included, each particle
    j weighted by ``weight[j]`` (1 where None)."""
    x, h = np.asarray(s.x), np.asarray(s.h)
    r = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=-1)
    hij = 0.5 * (h[:, None] + h[None, :])
    W = np.array(model.kernel.w(jnp.asarray(r), jnp.asarray(hij)))
    np.fill_diagonal(W, np.asarray(model.kernel.w(jnp.zeros_like(s.h), s.h)))
    wv = W * (np.asarray(s.m) / np.asarray(s.rho))[None, :]
    if weight is not None:
        wv = wv * np.asarray(weight)[None, :]
    return wv @ q / wv.sum(axis=1)


def test_the_averaged_activation_strain_is_the_kernel_average_and_the_rhs_fuses_its_first_pass():
    import dataclasses
    base, st, _ = bar_setup(nx=8, ny=4)
    # a stretched, sheared bar: a traceless symmetric S that varies across the kernel
    a, b = 1e-3 * (1.0 + st.x[:, 1] ** 2), 3e-4 * st.x[:, 2]
    z = jnp.zeros_like(a)
    S = jnp.stack([jnp.stack([a, b, z], -1), jnp.stack([b, -a / 2, z], -1), jnp.stack([z, z, -a / 2], -1)], -2)
    st = dataclasses.replace(st, S=S)
    _, nl = neighbors.allocate(base.space, st.x, st.h, st.active)
    rho = st.rho
    p, _ = base.materials.pressure_and_sound_speed(st.material, st.rho, st.u)
    prm = base.params(st)
    local = fracture.local_strain(base.stress(st, p), base.damage_of(st), prm["young"])
    assert float(jnp.std(local)) > 0.1 * float(jnp.mean(jnp.abs(local)))
    # K = 0 (the default): the local strain itself, and the RHS's pair pass has no extra term
    np.testing.assert_array_equal(base.activation_strain(st, nl, rho, local), local)
    assert len(base.pair_terms().terms) == 3
    want = np.asarray(local)
    for K in (1, 2):
        model = dataclasses.replace(base, strain_average_passes=K, strain_average="signed")
        want = _dense_average(model, st, want)
        got = np.asarray(model.activation_strain(st, nl, rho, local))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-18)
        # the RHS averages the same strain, its first pass inside the fused force loop
        _, aux = model.rhs(st, nl)
        np.testing.assert_allclose(np.asarray(aux["activation_strain"]), want, rtol=1e-12, atol=1e-18)
        # exact for a constant strain; smoothing shrinks the spread
        const = model.activation_strain(st, nl, rho, jnp.full_like(local, 2e-3))
        np.testing.assert_allclose(np.asarray(const), 2e-3, rtol=1e-13)
        assert np.std(got) < np.std(np.asarray(local))
    # differentiable: the reverse-mode gradient of a weighted sum is the transposed average
    model = dataclasses.replace(base, strain_average_passes=1, strain_average="signed")
    c = jnp.asarray(np.random.default_rng(3).normal(size=st.n))
    g = jax.grad(lambda q: jnp.sum(c * model.activation_strain(st, nl, rho, q)))(local)
    eye = np.eye(st.n)
    A = np.stack([_dense_average(model, st, e) for e in eye], axis=1)
    np.testing.assert_allclose(np.asarray(g), A.T @ np.asarray(c), rtol=1e-10, atol=1e-14)


def test_the_equivalent_average_takes_the_tensile_strain_of_the_intact_material():
    """``strain_average = "equivalent"`` (the default): the average of max(eps, 0) with each
    neighbour weighted by its intact fraction 1 - D, so compressed neighbours do not cancel
    tensile ones and cracks carry no strain; "positive" drops the weights."""
    import dataclasses
    base, st, _ = bar_setup(nx=8, ny=4)
    a, b = 1e-4 * (1.0 + st.x[:, 1] ** 2), 3e-5 * st.x[:, 2]
    z = jnp.zeros_like(a)
    S = jnp.stack([jnp.stack([a, b, z], -1), jnp.stack([b, -a / 2, z], -1), jnp.stack([z, z, -a / 2], -1)], -2)
    rng = np.random.default_rng(5)
    d = jnp.asarray(rng.uniform(0.0, 1.0, st.n) ** 2)
    d = d.at[: st.n // 8].set(1.0)  # some fully damaged particles
    # compressed on one side (negative strain there), stretched on the other
    rho = st.rho * (1.0 + 1e-2 * jnp.tanh((st.x[:, 0] - jnp.mean(st.x[:, 0])) / jnp.std(st.x[:, 0])))
    st = dataclasses.replace(st, S=S, damage=d, rho=rho)
    _, nl = neighbors.allocate(base.space, st.x, st.h, st.active)
    p, _ = base.materials.pressure_and_sound_speed(st.material, st.rho, st.u)
    prm = base.params(st)
    local = fracture.local_strain(base.stress(st, p), base.damage_of(st), prm["young"])
    assert float(jnp.min(local)) < 0.0 < float(jnp.max(local))
    intact = 1.0 - np.asarray(base.damage_of(st))
    got_of = {}
    for kind, weight in (("equivalent", intact), ("positive", None)):
        model = dataclasses.replace(base, strain_average_passes=1, strain_average=kind)
        want = _dense_average(model, st, np.maximum(np.asarray(local), 0.0), weight)
        got = np.asarray(model.activation_strain(st, nl, st.rho, local))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-18)
        _, aux = model.rhs(st, nl)
        np.testing.assert_allclose(np.asarray(aux["activation_strain"]), want, rtol=1e-12, atol=1e-18)
        assert np.all(got >= 0.0)
        got_of[kind] = got
        # a second pass averages the first with the same weights
        twice = dataclasses.replace(model, strain_average_passes=2)
        np.testing.assert_allclose(np.asarray(twice.activation_strain(st, nl, st.rho, local)),
                                   _dense_average(model, st, want, weight), rtol=1e-12, atol=1e-18)
    # the weights matter: fully damaged neighbours are left out of the equivalent average
    gap = np.max(np.abs(got_of["positive"] - got_of["equivalent"]))
    assert gap > 0.1 * np.max(got_of["equivalent"]), gap
    with pytest.raises(ValueError, match=r"strain_average = 'mean': must be"):
        dataclasses.replace(base, strain_average="mean")


def test_strain_average_passes_must_be_a_count():
    model, _, _ = bar_setup(nx=4, ny=2)
    import dataclasses
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match=rf"strain_average_passes = {bad!r}: must be an integer >= 0"):
            dataclasses.replace(model, strain_average_passes=bad)
