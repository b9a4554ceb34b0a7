"""The tutorial notebooks (notebooks/*.ipynb): stored without outputs, identical to what
notebooks/make_notebooks.py generates, and executing without error (slow: each notebook
runs ~1-4 minutes on 2 CPU cores, mostly XLA compilation).

The notebooks are executed with nbclient on the ``python3`` kernel (ipykernel; jupyter_client
launches it with this interpreter) in a fresh temporary working directory, so the runs they
write never land in the repository.
"""

import importlib.util
import json
import os
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NB_DIR = os.path.join(ROOT, "notebooks")
NOTEBOOKS = ["01_seed_case.ipynb", "02_calibration.ipynb", "03_angle_ensemble.ipynb"]
CELL_TIMEOUT_S = 600


def _load_json(name):
    with open(os.path.join(NB_DIR, name), encoding="utf-8") as f:
        return json.load(f)


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_is_stored_without_outputs(name):
    nb = _load_json(name)
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    assert code, f"{name}: no code cells"
    for c in code:
        assert c.get("outputs") == [], f"{name}, cell {c.get('id')}: outputs are stored (strip them)"
        assert c.get("execution_count") is None, f"{name}, cell {c.get('id')}: execution_count is stored"
    first = nb["cells"][0]
    assert first["cell_type"] == "markdown", f"{name}: the first cell should explain the notebook"
    src = "".join(c["source"] if isinstance(c["source"], str) else "".join(c["source"]) for c in code)
    assert 'jax.config.update("jax_enable_x64", True)' in src, f"{name}: float64 is not enabled"


def test_notebooks_match_their_generator(tmp_path):
    pytest.importorskip("nbformat")
    spec = importlib.util.spec_from_file_location("make_notebooks", os.path.join(NB_DIR, "make_notebooks.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.build(str(tmp_path))
    for name in NOTEBOOKS:
        with open(tmp_path / name, encoding="utf-8") as f:
            fresh = f.read()
        with open(os.path.join(NB_DIR, name), encoding="utf-8") as f:
            stored = f.read()
        assert fresh == stored, (f"notebooks/{name} differs from what notebooks/make_notebooks.py generates; "
                                 f"edit the script and rerun it")


@pytest.mark.slow
@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_executes(name, tmp_path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    from nbclient.exceptions import CellExecutionError

    nb = nbformat.read(os.path.join(NB_DIR, name), as_version=4)
    client = nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    t0 = time.perf_counter()
    try:
        client.execute()  # raises CellExecutionError on the first failing cell
    except CellExecutionError as e:
        pytest.fail(f"{name}: a cell failed:\n{e}")
    wall = time.perf_counter() - t0
    print(f"{name}: executed in {wall:.0f} s")
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors, f"{name}: error outputs {[(o.ename, o.evalue) for o in errors]}"
