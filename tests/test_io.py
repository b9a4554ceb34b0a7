"""HDF5 snapshots: miluphcuda dataset names, attributes, round trip, atomic writes."""

import os

import h5py
import numpy as np
import pytest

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
