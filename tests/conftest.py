import gc
import os
import tempfile

import jax
import pytest

jax.config.update("jax_enable_x64", True)
# the command line keeps compiled programs on disk (jaxsph.compile_cache): a fresh folder per test
# session keeps the suite independent of earlier runs and of the user's own cache
os.environ.setdefault("JAXSPH_CACHE_DIR", tempfile.mkdtemp(prefix="jaxsph-test-xla-"))


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    """Drop compiled executables after each test module.

    Every test builds its own models, so one pytest process compiles hundreds of
    XLA programs; XLA:CPU's JIT keeps each in its own memory mappings, and a full
    run (slow tests included) hit the kernel's limit of 65 530 mappings per
    process (vm.max_map_count) and aborted inside LLVM.  Clearing JAX's caches
    lets the executables, and their mappings, be freed.
    """
    yield
    jax.clear_caches()
    gc.collect()


@pytest.fixture(autouse=True)
def _float64_after_each_test():
    """A run sets the precision of its config (``jax_enable_x64``) for the process; a float32 run must
    not leave the tests after it in float32 (the verification gates were measured in float64)."""
    yield
    jax.config.update("jax_enable_x64", True)


XDMF_SCHEMA = os.path.join(os.path.dirname(__file__), "data", "xdmf3-subset.xsd")


def _check_xdmf(path):
    """Validate an XDMF file (jaxsph.formats.xdmf) against tests/data/xdmf3-subset.xsd, check that every HDF5
    reference names an existing dataset of the stated shape, number type and precision, and read every grid
    back with meshio (where it installs); returns [(time, points, point_data)] per grid."""
    import h5py
    import numpy as np

    etree = pytest.importorskip("lxml.etree")
    schema = etree.XMLSchema(etree.parse(XDMF_SCHEMA))
    doc = etree.parse(path)
    assert schema.validate(doc), f"{path}: {schema.error_log}"
    here = os.path.dirname(path)
    kinds = {"Float": "f", "Int": "i", "UInt": "u"}
    for item in doc.iter("DataItem"):
        if item.get("Format") != "HDF":
            continue
        file, name = item.text.strip().split(":", 1)
        with h5py.File(os.path.join(here, file), "r") as f:
            assert name in f, f"{path}: {file}:{name} does not exist"
            ds = f[name]
            assert " ".join(map(str, ds.shape)) == item.get("Dimensions"), (file, name)
            assert ds.dtype.kind == kinds[item.get("NumberType")], (file, name, ds.dtype)
            assert ds.dtype.itemsize == int(item.get("Precision")), (file, name, ds.dtype)
            if name.startswith("polyvertex/"):  # the connectivity: every point its own vertex
                assert np.array_equal(ds[...], np.arange(ds.shape[0])), (file, name)
    pytest.importorskip("meshio")
    from jaxsph.formats import xdmf

    out = xdmf.read_grids(path)  # meshio's parser, grid by grid
    for t, points, data in out:
        assert points.ndim == 2 and points.shape[1] == 3 and all(len(a) == len(points) for a in data.values())
    return out


@pytest.fixture
def check_xdmf():
    return _check_xdmf
