"""jaxsph qstar: the bisection, the regime rule, trial sizes and bad input (no impact is run here)."""

import math

import pytest

from jaxsph.impact import config
from jaxsph.post import energetics
from jaxsph.materials import library as materials
from jaxsph.fit import qstar


def test_regime_rule_follows_ba99_terms():
    assert qstar.regime("basalt", 10.0, 5000.0)[0] == "strength"
    assert qstar.regime("basalt", 1000.0, 5000.0)[0] == "gravity"
    kind, share = qstar.regime("basalt", 1000.0, 5000.0)
    assert share == pytest.approx(0.8566, abs=1e-3)  # B rho R^b / Q*_D for BA99 basalt, 5 km/s, 1 km


@pytest.mark.parametrize("q", [0.5, 1.0, 2.0])
def test_trial_projectile_gives_the_asked_energy(q):
    raw, r_p = qstar.trial_config("basalt", 10.0, 5000.0, 45.0, q, particles=100, projectile_particles=10,
                                  gravity=False)
    rho = materials.material("basalt").rho0
    Q = energetics.specific_energy(rho * 4 / 3 * math.pi * r_p**3, rho * 4 / 3 * math.pi * 10.0**3, 5000.0)
    assert Q == pytest.approx(q * energetics.qstar_law("basalt", 5000.0)(10.0, rho), rel=1e-12)
    config.validate(raw)  # a valid run config


def test_bisection_finds_the_half_mass_point(tmp_path, monkeypatch):
    # M_LR/M_tot = 1 / (1 + (q / 1.7)^2): exactly 0.5 at q = 1.7; the ln-linear interpolation after 6 halvings
    # of ln(10) is within 1 % of it
    seen = []
    monkeypatch.setattr(qstar.runner, "run", lambda cfg, text, out, progress: seen.append(cfg))

    def fake_measure(run_dir, kind):
        cfg = seen[-1]
        r_p = cfg.bodies[1].radius
        rho = 2700.0
        Q = energetics.specific_energy(rho * r_p**3, rho * 10.0**3, 5000.0)
        q = Q / energetics.qstar_law("basalt", 5000.0)(10.0, rho)
        return 1.0 / (1.0 + (q / 1.7) ** 2)

    monkeypatch.setattr(qstar, "measure", fake_measure)
    res = qstar.find_qstar("basalt", 10.0, 5000.0, str(tmp_path), bracket=(0.3, 3.0), iterations=6, particles=100)
    assert res["q_star"] == pytest.approx(1.7, rel=0.01)
    assert res["regime"] == "strength" and len(seen) == 8


def test_a_bracket_that_misses_is_an_error_naming_it(tmp_path, monkeypatch):
    monkeypatch.setattr(qstar.runner, "run", lambda *a, **k: None)
    monkeypatch.setattr(qstar, "measure", lambda run_dir, kind: 0.9)
    with pytest.raises(config.ConfigError, match=r"--bracket = 0.3,3 does not bracket M_LR/M_tot = 0.5"):
        qstar.find_qstar("basalt", 10.0, 5000.0, str(tmp_path), bracket=(0.3, 3.0), particles=100)


@pytest.mark.parametrize("kw, match", [
    (dict(bracket=(3.0, 1.0)), "need 0 < q_lo < q_hi"), (dict(bracket=(0.0, 1.0)), "need 0 < q_lo < q_hi"),
])
def test_bad_bracket_before_any_run(tmp_path, kw, match):
    with pytest.raises(config.ConfigError, match=match):
        qstar.sweep("basalt", [10.0], [5000.0], str(tmp_path / "x"), **kw)
    assert not (tmp_path / "x").exists()  # nothing written


def test_bad_radii_speeds_material(tmp_path):
    with pytest.raises(config.ConfigError, match="--radii"):
        qstar.sweep("basalt", [-1.0], [5000.0], str(tmp_path / "a"))
    with pytest.raises(config.ConfigError, match="--speeds"):
        qstar.sweep("basalt", [1.0], [0.0], str(tmp_path / "b"))
    with pytest.raises(ValueError, match="no Benz & Asphaug"):
        qstar.sweep("pmma", [1.0], [5000.0], str(tmp_path / "c"))


def test_a_sweep_goes_on_past_a_radius_whose_bracket_misses(tmp_path, monkeypatch):
    """The miss is recorded with its reason, the next radius is still measured, and the
    sweep ends with the error naming --bracket (so `jaxsph qstar` exits 2)."""
    import json

    seen = []
    monkeypatch.setattr(qstar.runner, "run", lambda cfg, text, out, progress: seen.append(cfg.bodies[0].radius))
    # R = 1 m never drops below half; at R = 10 m M_LR/M_tot = 1 / (1 + q)
    monkeypatch.setattr(qstar, "measure", lambda run_dir, kind: 0.9 if seen[-1] == 1.0 else 1.0 / (1.0 + qs[-1]))
    qs = []
    real = qstar.trial_config

    def sized(*a, **k):
        qs.append(a[4])
        return real(*a, **k)

    monkeypatch.setattr(qstar, "trial_config", sized)
    with pytest.raises(config.ConfigError, match=r"--bracket = 0.3,3 does not bracket .* at R = 1 m"):
        qstar.sweep("basalt", [1.0, 10.0], [5000.0], str(tmp_path / "s"), iterations=2, particles=100)
    res = json.loads((tmp_path / "s" / "qstar.json").read_text())
    assert [r["radius_m"] for r in res] == [1.0, 10.0]
    assert "does not bracket" in res[0]["error"]
    assert res[1]["q_star"] == pytest.approx(1.0, rel=0.15)  # exact 1; ln-linear over the final bracket
    assert (tmp_path / "s" / "qstar.png").exists()
