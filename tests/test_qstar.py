"""jaxsph qstar: the bisection and its rounds, the regime rule, trial sizes and bad input (no impact is run
in the default set); slow: a real search killed and resumed, and one split over two processes."""

import json
import math
import os
import shutil
import socket
import subprocess
import sys

import pytest

from jaxsph import cli, io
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


def _fake_trials(monkeypatch, m_lr, *, radii=None):
    """Trials that run nothing: each member's config is written (as the sweep would) and ``m_lr(q,
    R_target)`` is its measured M_LR/M_tot; returns the list of (round directory, q) seen, in order."""
    import os
    import tomllib

    from jaxsph.impact import sweep

    seen = []

    def run_member(text, m, out_dir, phase, diameters, progress):
        mdir = sweep.member_dir(out_dir, m)
        os.makedirs(mdir, exist_ok=True)
        with open(os.path.join(mdir, "config.toml"), "w") as f:
            f.write(sweep.member_text(text, m))
        row = {**{c: 0.0 for c in sweep.COLUMNS}, **{sweep.n_above_column(D): 0 for D in diameters},
               "member": m.index, "angle_deg": m.angle, "speed_m_s": m.speed, "seed": m.seed,
               "projectile_radius_m": m.projectile_radius}
        io.write_json(os.path.join(mdir, "member.json"), row)
        return row

    def measure(run_dir, kind):
        with open(os.path.join(run_dir, "config.toml"), "rb") as f:
            raw = tomllib.load(f)
        t, p = raw["bodies"]
        rho = materials.material("basalt").rho0
        Q = energetics.specific_energy(rho * p["radius"] ** 3, rho * t["radius"] ** 3, raw["impact"]["speed"])
        q = Q / energetics.qstar_law("basalt", raw["impact"]["speed"])(t["radius"], rho)
        seen.append((os.path.dirname(os.path.dirname(run_dir)), q))
        return m_lr(q, t["radius"])

    monkeypatch.setattr(sweep, "_run_members", lambda text, members, out_dir, phase, diameters, progress: [
        run_member(text, m, out_dir, phase, diameters, progress) for m in members])
    monkeypatch.setattr(sweep, "_plots", lambda *a: None)  # the rounds' figures: not what is tested here
    monkeypatch.setattr(qstar, "measure", measure)
    return seen


def test_bisection_finds_the_half_mass_point(tmp_path, monkeypatch):
    # M_LR/M_tot = 1 / (1 + (q / 1.7)^2): exactly 0.5 at q = 1.7; the ln-linear interpolation after 6 halvings
    # of ln(10) is within 1 % of it
    seen = _fake_trials(monkeypatch, lambda q, R: 1.0 / (1.0 + (q / 1.7) ** 2))
    res = qstar.find_qstar("basalt", 10.0, 5000.0, str(tmp_path), bracket=(0.3, 3.0), iterations=6, particles=100)
    assert res["q_star"] == pytest.approx(1.7, rel=0.01)
    assert res["regime"] == "strength" and len(seen) == 8 and res["trials_per_round"] == 1
    # the trial projectiles realise the asked q, and each round is its own sweep directory
    assert [q for _, q in seen[:3]] == pytest.approx([0.3, 3.0, math.sqrt(0.9)], rel=1e-9)
    assert [d[-7:] for d, _ in seen] == ["round00", "round00"] + [f"round{n:02d}" for n in range(1, 7)]


def test_rounds_of_three_trials_narrow_the_bracket_fourfold(tmp_path, monkeypatch):
    seen = _fake_trials(monkeypatch, lambda q, R: 1.0 / (1.0 + (q / 1.7) ** 2))
    res = qstar.find_qstar("basalt", 10.0, 5000.0, str(tmp_path), bracket=(0.3, 3.0), iterations=3, particles=100,
                           trials_per_round=3)
    assert len(seen) == 2 + 3 * 3 and res["rounds"] == 4 and res["trials_per_round"] == 3
    lo, hi = res["bracket_final"]
    assert lo < 1.7 < hi and math.log(hi / lo) == pytest.approx(math.log(10.0) / 4**3, rel=1e-9)
    assert res["q_star"] == pytest.approx(1.7, rel=0.01)
    # round 1's trials are the quartiles of ln q in [0.3, 3]
    assert [q for d, q in seen if d.endswith("round01")] == pytest.approx(
        [0.3 * 10 ** (j / 4) for j in (1, 2, 3)], rel=1e-9)


def test_a_noisy_non_monotone_round_keeps_a_straddling_pair(tmp_path, monkeypatch):
    # trials at q = 0.53, 0.95, 1.69 give 0.7, 0.45 and (noise) 0.6 again; the first fall below one half,
    # between 0.53 and 0.95, bounds the search
    table = {0.3: 0.9, 3.0: 0.1}

    def m_lr(q, R):
        return next((v for k, v in table.items() if abs(q / k - 1) < 1e-9), 0.7 if q < 0.7 else 0.45 if q < 1.2
                    else 0.6)

    _fake_trials(monkeypatch, m_lr)
    res = qstar.find_qstar("basalt", 10.0, 5000.0, str(tmp_path), bracket=(0.3, 3.0), iterations=1, particles=100,
                           trials_per_round=3)
    assert res["bracket_final"] == pytest.approx([0.3 * 10 ** 0.25, 0.3 * 10 ** 0.5])
    assert res["M_LR_at_bracket"] == [0.7, 0.45]


