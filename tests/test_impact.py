"""Impact runs: configs, the run driver (outputs, resume, bad input) and fragment analysis (issue 4)."""

import json
import os
import shutil

import numpy as np
import pytest

from jaxsph.post import analysis, fragments
from jaxsph import cli, io
from jaxsph.impact import config, runner
from jaxsph.impact import model as impact_model

SMALL = """
[run]
name = "small"
end_time = 0.015
output_interval = 0.005
[physics]
damage_limit = 0.0
[[bodies]]
name = "target"
material = "basalt"
radius = 500.0
particles = 300
[[bodies]]
name = "projectile"
material = "basalt"
radius = 100.0
[impact]
speed = 5000.0
angle = 30.0
clearance = 10.0
"""


# -- configs -------------------------------------------------------------------------------------

def test_preset_text_is_complete_and_round_trips():
    text = config.preset_text("seed-1km")
    for key in list(config.RUN) + list(config.PHYSICS) + list(config.SETTLE) + list(config.IMPACT):
        assert f"\n{key} = " in text or f"\n# {key} =" in text, key
    assert config.loads(text) == config.validate(config.preset("seed-1km"))
    assert "[m/s]" in text and "(default" in text


@pytest.mark.parametrize("text, match", [
    ("[run]\nfoo = 1\n", r"run\.foo: unknown key"),
    ("[physiks]\n", r"physiks: unknown section"),
    (SMALL.replace("radius = 500.0", "radius = -500.0"), r"bodies\[0\]\.radius = -500\.0: must be a positive"),
    (SMALL.replace('material = "basalt"', 'material = "cheese"', 1), r"bodies\[0\]\.material = 'cheese'"),
    (SMALL.replace("angle = 30.0", "angle = 95.0"), r"impact\.angle = 95\.0"),
    (SMALL.replace("speed = 5000.0", "speed = -1.0"), r"impact\.speed = -1\.0"),
    (SMALL.replace("speed = 5000.0", 'speed = "fast"'), r"impact\.speed = 'fast': wrong type"),
    (SMALL.replace("[physics]\n", "[physics]\nstrain_average_passes = -1\n"),
     r"physics\.strain_average_passes = -1: must be an integer >= 0"),
    (SMALL.replace("[physics]\n", "[physics]\nstrain_average_passes = 1.5\n"), r"physics\.strain_average_passes = 1\.5"),
    (SMALL.replace('[run]\n', '[run]\noutput_times = [1.0]\n'), r"run\.output_times = \[1\.0\]: outside the run"),
    (SMALL.replace("[physics]\n", "[physics]\ndamage_floor = 0.0\n"), r"physics\.damage_floor = 0\.0: must be"),
    (SMALL.replace("[physics]\n", "[physics]\ndamage_integration = \"exact\"\n"), r"physics\.damage_integration"),
    (SMALL.replace("[physics]\n", "[physics]\ndamage_integration = \"activation\"\ndamage_rate = \"continuum\"\n"),
     r"physics\.damage_integration = \"activation\" follows the flaw count"),
    (SMALL.replace("[physics]\n", "[physics]\ndamage_integration = \"activation\"\n").replace(
        "[run]\n", "[run]\nintegrator = \"leapfrog\"\n"), r"run\.integrator = 'leapfrog' has none"),
    (SMALL + '[materials.basalt]\nstrength = { hardness = 3 }\n', r"materials\.basalt\.strength\.hardness"),
    (SMALL.replace("[[bodies]]\nname = \"target\"\nmaterial = \"basalt\"\nradius = 500.0\nparticles = 300\n",
                   "[[bodies]]\nname = \"target\"\nmaterial = \"basalt\"\nradius = 500.0\nparticles = 300\n"
                   "position = [0.0, 0.0]\n"), r"bodies\[0\]\.position"),
])
def test_bad_config_names_the_key(text, match, tmp_path):
    with pytest.raises(config.ConfigError, match=match):
        cfg = config.loads(text)
        impact_model.plan(cfg, text)


