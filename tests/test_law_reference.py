"""The smoothed-gradient estimator and the published-law reference (LS2012 over BA99's Q*_D)."""

import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph.fit import calibrate, estimators, law_reference
from jaxsph.post import energetics
from jaxsph.impact.config import ConfigError

HERE = os.path.dirname(os.path.abspath(__file__))
RUN = os.path.join(HERE, "..", "calibration", "strength-10m.toml")


def test_directions_are_orthogonal_with_gaussian_length():
    for d, n in ((1, 1), (3, 3), (3, 7)):
        u = np.asarray(estimators.directions(jax.random.key(1), d, n))
        assert u.shape == (n, d)
        np.testing.assert_allclose(np.linalg.norm(u, axis=1), math.sqrt(d), rtol=1e-12)
        block = u[:min(n, d)]
        np.testing.assert_allclose(block @ block.T, d * np.eye(len(block)), atol=1e-12)


def test_estimate_is_exact_for_a_quadratic():
    # with n = d orthogonal directions the antithetic estimate of a quadratic's gradient is exact
    A = jnp.asarray([[3.0, 0.5, 0.0], [0.5, 2.0, -0.3], [0.0, -0.3, 1.0]])
    b = jnp.asarray([0.1, -0.2, 0.4])
    f = lambda th: (0.5 * th @ A @ th + b @ th, None)
    th = jnp.asarray([0.3, -1.2, 2.0])
    for seed in range(3):
        (val, _), g, _ = estimators.value_and_grad(f, 0.37, 3)(th, jax.random.key(seed))
        np.testing.assert_allclose(g, A @ th + b, rtol=1e-12, atol=1e-13)
        assert float(val) == pytest.approx(float(f(th)[0]), rel=1e-14)


def test_smoothed_gradient_sees_the_trend_under_a_ripple():
    # a smooth bowl plus a small fast ripple, the shape of a chaotic loss: reverse mode returns the
    # ripple's slope (amplitude x frequency = 10 per component), the smoothed estimate the bowl's.
    # The bowl is quadratic, so its part of the estimate is exact; the ripple R changes by at most
    # 2 x 1e-3 x d = 4e-3 between two points, so each direction adds at most 4e-3 / (2 sigma) = 1e-2
    # times u_i (components <= sqrt 2), averaged over n = 2: a bound of 1.42e-2 per component.
    f = lambda th: (jnp.sum(th**2) + 1e-3 * jnp.sum(jnp.sin(1e4 * th)), None)
    th = jnp.asarray([0.5, -0.25])
    ad = jax.grad(lambda t: f(t)[0])(th)
    assert float(jnp.max(jnp.abs(ad - 2 * th))) > 1.0
    for seed in range(5):
        _, g, _ = estimators.value_and_grad(f, 0.2, 2)(th, jax.random.key(seed))
        np.testing.assert_allclose(g, 2 * th, atol=1.42e-2)


def test_gradient_check_agrees_on_a_bowl_and_flags_a_ripple():
    # the bowl is quadratic: the central difference equals g.u to round-off.  Under the ripple reverse
    # mode's g is the ripple's slope (here (2.5, 7.2) against the bowl's (0.93, -0.35)) and the difference
    # sees the bowl's: one random direction flags it unless u happens to be nearly orthogonal to the
    # ripple's slope, so a single check can miss (one of these eight keys does: 0.36) and the fit
    # repeats it every check_every iterations
    bowl = lambda th: (jnp.sum(th**2) + 0.3 * th[0] * th[1], None)
    rough = lambda th: (bowl(th)[0] + 1e-3 * jnp.sum(jnp.sin(1e4 * th)), None)
    th = jnp.asarray([0.5, -0.25])
    flagged = 0
    for seed in range(8):
        key = jax.random.key(seed)
        g = jax.grad(lambda t: bowl(t)[0])(th)
        ad, fd, (vals, _) = estimators.directional_check(bowl, 0.2)(th, g, key)
        assert vals.shape == (2,) and estimators.disagreement(float(ad), float(fd)) < 1e-12
        g = jax.grad(lambda t: rough(t)[0])(th)
        ad, fd, _ = estimators.directional_check(rough, 0.2)(th, g, key)
        flagged += estimators.disagreement(float(ad), float(fd)) > 0.5
    assert flagged >= 7
    assert estimators.disagreement(0.0, 0.0) == 0.0 and estimators.disagreement(1.0, -1.0) == 2.0
    with pytest.raises(ValueError, match="sigma"):
        estimators.directional_check(bowl, -0.1)


def test_bad_estimator_input():
    with pytest.raises(ValueError, match="sigma"):
        estimators.value_and_grad(lambda t: (t.sum(), None), 0.0, 1)
    with pytest.raises(ValueError, match="n >= 1"):
        estimators.directions(jax.random.key(0), 2, 0)


def _raw():
    import tomllib

    with open(RUN, "rb") as f:
        return tomllib.load(f)


def test_qstar_and_member_radii():
    raw = _raw()
    qs, src = law_reference.qstar(raw)
    # BA99 basalt 5 km/s by hand, R = 1e3 cm, rho = 2.7 g/cm^3, erg/g -> J/kg
    assert qs == pytest.approx(1e-4 * (9e7 * 1e3**-0.36 + 0.5 * 2.7 * 1e3**1.36), rel=1e-12)
    assert "5 km/s" in src and "verified" in src
    for q in (0.5, 1.0, 1.5):
        mraw, r_p = law_reference.member_config(raw, q)
        assert mraw["bodies"][1]["radius"] == r_p and raw["bodies"][1]["radius"] == 0.3915  # input untouched
        vol = lambda r: 4.0 / 3.0 * math.pi * r**3
        Q = energetics.specific_energy(2700 * vol(r_p), 2700 * vol(10.0), 5000.0)
        assert Q / qs == pytest.approx(q, rel=1e-12)