def test_a_resume_reads_the_measured_trials_back(tmp_path, monkeypatch):
    _fake_trials(monkeypatch, lambda q, R: 1.0 / (1.0 + (q / 1.7) ** 2))
    out = str(tmp_path / "s")
    first = qstar.sweep("basalt", [10.0], [5000.0], out, iterations=2, particles=100)
    csv_before = _csv(os.path.join(out, "qstar.csv"))

    def no_measure(run_dir, kind):
        raise AssertionError(f"{run_dir} measured again")

    monkeypatch.setattr(qstar, "measure", no_measure)
    assert qstar.resume(out) == first
    assert _csv(os.path.join(out, "qstar.csv")) == csv_before
    trial = json.loads(open(os.path.join(out, "v5000_R10", "round01", "members", "000", qstar.TRIAL_FILE)).read())
    assert trial["q_over_ba99"] == pytest.approx(math.sqrt(0.9)) and trial["regime"] == "strength"


def test_a_non_finite_measure_stops_the_search_naming_the_trial(tmp_path, monkeypatch):
    _fake_trials(monkeypatch, lambda q, R: float("nan") if q > 1 else 0.9)
    with pytest.raises(ValueError, match=r"member 001 .*M_LR/M_tot = nan \(not finite\)"):
        qstar.find_qstar("basalt", 10.0, 5000.0, str(tmp_path), particles=100)


def test_a_measure_that_fails_stops_the_search_naming_the_trial(tmp_path, monkeypatch):
    def m_lr(q, R):
        raise IndexError("no snapshot (test)")

    _fake_trials(monkeypatch, m_lr)
    with pytest.raises(ValueError, match=r"member 000 .*could not be measured \(IndexError: no snapshot"):
        qstar.find_qstar("basalt", 10.0, 5000.0, str(tmp_path), particles=100)


def test_a_bracket_that_misses_is_an_error_naming_it(tmp_path, monkeypatch):
    _fake_trials(monkeypatch, lambda q, R: 0.9)
    with pytest.raises(config.ConfigError, match=r"--bracket = 0.3,3 does not bracket M_LR/M_tot = 0.5"):
        qstar.find_qstar("basalt", 10.0, 5000.0, str(tmp_path), bracket=(0.3, 3.0), particles=100)


