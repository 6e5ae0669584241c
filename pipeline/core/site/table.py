"""The one validator of the site file: a TOML table checked key by key (known keys only, types,
finite numbers, signs, physical ranges). Every error is a ConfigError ``<file>: <key path>: <why>``,
whichever section of the site file it is in."""

from __future__ import annotations

import math
from typing import Any

from pipeline.core.errors import ConfigError

NUM = (int, float)  # a TOML number: integer or float (booleans are refused separately)


class Table:
    """Checks one TOML table: known keys only, types, ranges; errors name file and key path."""

    def __init__(self, raw: Any, where: str, path: str):
        self.where, self.path = where, path
        if not isinstance(raw, dict):
            self.fail(path, f"expected a table, got {type(raw).__name__}")
        self.raw = raw
        self.seen: set[str] = set()

    def fail(self, key: str, why: str):
        raise ConfigError(f"{self.where}: {key}: {why}")

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def get(self, name: str, kind, default=..., *, positive=False, nonneg=False):
        self.seen.add(name)
        if name not in self.raw:
            if default is ...:
                self.fail(self.key(name), "missing required key")
            return default
        value = self.raw[name]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if isinstance(value, bool) and bool not in kinds:
            self.fail(self.key(name), f"expected {_kind_name(kinds)}, got a boolean")
        if not isinstance(value, kinds):
            self.fail(self.key(name), f"expected {_kind_name(kinds)}, got {type(value).__name__}"
                      f" {value!r}")
        if isinstance(value, NUM) and not isinstance(value, bool):
            if not math.isfinite(value):
                self.fail(self.key(name), f"must be finite, got {value}")
            if positive and value <= 0:
                self.fail(self.key(name), f"must be > 0, got {value}")
            if nonneg and value < 0:
                self.fail(self.key(name), f"must be ≥ 0, got {value}")
            value = float(value) if float in kinds else value
        return value

    def list_of_tables(self, name: str, required=False) -> list[Table]:
        self.seen.add(name)
        items = self.raw.get(name, ...)
        if items is ...:
            if required:
                self.fail(self.key(name), "missing required array of tables")
            return []
        if not isinstance(items, list):
            self.fail(self.key(name), "expected an array of tables ([[...]])")
        return [Table(item, self.where, f"{self.key(name)}[{i}]") for i, item in enumerate(items)]

    def done(self):
        unknown = sorted(set(self.raw) - self.seen)
        if unknown:
            self.fail(self.key(unknown[0]), "unknown key")


def _kind_name(kinds) -> str:
    names = {int: "an integer", float: "a number", str: "a string", list: "an array",
             dict: "a table", bool: "a boolean"}
    return " or ".join(names.get(k, k.__name__) for k in kinds)


def numbers(t: Table, name: str, default=..., positive=False) -> tuple[float, ...]:
    values = t.get(name, list, default)
    if values is None:
        return None
    for i, v in enumerate(values):
        if isinstance(v, bool) or not isinstance(v, NUM) or not math.isfinite(v):
            t.fail(f"{t.key(name)}[{i}]", f"expected a finite number, got {v!r}")
        if positive and v <= 0:
            t.fail(f"{t.key(name)}[{i}]", f"must be > 0, got {v}")
    return tuple(float(v) for v in values)


def in_range(t: Table, key: str, value: float, bounds: tuple[float, float], unit: str) -> None:
    lo, hi = bounds
    if not lo <= value <= hi:
        t.fail(key, f"{value:g} {unit} is outside the physical range [{lo:g}, {hi:g}] {unit}")
