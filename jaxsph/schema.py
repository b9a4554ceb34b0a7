"""The config schema's building blocks: a key's description (:class:`Key`), the value checkers, the
table check that names the bad key and value, and the typed record a checked table becomes.  Every config
of the project (runs: ``jaxsph.impact.config``; calibrations: ``jaxsph.fit.calibrate``) is a dict of Keys
checked by :func:`check_table`; the same Keys write the commented presets and generate the frozen
dataclass (:func:`record`) that code reads, ``cfg.run.end_time`` rather than ``cfg["run"]["end_time"]``."""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any, Callable

AUTO = "auto"
NUM = (int, float)


@dataclasses.dataclass(frozen=True)
class Key:
    """One config key: its default, SI unit, one-line doc, checker (returns an error message or None) and the
    accepted Python types (() = the default's type)."""

    default: Any
    unit: str
    doc: str
    check: Callable[[Any], str | None] | None = None
    kind: tuple = ()


class ConfigError(ValueError):
    """A bad config key or value; the message names it."""


def is_number(v) -> bool:
    """A finite int or float (not a bool: TOML's true is not 1)."""
    return isinstance(v, NUM) and not isinstance(v, bool) and math.isfinite(v)


def positive(v):
    return None if is_number(v) and v > 0 else "must be a positive number"


def nonneg(v):
    return None if is_number(v) and v >= 0 else "must be a number >= 0"


def choice(*opts):
    return lambda v: None if v in opts else f"choose one of {list(opts)}"


def vec3(v):
    ok = isinstance(v, list) and len(v) == 3 and all(is_number(a) for a in v)
    return None if ok else "must be a list of three finite numbers"


def auto_or_positive(v):
    return None if v == AUTO else positive(v)


def unit_interval(v):
    return None if is_number(v) and 0.0 <= v <= 1.0 else "a restitution coefficient must lie in [0, 1]"


def int_at_least(k):
    return lambda v: None if isinstance(v, int) and not isinstance(v, bool) and v >= k else f"must be an integer >= {k}"


def check_table(table: dict, schema: dict, where: str, required=()) -> dict:
    """``table`` checked against ``schema`` (name -> Key), defaults filled in; a ConfigError names
    ``where.key`` and the bad value."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: must be a table")
    for k in table:
        if k not in schema:
            raise ConfigError(f"{where}.{k}: unknown key; known keys: {sorted(schema)}")
    out = {}
    for k, spec in schema.items():
        if k not in table:
            if k in required:
                raise ConfigError(f"{where}.{k}: required key is missing ({spec.doc})")
            out[k] = copy.deepcopy(spec.default)
            continue
        v = table[k]
        kinds = spec.kind or (type(spec.default),)
        if isinstance(v, bool) and bool not in kinds:
            raise ConfigError(f"{where}.{k} = {v!r}: wrong type, expected {'/'.join(t.__name__ for t in kinds)}")
        if not isinstance(v, kinds):
            raise ConfigError(f"{where}.{k} = {v!r}: wrong type, expected {'/'.join(t.__name__ for t in kinds)}")
        msg = spec.check(v) if spec.check is not None else None
        if msg:
            unit = f" ({spec.unit})" if spec.unit else ""
            raise ConfigError(f"{where}.{k} = {v!r}: {msg}{unit}")
        out[k] = v
    return out


def record(name: str, schema: dict, doc: str, *, tables: dict | None = None, module: str | None = None) -> type:
    """A frozen dataclass with one field per key of ``schema`` (name -> Key) and per nested record in
    ``tables`` (field name -> record type), in that order; its docstring lists every key with its unit.

    Build instances with :func:`freeze` from a table :func:`check_table` returned."""
    tables = tables or {}
    lines = [doc, "", "Fields (SI units):", ""]
    lines += [f"    {k} [{spec.unit}]: {spec.doc}" if spec.unit else f"    {k}: {spec.doc}"
              for k, spec in schema.items()]
    lines += [f"    {k}: :class:`{t.__name__}`" for k, t in tables.items()]
    cls = dataclasses.make_dataclass(name, [(k, Any) for k in schema] + list(tables.items()), frozen=True)
    cls.__doc__ = "\n".join(lines)
    if module:
        cls.__module__ = module
    return cls


def _frozen(v):
    return tuple(_frozen(a) for a in v) if isinstance(v, list) else v


def freeze(cls: type, table: dict, **tables):
    """An instance of the :func:`record` ``cls`` from a checked ``table`` (lists become tuples) and its
    nested records."""
    return cls(**{k: _frozen(v) for k, v in table.items()}, **tables)
