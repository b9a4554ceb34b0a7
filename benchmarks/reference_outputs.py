"""Reference outputs of the four phases, recorded before a refactoring and compared bit for bit after it.

    python benchmarks/reference_outputs.py record DIR     # run the four jobs into DIR
    python benchmarks/reference_outputs.py compare A B    # every number in A equals B exactly (exit 1 if not)
    python benchmarks/reference_outputs.py record DIR --jobs calibrate   # a subset of the jobs
    python benchmarks/reference_outputs.py compare A B --rename largest_fragment=largest_intact   # a renamed column

The jobs go through the ``jaxsph`` command line, whose interface a refactoring of the package keeps, so the
same script runs on the code before and after it (record the "before" tree from a git worktree):

1. ``impact``: the seed preset (1 km basalt target, 37 m projectile, 5 km/s, 45 deg) at 2 000 target
   particles, fragmentation phase to 0.1 s with outputs every 0.05 s, handoff, then a 100 s N-body run
   (tree gravity, perfect merging) and the analysis: snapshots of both phases, diagnostics, outcome;
2. ``calibrate``: one L-BFGS iteration of ``calibration/twin-weibull.toml`` at 60 particles to 0.05 s
   (twin generation, reverse-mode gradient, checkpoint, trajectory);
3. ``ensemble``: the seed preset at 300 particles, angles 30 and 60 deg, to 0.05 s;
4. ``reaccumulate``: the N-body phase alone, rerun from job 1's handoff file for 20 s.

XLA runs single-threaded so that reductions keep one order (the multi-threaded CPU backend may split a sum
differently from run to run). ``compare`` reads every HDF5 dataset and attribute, every CSV cell and every
JSON value of A and B and requires exact equality (NaN equal to NaN); it skips only what measures the machine
or names the software: wall-clock times, dates, versions, host names and the paths of the two directories.
A snapshot's ``config`` attribute is compared by its TOML values (its comments document the keys and may
name modules that moved).
``--rename OLD=NEW`` lets a deliberate renaming (a column, a key) through: NEW in B counts as OLD in A.
Runtime 12-20 minutes on 2 cores, most of it compiling the N-body step at growing collision capacities.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import h5py
import numpy as np

REPO = Path(__file__).resolve().parents[1]
# Keys and columns whose values measure the machine, not the physics.
VOLATILE = re.compile(r"wall|elapsed|date|created|version|host|eta|seconds_per|rate|throughput|"
                      r"compile|per_second|_s_per|^source$|^path$|^out$|directory|command", re.I)


def _jaxsph(*args: str, cwd: Path) -> None:
    env = dict(os.environ, XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
               JAX_PLATFORMS="cpu")
    cmd = [sys.executable, "-c", "import sys; from jaxsph.cli import main; sys.exit(main())", *args]
    print("$ jaxsph " + " ".join(args), flush=True)
    subprocess.run(cmd, cwd=cwd, env=env, check=True)


def _seed_config(out: Path, particles: int, end_time: float) -> Path:
    text = subprocess.run([sys.executable, "-c", "import sys; from jaxsph.cli import main; sys.exit(main())",
                           "preset", "seed-1km"], capture_output=True, text=True, check=True).stdout
    cfg = tomllib.loads(text)
    text = re.sub(r"(?m)^end_time = \"auto\"", f"end_time = {end_time}", text, count=1)
    text = re.sub(r"(?m)^output_interval = [0-9.e+-]+", "output_interval = 0.05", text, count=1)
    text = re.sub(r"(?m)^particles = \d+", f"particles = {particles}", text, count=1)
    assert cfg["run"]["end_time"] == "auto", "the preset's layout changed; update this script"
    path = out / f"seed-{particles}.toml"
    path.write_text(text)
    return path


JOBS = ("impact", "calibrate", "ensemble")  # impact includes the reaccumulate rerun of its handoff


def record(out: Path, jobs=JOBS) -> None:
    out.mkdir(parents=True, exist_ok=False)
    if "impact" in jobs:
        cfg = _seed_config(out, 2000, 0.1)
        _jaxsph("impact", str(cfg), "--out", str(out / "impact"), "--nbody-end-time", "100", "--quiet", cwd=out)
        handoff = sorted((out / "impact").rglob("*.handoff.h5"))
        assert handoff, "impact wrote no handoff file"
        _jaxsph("reaccumulate", str(handoff[0]), "--out", str(out / "reaccumulate"), "--config",
                str(_nbody_config(out, cfg, 20.0)), "--quiet", cwd=out)
    if "calibrate" in jobs:
        cal = tomllib.loads((REPO / "calibration" / "twin-weibull.toml").read_text())
        run_cfg = (REPO / "calibration" / cal["calibration"]["run"]).read_text()
        (out / cal["calibration"]["run"]).write_text(run_cfg)
        text = (REPO / "calibration" / "twin-weibull.toml").read_text()
        text = re.sub(r"(?m)^particles = \d+", "particles = 60", text, count=1)
        text = re.sub(r"(?m)^end_time = [0-9.]+", "end_time = 0.05", text, count=1)
        text = re.sub(r"(?m)^iterations = \d+", "iterations = 1", text, count=1)
        (out / "calibration.toml").write_text(text)
        _jaxsph("calibrate", str(out / "calibration.toml"), "--out", str(out / "calibrate"), "--quiet", cwd=out)
    if "ensemble" in jobs:
        _jaxsph("ensemble", "--preset", "seed-1km", "--particles", "300", "--angles", "30,60", "--end-time", "0.05",
                "--out", str(out / "ensemble"), "--quiet", cwd=out)


def _nbody_config(out: Path, cfg: Path, end_time: float) -> Path:
    text = cfg.read_text()
    text = re.sub(r"(?m)^(\[reaccumulation\][^\n]*\n)end_time = [0-9.e+-]+", rf"\g<1>end_time = {end_time}", text)
    assert f"end_time = {end_time}" in text, "no [reaccumulation] end_time in the preset"
    path = out / "nbody.toml"
    path.write_text(text)
    return path


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.dtype.kind in "fc":
        return bool(np.array_equal(a, b, equal_nan=True))
    return bool(np.array_equal(a, b))


def _as_text(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _compare_h5(a: Path, b: Path, rel: str, errors: list[str]) -> None:
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        names_a, names_b = [], []
        fa.visit(names_a.append)
        fb.visit(names_b.append)
        if sorted(names_a) != sorted(names_b):
            errors.append(f"{rel}: datasets differ: {sorted(set(names_a) ^ set(names_b))}")
        for name in ["/"] + sorted(set(names_a) & set(names_b)):
            oa, ob = fa[name], fb[name]
            if isinstance(oa, h5py.Dataset) and not _same(oa[()], ob[()]):
                errors.append(f"{rel}:{name}: values differ")
            for key in sorted(set(oa.attrs) | set(ob.attrs)):
                if VOLATILE.search(key):
                    continue
                if key not in oa.attrs or key not in ob.attrs:
                    errors.append(f"{rel}:{name}@{key}: present on one side only")
                elif key == "config":  # the run's TOML: its values, not the comments (which name modules)
                    ca, cb = (_as_text(o.attrs[key]) for o in (oa, ob))
                    _compare_json(tomllib.loads(ca) if ca else {}, tomllib.loads(cb) if cb else {},
                                  f"{rel}:{name}@config", errors)
                elif all(_as_text(o.attrs[key]).startswith("{") for o in (oa, ob)):  # a JSON record
                    _compare_json(json.loads(_as_text(oa.attrs[key])), json.loads(_as_text(ob.attrs[key])),
                                  f"{rel}:{name}@{key}", errors)
                elif not _same(oa.attrs[key], ob.attrs[key]):
                    errors.append(f"{rel}:{name}@{key}: {oa.attrs[key]!r} != {ob.attrs[key]!r}")


_RENAMES: dict[str, str] = {}  # names in B -> the same thing's name in A (--rename OLD=NEW)


def _renamed(s: str) -> str:
    for new, old in _RENAMES.items():
        s = s.replace(new, old)
    return s


def _compare_json(a, b, where: str, errors: list[str]) -> None:
    if isinstance(b, dict) and _RENAMES:
        b = {_renamed(k): v for k, v in b.items()}
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            if VOLATILE.search(str(key)):
                continue
            if key not in a or key not in b:
                errors.append(f"{where}.{key}: present on one side only")
            else:
                _compare_json(a[key], b[key], f"{where}.{key}", errors)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            errors.append(f"{where}: lengths {len(a)} != {len(b)}")
        for i, (x, y) in enumerate(zip(a, b)):
            _compare_json(x, y, f"{where}[{i}]", errors)
    elif isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return
    elif isinstance(a, str) and isinstance(b, str) and _ROOTS and _unrooted(a, _ROOTS[0]) == _unrooted(b, _ROOTS[1]):
        return  # equal up to the record's own directory (paths inside the two records)
    elif a != b or type(a) is not type(b):
        errors.append(f"{where}: {a!r} != {b!r}")


def _compare_csv(a: Path, b: Path, rel: str, errors: list[str]) -> None:
    ra = list(csv.reader(a.open()))
    rb = [[_renamed(c) for c in row] for row in csv.reader(b.open())]
    if not ra or not rb or ra[0] != rb[0] or len(ra) != len(rb):
        errors.append(f"{rel}: header or row count differs")
        return
    keep = [i for i, name in enumerate(ra[0]) if not VOLATILE.search(name)]
    for n, (x, y) in enumerate(zip(ra[1:], rb[1:]), start=2):
        if [x[i] for i in keep] != [y[i] for i in keep]:
            errors.append(f"{rel}: line {n} differs")


_ROOTS: list[Path] = []  # the two directories being compared, as their paths appear in the files


def _unrooted(s: str, root: Path) -> str:
    return s.replace(str(root), "<dir>").replace(str(root.parent), "<parent>")


def compare(a: Path, b: Path) -> list[str]:
    errors: list[str] = []
    _ROOTS[:] = [a.resolve(), b.resolve()]
    files_a = {p.relative_to(a) for p in a.rglob("*") if p.is_file()}
    files_b = {p.relative_to(b) for p in b.rglob("*") if p.is_file()}
    data = {".h5", ".csv", ".json"}
    for rel in sorted((files_a ^ files_b)):
        if rel.suffix in data:
            errors.append(f"{rel}: present on one side only")
    checked = 0
    for rel in sorted(files_a & files_b):
        pa, pb = a / rel, b / rel
        if rel.suffix == ".h5":
            _compare_h5(pa, pb, str(rel), errors)
        elif rel.suffix == ".csv":
            _compare_csv(pa, pb, str(rel), errors)
        elif rel.suffix == ".json":
            _compare_json(json.loads(pa.read_text()), json.loads(pb.read_text()), str(rel), errors)
        else:
            continue
        checked += 1
    print(f"compared {checked} data files (HDF5, CSV, JSON) of {a} and {b}: "
          f"{'identical' if not errors else f'{len(errors)} differences'}")
    if checked == 0:
        errors.append("nothing to compare")
    return errors


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("out", type=Path)
    r.add_argument("--jobs", default=",".join(JOBS), help=f"comma-separated subset of {','.join(JOBS)}")
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    c.add_argument("--rename", action="append", default=[], metavar="OLD=NEW",
                   help="a name that a deliberate renaming changed (column, key or CSV cell): NEW in B is OLD in A")
    args = p.parse_args(argv)
    if args.cmd == "record":
        jobs = args.jobs.split(",")
        bad = [j for j in jobs if j not in JOBS]
        if bad:
            p.error(f"--jobs: unknown {bad}; choose from {list(JOBS)}")
        record(args.out.resolve(), jobs)
        return 0
    for r in args.rename:
        old, _, new = r.partition("=")
        if not old or not new:
            p.error(f"--rename {r!r}: give OLD=NEW")
        _RENAMES[new] = old
    errors = compare(args.a, args.b)
    for e in errors[:50]:
        print("  " + (e if len(e) < 300 else e[:300] + " ..."))
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