def test_damage_floor_reaches_the_time_step():
    # d_min = 0 would let the first particle whose cracks start (d = 0, dd/dt > 0) stop the run at dt = 0
    cfg = config.loads(SMALL.replace("damage_limit = 0.0", "damage_limit = 0.7\ndamage_floor = 0.1"))
    model = impact_model.model_of(cfg, impact_model.materials_of(cfg), 1.0)
    assert (model.timestep.damage, model.timestep.damage_min) == (0.7, 0.1)


def test_damage_integration_reaches_the_fracture_model():
    cfg = config.loads(SMALL.replace("[physics]\n", "[physics]\ndamage_integration = \"activation\"\n"))
    model = impact_model.model_of(cfg, impact_model.materials_of(cfg), 1.0)
    assert model.fracture.integration == "activation"
    assert impact_model.model_of(config.loads(SMALL), impact_model.materials_of(cfg), 1.0).fracture.integration \
        == "trapezoid"


def test_cli_errors_before_compute(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(SMALL.replace("angle = 30.0", "angle = 90.0"))
    out = tmp_path / "out"
    assert cli.main(["run", str(bad), "--out", str(out)]) == 2
    assert "impact.angle = 90.0" in capsys.readouterr().err
    assert not out.exists()  # nothing written
    assert cli.main(["run", "--resume", str(tmp_path / "nowhere")]) == 2
    assert "no such directory" in capsys.readouterr().err
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o500)
    try:
        if not os.access(ro, os.W_OK):  # root ignores permissions
            good = tmp_path / "good.toml"
            good.write_text(SMALL)
            assert cli.main(["run", str(good), "--out", str(ro / "x")]) == 2
            assert "not writable" in capsys.readouterr().err
    finally:
        os.chmod(ro, 0o700)


def test_cli_preset_prints_config(capsys):
    assert cli.main(["preset", "seed-1km", "--particles", "5000"]) == 0
    text = capsys.readouterr().out
    cfg = config.loads(text)
    assert cfg.bodies[0].particles == 5000
    assert cfg.impact.angle == 45.0


# -- the run driver ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("impact")
    cfg_path = d / "small.toml"
    cfg_path.write_text(SMALL)
    out = d / "run"
    assert cli.main(["run", str(cfg_path), "--out", str(out), "--quiet"]) == 0
    return cfg_path, out


def test_run_outputs(small_run):
    cfg_path, out = small_run
    snaps = io.snapshots(str(out))
    assert [os.path.basename(s) for s in snaps] == [f"small.{i:04d}.h5" for i in range(4)]
    arrays, attrs = io.read_arrays(snaps[-1])
    for name in ("x", "v", "m", "rho", "e", "sml", "p", "soundspeed", "material_type", "deviatoric_stress",
                 "DIM_root_of_damage_tensile", "number_of_activated_flaws", "maximum_number_of_flaws", "body",
                 "number_of_interactions"):
        assert name in arrays, name
    assert attrs["time"] == pytest.approx(0.015)
    assert attrs["config"] == SMALL and attrs["version"] and attrs["units"] == "SI"
    rows = io.read_csv(str(out / "diagnostics.csv"), ints=("step", "rebuilds"))
    assert [r["time"] for r in rows] == pytest.approx([0.0, 0.005, 0.01, 0.015])
    # conservation over the contact (momentum exact to round-off; energy to the step error)
    e0 = rows[0]["E_tot"]
    p_scale = rows[0]["mass"] * np.sqrt(2 * rows[0]["E_kin"] / rows[0]["mass"])
    for r in rows:
        assert abs(r["E_tot"] / e0 - 1) < 1e-3
        assert abs(r["px"]) < 1e-10 * p_scale and abs(r["Ly"]) < 1e-9 * p_scale * 1e3
    info = json.loads((out / "run.json").read_text())
    assert info["energetics"]["Q_over_QstarD"] > 1
    log = (out / "run.log").read_text()
    assert "Q/Q*_D" in log and "output t = 0.015" in log and "step" in log


def test_run_writes_an_xdmf_over_its_snapshots(small_run, check_xdmf):
    cfg_path, out = small_run
    grids = check_xdmf(str(out / "small.xdmf"))
    assert [g[0] for g in grids] == pytest.approx([0.0, 0.005, 0.01, 0.015])
    a, _ = io.read_arrays(str(out / "small.0003.h5"))
    t, points, data = grids[-1]
    np.testing.assert_array_equal(points, a["x"])
    np.testing.assert_array_equal(data["damage"], a["DIM_root_of_damage_tensile"].astype(np.float64) ** 3)
    np.testing.assert_array_equal(data["body_id"], a["body"])
    assert data["deviatoric_stress"].shape == (len(points), 9)


