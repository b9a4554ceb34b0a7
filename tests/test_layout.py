"""The package's floors: each module imports only from its own package or from packages on lower floors
(README, "Architecture"), and no private name crosses a package boundary."""

import ast
from pathlib import Path

import jaxsph

ROOT = Path(jaxsph.__file__).parent
# floor of each package (the top-level modules are the ground floor, cli the roof)
FLOORS = {"": 0, "materials": 1, "sph": 2, "gravity": 2, "solids": 3, "post": 4, "nbody": 5, "formats": 5.5, "impact": 6,
          "verify": 6, "fit": 7, "cli": 8}


def _package(module: str) -> str:
    """'jaxsph.sph.neighbors' -> 'sph'; 'jaxsph.io' -> '' (ground); 'jaxsph.cli' -> 'cli'."""
    parts = module.split(".")[1:]
    if not parts:
        return ""
    if parts[0] == "cli":
        return "cli"
    return parts[0] if (ROOT / parts[0]).is_dir() else ""


def _imports(path: Path):
    """(imported module, imported names) of every import in the file, nested ones included."""
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("jaxsph"):
            assert node.level == 0, f"{path}: relative import"
            for a in node.names:
                full = f"{node.module}.{a.name}"
                target = full if (ROOT / Path(*full.split(".")[1:])).with_suffix(".py").exists() or \
                    (ROOT / Path(*full.split(".")[1:])).is_dir() else node.module
                yield target, a.name
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("jaxsph"):
                    yield a.name, None


def _modules():
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = [p for p in rel.parts if p != "__init__"]
        yield path, ".".join(["jaxsph", *parts])


def test_every_import_goes_down_or_sideways_within_a_package():
    wrong = []
    for path, module in _modules():
        if module == "jaxsph":
            continue  # the curated API re-exports from every floor
        here = _package(module)
        for target, name in _imports(path):
            there = _package(target)
            if target == "jaxsph" and name == "__version__":
                continue
            if there == here:
                continue
            if FLOORS[there] >= FLOORS[here]:
                wrong.append(f"{module} (floor {FLOORS[here]}) imports {target} (floor {FLOORS[there]})")
    assert not wrong, "\n".join(wrong)


def test_no_private_name_crosses_a_package():
    wrong = []
    for path, module in _modules():
        for target, name in _imports(path):
            if name and name.startswith("_") and name != "__version__" and _package(target) != _package(module):
                wrong.append(f"{module} imports {name} from {target}")
    assert not wrong, "\n".join(wrong)


def test_every_package_states_its_public_names():
    for pkg in FLOORS:
        if pkg in ("", "cli"):
            continue
        mod = __import__(f"jaxsph.{pkg}", fromlist=["__all__"])
        assert getattr(mod, "__all__", None), f"jaxsph.{pkg} has no __all__"
        missing = [n for n in mod.__all__ if not hasattr(mod, n)]
        assert not missing, f"jaxsph.{pkg}.__all__ names missing attributes {missing}"
    assert set(jaxsph.__all__) <= set(dir(jaxsph))


def test_both_models_satisfy_the_engines_protocol():
    from jaxsph.materials import MaterialSet, gas, material
    from jaxsph.solids import Solid
    from jaxsph.sph import Hydro
    from jaxsph.sph.model import Model

    assert isinstance(Hydro(MaterialSet((gas(1.4),))), Model)
    assert isinstance(Solid(MaterialSet((material("basalt"),))), Model)
    assert not isinstance(object(), Model)