def test_law_reference_bad_input():
    raw = _raw()
    with pytest.raises(ConfigError, match="positive number"):
        law_reference.member_config(raw, -1.0)
    raw["bodies"][0]["shape"] = "ellipsoid"
    with pytest.raises(ConfigError, match="spherical bodies"):
        law_reference.qstar(raw)
    with pytest.raises(ConfigError, match="choose one of"):
        law_reference.make_loss([], None, "largest_mass", None)


LAW = """
[calibration]
run = "{run}"
particles = 100
end_time = 0.01
optimizer = "adam"
gradient = "smoothed"
sigma = 0.3
iterations = 2
learning_rate = 0.3

[calibration.parameters.weibull_k]
start = 4e35
lower = 1e30
upper = 1e40

[calibration.reference]
kind = "law"
law = "ls2012"
q_ratios = [0.5, 1.5]
observable = "largest_intact"
"""


@pytest.mark.parametrize("edit, match", [
    (("optimizer = \"adam\"", "optimizer = \"lbfgs\""), "line search needs exact values"),
    (("q_ratios = [0.5, 1.5]", "q_ratios = []"), r"q_ratios = \[\]: give a non-empty list"),
    (("q_ratios = [0.5, 1.5]", "q_ratios = [0.5, -1.0]"), r"q_ratios = \[0.5, -1.0\]"),
    (("law = \"ls2012\"", "law = \"ls2013\""), r"calibration.reference.law = 'ls2013'"),
    (("observable = \"largest_intact\"", "observable = \"biggest\""), "calibration.reference.observable"),
    (("gradient = \"smoothed\"", "gradient = \"fd\""), "calibration.gradient"),
    (("sigma = 0.3", "sigma = 0"), "calibration.sigma = 0"),
    (("[calibration.reference]", "[calibration.objective]\nsfd = 1.0\n\n[calibration.reference]"),
     "calibration.objective: not used with reference.kind"),
    (("q_ratios = [0.5, 1.5]", "q_ratios = [0.5, 1.5, 0.5]"), "the values must be distinct"),
    (("kind = \"law\"", "kind = \"law\"\ntruth = { weibull_k = 1e35 }"),
     "calibration.reference.truth: belongs to kind = \"twin\""),
    (("kind = \"law\"", "kind = \"twin\"\ntruth = { weibull_k = 1e35 }"),
     "calibration.reference.law: belongs to kind = \"law\""),
    (("gradient = \"smoothed\"", "gradient = \"autodiff\""), "calibration.sigma: only used by the smoothed"),
    (("gradient = \"smoothed\"", "gradient = \"smoothed\"\ncheck_tolerance = 0.3"),
     "calibration.check_tolerance: not used with gradient = \"smoothed\""),
])
def test_law_config_errors_name_the_key(edit, match):
    with pytest.raises(ConfigError, match=match):
        calibrate.loads(LAW.format(run=RUN).replace(*edit))


@pytest.mark.slow
def test_law_fit_end_to_end(tmp_path):
    """Two Adam iterations of the LS2012 fit at 100 particles: the outputs a user reads exist and are
    consistent (the fit itself is measured in README, not here: ~20 min)."""
    cfg = calibrate.loads(LAW.format(run=RUN))
    out = str(tmp_path / "fit")
    res = calibrate.calibrate(cfg, LAW.format(run=RUN), out, progress=False)
    rows = calibrate._read_rows(os.path.join(out, "trajectory.csv"))
    assert len(rows) == 2 and all(math.isfinite(r["loss"]) for r in rows)
    for r in rows:
        f = [r["largest_intact_q0.5"], r["largest_intact_q1.5"]]
        assert all(0 <= v <= 1 for v in f)
        mis = ((f[0] - 0.75) ** 2 + (f[1] - 0.25) ** 2) / 2  # the loss is the mean squared misfit to LS2012
        assert r["loss"] == pytest.approx(mis, rel=1e-9)
    # Adam's first step in ln k: bias-corrected moments of one gradient give -lr g / (|g| + eps),
    # a step of the learning rate against the gradient's sign (|g| ~ 3e-4 here, so eps = 1e-8 shortens
    # it by ~3e-5; 1e-4 leaves room for optax's arithmetic, the sign is what is asserted)
    step = math.log(rows[1]["weibull_k"] / 4e35)
    g = rows[0]["grad_weibull_k"]
    assert g != 0
    assert step == pytest.approx(-0.3 * math.copysign(1.0, g), rel=1e-4)
    with open(os.path.join(out, "result.json")) as f:
        result = json.load(f)
    assert result["published"]["weibull_k"]["value"] == 4e35
    assert result["published"]["weibull_k"]["sets"]["ba94_nakamura"] == 5e34
    assert [round(r["q"], 6) for r in result["law"]] == [0.5, 1.5]
    assert [r["law"] for r in result["law"]] == pytest.approx([0.75, 0.25])
    assert [e["particles"] for e in result["experiment"]] == [result["experiment"][0]["particles"]] * 2
    for name in ("law_reference.csv", "fit.png", "loss.png", "parameters.png", "checkpoint.eqx"):
        assert os.path.exists(os.path.join(out, name)), name
    assert res["params"]["weibull_k"] == pytest.approx(min(rows, key=lambda r: r["loss"])["weibull_k"])