@pytest.mark.parametrize("kw, match", [
    (dict(bracket=(3.0, 1.0)), "need 0 < q_lo < q_hi"), (dict(bracket=(0.0, 1.0)), "need 0 < q_lo < q_hi"),
    (dict(iterations=-1), "--iterations = -1"), (dict(trials_per_round=0), "--trials-per-round = 0"),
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

    # R = 1 m never drops below half; at R = 10 m M_LR/M_tot = 1 / (1 + q)
    _fake_trials(monkeypatch, lambda q, R: 0.9 if R == 1.0 else 1.0 / (1.0 + q))
    with pytest.raises(config.ConfigError, match=r"--bracket = 0.3,3 does not bracket .* at R = 1 m"):
        qstar.sweep("basalt", [1.0, 10.0], [5000.0], str(tmp_path / "s"), iterations=2, particles=100)
    res = json.loads((tmp_path / "s" / "qstar.json").read_text())
    assert [r["radius_m"] for r in res] == [1.0, 10.0]
    assert "does not bracket" in res[0]["error"]
    assert res[1]["q_star"] == pytest.approx(1.0, rel=0.15)  # exact 1; ln-linear over the final bracket
    assert (tmp_path / "s" / "qstar.png").exists()


def test_cli_bad_input_names_the_flag(tmp_path, capsys):
    cases = [(["--out", tmp_path / "a", "--trials-per-round", "0"], "--trials-per-round = 0"),
             (["--out", tmp_path / "b", "--bracket", "1"], "--bracket = '1'"),
             (["--radii", "10"], "give --out DIR (or --resume DIR)"),
             (["--resume", tmp_path / "nowhere"], "no request.json (not a jaxsph qstar directory)"),
             (["--resume", tmp_path, "--particles", "100", "--out", tmp_path / "c"],
              "--resume DIR takes no --particles, --out")]
    cases += [(["--out", tmp_path / "d", "--radii", "10,10"], "--radii [10.0, 10.0]: a value is repeated"),
              (["--out", tmp_path / "e", "--angle", "95"], "--angle = 95.0: must lie in [0, 90)"),
              (["--out", tmp_path / "f", "--particles", "0"], "--particles = 0"),
              (["--out", tmp_path / "g", "--iterations", "-2"], "--iterations = -2"),
              (["--out", tmp_path / "h", "--batch", "0"], "--batch = 0")]
    for extra, message in cases:
        assert cli.main(["qstar", "--quiet", *map(str, extra)]) == 2, extra
        assert message in capsys.readouterr().err, extra
    assert not any((tmp_path / d).exists() for d in "abcdefgh")  # nothing written


# A search small enough for the slow set: 150 target particles, 3 trials (~35 s on 2 cores)
SEARCH = ["qstar", "--radii", "10", "--speeds", "5000", "--particles", "150", "--projectile-particles", "10",
          "--iterations", "1", "--quiet"]


@pytest.fixture(scope="module")
def search(tmp_path_factory):
    out = tmp_path_factory.mktemp("qstar") / "search"
    assert cli.main([*SEARCH, "--out", str(out)]) == 0
    return out


def _csv(path):
    with open(path) as f:
        return f.read()


@pytest.mark.slow
def test_a_killed_search_resumes_to_the_same_tables(search, tmp_path, capsys):
    point = search / "v5000_R10"
    assert (point / "round00" / "members" / "001" / "member.json").exists()
    assert len(_csv(search / "qstar.csv").splitlines()) == 1 + 3
    cut = tmp_path / "cut"
    shutil.copytree(search, cut)
    # killed inside round 1's trial: no member.json, its last snapshot not written, the tables not yet updated
    trial = cut / "v5000_R10" / "round01" / "members" / "000"
    os.remove(trial / "member.json")
    os.remove(io.snapshots(str(trial))[-1])
    for f in ("qstar.csv", "qstar.json"):
        os.remove(cut / f)
    first = cut / "v5000_R10" / "round00" / "members" / "000"
    stamps = {f: os.path.getmtime(first / f) for f in os.listdir(first)}
    assert cli.main(["qstar", "--resume", str(cut), "--quiet"]) == 0
    capsys.readouterr()
    assert _csv(cut / "qstar.csv") == _csv(search / "qstar.csv")
    assert json.loads((cut / "qstar.json").read_text()) == json.loads((search / "qstar.json").read_text())
    assert {f: os.path.getmtime(first / f) for f in os.listdir(first)} == stamps  # round 0 was read, not rerun
    assert "0 finished, 1 to run" in (cut / "v5000_R10" / "round01" / "ensemble.log").read_text()
    # a round that holds other trials than the search would run is refused
    spec = json.loads((cut / "v5000_R10" / "round01" / "sweep.json").read_text())
    spec["members"][0]["projectile_radius"] *= 1.1
    (cut / "v5000_R10" / "round01" / "sweep.json").write_text(json.dumps(spec))
    assert cli.main(["qstar", "--resume", str(cut), "--quiet"]) == 2
    assert "holds other trials than this Q*_D search would run" in capsys.readouterr().err


# slow: two processes compile the same programs side by side on the 2 cores
@pytest.mark.slow
def test_two_processes_run_each_round_together(search, tmp_path):
    """With two jax.distributed processes a round holds two trials, one on each; the search equals the
    single-process one with --trials-per-round 2."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    one, two = tmp_path / "one", tmp_path / "two"
    assert cli.main([*SEARCH, "--out", str(one), "--trials-per-round", "2"]) == 0
    cmd = [sys.executable, "-c", "import sys; from jaxsph.cli import main; sys.exit(main())", *SEARCH, "--out",
           str(two), "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2"]
    procs = [subprocess.Popen(cmd + ["--process-id", str(i)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True) for i in range(2)]
    logs = [p.communicate(timeout=900)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], "\n".join(log[-3000:] for log in logs)
    assert _csv(two / "qstar.csv") == _csv(one / "qstar.csv")
    assert len(_csv(two / "qstar.csv").splitlines()) == 1 + 4  # the bracket ends, then one round of two
    assert json.loads((two / "request.json").read_text())["trials_per_round"] == 2
    r1 = two / "v5000_R10" / "round01"
    assert "member 000" in (r1 / "ensemble.0.log").read_text()
    assert "member 001" in (r1 / "ensemble.1.log").read_text()
    assert "member 001" not in (r1 / "ensemble.0.log").read_text()


# slow: a real search of 4 trials, and a batch size that compiles once more (~90 s on 2 cores)
@pytest.mark.slow
def test_a_round_of_trials_in_one_lockstep_batch_gives_the_same_search(search, tmp_path):
    """--trials-per-round 2 --batch 2: each round's two trials step together (runner.run_lockstep); the
    search's table equals the one of the trials run one after the other to round-off."""
    one, lock = tmp_path / "one", tmp_path / "lock"
    assert cli.main([*SEARCH, "--out", str(one), "--trials-per-round", "2"]) == 0
    assert cli.main([*SEARCH, "--out", str(lock), "--trials-per-round", "2", "--batch", "2"]) == 0
    import csv

    a, b = (list(csv.DictReader(open(d / "qstar.csv", newline=""))) for d in (one, lock))
    assert len(a) == len(b) == 4
    for x, y in zip(a, b):
        for k in x:
            try:
                assert float(x[k]) == pytest.approx(float(y[k]), rel=1e-9), k
            except ValueError:  # a text cell (the regime, the directory)
                assert x[k].replace(str(one), "") == y[k].replace(str(lock), ""), k
    log = (lock / "v5000_R10" / "round01" / "ensemble.log").read_text()
    assert "members 000, 001: fragmentation phases in one lockstep batch" in log
