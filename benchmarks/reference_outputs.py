"""Reference outputs of the four phases, recorded before a refactoring and compared bit for bit after it.

    python benchmarks/reference_outputs.py record DIR     # run the four jobs into DIR
    python benchmarks/reference_outputs.py compare A B    # every number in A equals B exactly (exit 1 if not)

The jobs go through the ``jaxsph`` command line, whose interface a refactoring of the package keeps, so the
same script runs on the code before and after it (record the "before" tree from a git worktree):

1. ``impact``: the seed preset (1 km basalt target, 37 m projectile, 5 km/s, 45 deg) at 2 000 target
   particles, fragmentation phase to 0.1 s with outputs every 0.05 s, handoff, then a 1 000 s N-body run
   (tree gravity, perfect merging) and the analysis: snapshots of both phases, diagnostics, outcome;
2. ``calibrate``: one L-BFGS iteration of ``calibration/twin-weibull.toml`` at 60 particles to 0.05 s
   (twin generation, reverse-mode gradient, checkpoint, trajectory);
3. ``ensemble``: the seed preset at 300 particles, angles 30 and 60 deg, to 0.05 s;
4. ``reaccumulate``: the N-body phase alone, rerun from job 1's handoff file for 100 s.

XLA runs single-threaded so that reductions keep one order (the multi-threaded CPU backend may split a sum
differently from run to run). ``compare`` reads every HDF5 dataset and attribute, every CSV cell and every
JSON value of A and B and requires exact equality (NaN equal to NaN); it skips only what measures the machine
or names the software: wall-clock times, dates, versions, host names and the paths of the two directories.
Runtime about 6 minutes on 2 cores.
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


def record(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=False)
    cfg = _seed_config(out, 2000, 0.1)
    _jaxsph("impact", str(cfg), "--out", str(out / "impact"), "--nbody-end-time", "1000", "--quiet", cwd=out)
    handoff = sorted((out / "impact").rglob("*.handoff.h5"))
    assert handoff, "impact wrote no handoff file"
    _jaxsph("reaccumulate", str(handoff[0]), "--out", str(out / "reaccumulate"), "--config",
            str(_nbody_config(out, cfg, 100.0)), "--quiet", cwd=out)

    cal = tomllib.loads((REPO / "calibration" / "twin-weibull.toml").read_text())
    run_cfg = (REPO / "calibration" / cal["calibration"]["run"]).read_text()
    (out / cal["calibration"]["run"]).write_text(run_cfg)
    text = (REPO / "calibration" / "twin-weibull.toml").read_text()
    text = re.sub(r"(?m)^particles = \d+", "particles = 60", text, count=1)
    text = re.sub(r"(?m)^end_time = [0-9.]+", "end_time = 0.05", text, count=1)
    text = re.sub(r"(?m)^iterations = \d+", "iterations = 1", text, count=1)
    (out / "calibration.toml").write_text(text)
    _jaxsph("calibrate", str(out / "calibration.toml"), "--out", str(out / "calibrate"), "--quiet", cwd=out)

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
                elif key == "config":
                    _compare_json(json.loads(oa.attrs[key]), json.loads(ob.attrs[key]), f"{rel}:{name}@config",
                                  errors)
                elif not _same(oa.attrs[key], ob.attrs[key]):
                    errors.append(f"{rel}:{name}@{key}: {oa.attrs[key]!r} != {ob.attrs[key]!r}")


def _compare_json(a, b, where: str, errors: list[str]) -> None:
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
    elif isinstance(a, str) and isinstance(b, str) and ("/" in a or "\\" in a):
        return  # a path: the two records live in different directories
    elif a != b or type(a) is not type(b):
        errors.append(f"{where}: {a!r} != {b!r}")


def _compare_csv(a: Path, b: Path, rel: str, errors: list[str]) -> None:
    ra = list(csv.reader(a.open()))
    rb = list(csv.reader(b.open()))
    if not ra or not rb or ra[0] != rb[0] or len(ra) != len(rb):
        errors.append(f"{rel}: header or row count differs")
        return
    keep = [i for i, name in enumerate(ra[0]) if not VOLATILE.search(name)]
    for n, (x, y) in enumerate(zip(ra[1:], rb[1:]), start=2):
        if [x[i] for i in keep] != [y[i] for i in keep]:
            errors.append(f"{rel}: line {n} differs")


def compare(a: Path, b: Path) -> list[str]:
    errors: list[str] = []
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
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    args = p.parse_args(argv)
    if args.cmd == "record":
        record(args.out.resolve())
        return 0
    errors = compare(args.a, args.b)
    for e in errors[:50]:
        print("  " + e)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
