"""HDF5 snapshots: miluphcuda dataset names, attributes, round trip, atomic writes."""

import os

import h5py
import numpy as np
import pytest

from jaxsph import io
from jaxsph.io import read_snapshot, write_snapshot
from jaxsph.state import make_state


def state(n=10):
    rng = np.random.default_rng(0)
    return make_state(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), 1.0, 2.0, 3.0, 0.5,
                      material=np.arange(n) % 2)


def test_round_trip_and_schema(tmp_path):
    s = state()
    p = write_snapshot(tmp_path / "run.0001.h5", s, 1.5, 7, config="[run]\nx = 1\n",
                       extra={"p": np.ones(10), "soundspeed": np.ones(10)})
    with h5py.File(p) as f:
        for name in ("time", "x", "v", "m", "rho", "e", "sml", "p", "soundspeed", "material_type"):
            assert name in f
        assert f["x"].shape == (10, 3)
        assert f["x"].compression == "gzip"
        assert f.attrs["time"] == 1.5 and f.attrs["step"] == 7 and f.attrs["units"] == "SI"
        assert "x = 1" in f.attrs["config"] and f.attrs["version"]
        assert float(f["time"][0]) == 1.5
    s2, attrs = read_snapshot(p)
    np.testing.assert_array_equal(np.asarray(s2.x), np.asarray(s.x))
    np.testing.assert_array_equal(np.asarray(s2.material), np.asarray(s.material))
    assert attrs["step"] == 7


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    s = state()
    target = tmp_path / "snap.h5"
    write_snapshot(target, s, 0.0)
    before = target.read_bytes()
    with pytest.raises(Exception):
        write_snapshot(target, s, 1.0, extra={"bad": object()})  # cannot be stored
    assert target.read_bytes() == before  # the old snapshot is intact
    assert [f for f in os.listdir(tmp_path) if f.startswith(".tmp-")] == []


def test_missing_fields_are_named(tmp_path):
    p = tmp_path / "broken.h5"
    with h5py.File(p, "w") as f:
        f["x"] = np.zeros((3, 3))
    with pytest.raises(ValueError, match="missing datasets"):
        read_snapshot(p)


def test_solid_fields_round_trip(tmp_path):
    import dataclasses

    import jax
    import jax.numpy as jnp

    from jaxsph.solids import fracture, solid
    from jaxsph.io import read_snapshot, write_snapshot
    from jaxsph.materials.library import MaterialSet, elastic_solid
    from jaxsph.state import make_state

    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1, (50, 3))
    mats = MaterialSet((elastic_solid(1.0, 0.5, weibull_k=1e10, weibull_m=6.0),))
    st = solid.prepare(make_state(x, np.zeros_like(x), 0.02, 1.0, 0.0, 0.1))
    st = fracture.assign_flaws(st, jax.random.PRNGKey(0), mats)
    st = dataclasses.replace(st, S=jnp.asarray(rng.normal(size=(50, 3, 3))), damage=jnp.asarray(rng.uniform(0, 1, 50)),
                             n_active=jnp.asarray(rng.integers(0, 3, 50).astype(float)))
    path = write_snapshot(tmp_path / "s.h5", st, 1.5)
    back, attrs = read_snapshot(path)
    for name in ("S", "damage", "flaw_log_rank", "n_flaws", "n_active"):
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), np.asarray(getattr(st, name)), err_msg=name)


def test_csv_writer_round_trips_and_is_atomic(tmp_path):
    path = tmp_path / "t.csv"
    rows = [{"time": 0.0, "step": 0, "mass": 1.5e12}, {"time": 0.25, "step": 117, "mass": 1.5e12}]
    io.write_csv(str(path), rows, ["time", "step", "mass"])
    back = io.read_csv(str(path), ints=("step",))
    assert back == rows and isinstance(back[1]["step"], int)
    io.write_csv(str(path), [[1, "2.000000e+00"]], ["a", "b"])  # sequences keep the caller's number format
    assert path.read_text().splitlines() == ["a,b", "1,2.000000e+00"]

    class Boom(dict):
        def __getitem__(self, k):
            raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        io.write_csv(str(path), [Boom()], ["a"])
    assert path.read_text().splitlines() == ["a,b", "1,2.000000e+00"]  # the old file stands
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv"]  # no temporary left behind
    assert io.read_csv(str(tmp_path / "missing.csv")) == []


def test_snapshots_are_listed_in_output_order(tmp_path):
    for k in (10, 2, 0, 1):
        (tmp_path / f"run.{k:04d}.h5").write_bytes(b"")
    (tmp_path / "run.handoff.h5").write_bytes(b"")
    (tmp_path / "run.nbody.0001.h5").write_bytes(b"")
    assert [os.path.basename(p) for p in io.snapshots(str(tmp_path), "run")] == \
        ["run.0000.h5", "run.0001.h5", "run.0002.h5", "run.0010.h5"]


def test_damage_of_is_the_cube_of_the_stored_root():
    d = np.array([0.0, 0.5, 1.0])
    np.testing.assert_array_equal(io.damage_of({"DIM_root_of_damage_tensile": d}), d**3)
    np.testing.assert_array_equal(io.damage_of(d), d**3)
    assert io.damage_of({}) is None and io.damage_of(None) is None


def test_save_figure_writes_the_file_and_closes_the_figure(tmp_path):
    from jaxsph.plotting import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    path = save_figure(fig, str(tmp_path / "f.png"))
    assert open(path, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert not plt.fignum_exists(fig.number)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.png"]