def test_resume_equals_uninterrupted(small_run, tmp_path):
    # the last snapshot truncated (a full disk, a copy cut short) and the one before missing: the run
    # resumes from the last readable one, says so, and ends as the uninterrupted run
    cfg_path, out = small_run
    cut = tmp_path / "cut"
    shutil.copytree(out, cut)
    whole = (cut / "small.0003.h5").read_bytes()
    (cut / "small.0003.h5").write_bytes(whole[:len(whole) // 2])
    os.remove(cut / "small.0002.h5")
    assert cli.main(["run", "--resume", str(cut), str(cfg_path), "--quiet"]) == 0
    log = (cut / "run.log").read_text()
    assert "small.0003.h5" in log and "resuming from the last readable snapshot, small.0001.h5" in log
    a, _ = io.read_arrays(str(out / "small.0003.h5"))
    b, _ = io.read_arrays(str(cut / "small.0003.h5"))
    for k in ("x", "v", "rho", "e", "sml", "deviatoric_stress", "DIM_root_of_damage_tensile"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    rows_a = io.read_csv(str(out / "diagnostics.csv"), ints=("step", "rebuilds"))
    rows_b = io.read_csv(str(cut / "diagnostics.csv"), ints=("step", "rebuilds"))
    assert [r["step"] for r in rows_a] == [r["step"] for r in rows_b]


def test_resume_refuses_other_config_and_existing_run(small_run, tmp_path, capsys):
    cfg_path, out = small_run
    other = tmp_path / "other.toml"
    other.write_text(SMALL.replace("angle = 30.0", "angle = 40.0"))
    before = sorted(os.listdir(out))
    assert cli.main(["run", "--resume", str(out), str(other)]) == 2
    assert "differs" in capsys.readouterr().err
    assert cli.main(["run", str(cfg_path), "--out", str(out)]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert sorted(os.listdir(out)) == before
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "config.toml").write_text(SMALL)
    assert cli.main(["run", "--resume", str(empty)]) == 2
    assert "no snapshot" in capsys.readouterr().err


def test_analyze_run(small_run, tmp_path):
    cfg_path, out = small_run
    d = tmp_path / "a"
    shutil.copytree(out, d)
    assert cli.main(["analyze", str(d)]) == 0
    for f in ("fragments.csv", "summary.json", "sfd.png", "velocities.png", "damage.png", "conservation.png"):
        assert (d / f).exists(), f
    s = json.loads((d / "summary.json").read_text())
    assert 0 < s["largest_remnant_fof_fraction"] <= 1 + 1e-12 and 0 <= s["bound_mass_fraction"] <= 1 + 1e-12
    assert "bound" in s["figures"]["bound_mass_fraction"]
    lines = (d / "fragments.csv").read_text().splitlines()
    assert lines[0].startswith("rank,mass_kg,diameter_m") and len(lines) == s["n_fragments"] + 1
    last = io.snapshots(str(d))[-1]
    res = analysis.analyze_snapshot(last, **impact_model.snapshot_inputs(last))
    assert res["fragments"].mass.sum() == pytest.approx(res["total_mass"], rel=1e-12)


def test_analyze_falls_back_from_a_truncated_last_snapshot(small_run, tmp_path, caplog):
    cfg_path, out = small_run
    d = tmp_path / "a"
    shutil.copytree(out, d)
    whole = (d / "small.0003.h5").read_bytes()
    (d / "small.0003.h5").write_bytes(whole[:len(whole) // 3])
    with caplog.at_level("WARNING", logger="jaxsph"):
        assert cli.main(["analyze", str(d), "--no-plots"]) == 0
    assert "small.0003.h5" in caplog.text and "using the last readable snapshot, small.0002.h5" in caplog.text
    s = json.loads((d / "summary.json").read_text())
    assert s["time"] == pytest.approx(0.01)


# -- fragments --------------------------------------------------------------------------------------

def _brute_components(x, link):
    n = len(x)
    adj = np.linalg.norm(x[:, None] - x[None], axis=2) < link
    lab = -np.ones(n, int)
    for i in range(n):
        if lab[i] >= 0:
            continue
        stack, lab[i] = [i], i
        while stack:
            p = stack.pop()
            for q in np.nonzero(adj[p] & (lab < 0))[0]:
                lab[q] = i
                stack.append(q)
    return lab


def test_friends_of_friends_matches_brute_force():
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.uniform(-1, 1, (400, 3)), rng.uniform(-1, 1, (200, 3)) + [5, 0, 0],
                        rng.uniform(-3, 8, (100, 3))])
    h = np.full(len(x), 0.15)
    lab = fragments.friends_of_friends(x, h)
    np.testing.assert_array_equal(lab, _brute_components(x, 0.3))


def test_damage_aware_links():
    x = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    h = np.full(3, 0.6)
    assert len(np.unique(fragments.friends_of_friends(x, h))) == 1
    D = np.array([0.0, 1.0, 0.0])
    lab = fragments.friends_of_friends(x, h, damage=D, damage_threshold=0.99)
    assert len(np.unique(lab)) == 3


def test_fragment_properties_rigid_rotation():
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (300, 3))
    w = np.array([0.1, -0.2, 0.3])
    V = np.array([1.0, 2.0, 3.0])
    v = V + np.cross(w, x)
    m = rng.uniform(1, 2, 300)
    f = fragments.properties(np.zeros(300, int), x, v, m, np.full(300, 1e6))  # tiny particle self-inertia
    assert f.mass[0] == pytest.approx(m.sum())
    np.testing.assert_allclose(f.velocity[0], V + np.cross(w, (m[:, None] * x).sum(0) / m.sum()), rtol=1e-12)
    np.testing.assert_allclose(f.spin[0], w, rtol=1e-4)
    assert f.diameter[0] == pytest.approx((6 * m.sum() / (np.pi * 1e6)) ** (1 / 3))


def test_bound_mass_keeps_slow_and_drops_fast():
    rng = np.random.default_rng(1)
    x = rng.normal(0, 100.0, (200, 3))
    m = np.full(200, 1e12)  # M = 2e14 kg: v_esc at 300 m ~ 9 m/s
    v = rng.normal(0, 0.1, (200, 3))
    v[:20] += 100.0  # these escape
    seed = np.ones(200, bool)
    bound, mb, it = fragments.bound_mass(x, v, m, seed)
    assert not bound[:20].any() and bound[20:].all()
    assert mb == pytest.approx(180e12)


# both slow (56 s, 44 s in CI): tests/test_hydrostatic.py keeps self-gravity in SPH runs in the default run
@pytest.mark.slow
@pytest.mark.parametrize("kind", ["direct", "mesh"])
def test_run_with_self_gravity(kind, tmp_path):
    # two small bodies at rest 1.6 km apart fall towards each other: the run's diagnostics
    # carry the gravitational energy and the total stays constant to the step error
    text = f"""
[run]
end_time = 20.0
output_interval = 10.0
[physics]
gravity = "{kind}"
gravity_cells = 16
[[bodies]]
name = "a"
material = "basalt"
radius = 500.0
particles = 200
[[bodies]]
name = "b"
material = "basalt"
radius = 500.0
particles = 200
position = [1600.0, 0.0, 0.0]
"""
    res = runner.run(config.loads(text), text, str(tmp_path / "g"), progress=False)
    rows = res["history"]
    assert all(np.isfinite(r["E_grav"]) and r["E_grav"] < 0 for r in rows)
    # they approach: the gap closes by about g t^2 (g = G M / d^2 = 3.7e-5 m/s^2: 7 mm in 20 s)
    x = np.asarray(res["state"].x)
    mid = np.median(x[:, 0])
    gap0 = 1600.0
    gap = np.mean(x[x[:, 0] > mid, 0]) - np.mean(x[x[:, 0] <= mid, 0])
    assert 0 < gap0 - gap < 0.05
    e = np.array([r["E_kin"] + r["E_int"] + r["E_grav"] for r in rows])
    assert np.all(np.abs(e - e[0]) <= 1e-3 * abs(rows[0]["E_grav"]))
