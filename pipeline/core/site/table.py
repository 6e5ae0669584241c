"""The one validator of the site file: a TOML table checked key by key against its declaration
in :mod:`~pipeline.core.site.schema` (known keys only, types, finite numbers, signs, physical
ranges, allowed values, quantities written with a unit). Every error is a ConfigError
``<file>: <key path>: <why>``, whichever section of the site file it is in."""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path
from typing import Any

from pipeline.core.errors import ConfigError
from pipeline.core.site.schema import (
    NUM,
    REQUIRED,
    Key,
    TableSpec,
    kind_name,
    note,
    quantity,
    spec_for,
    unknown_choice,
    unknown_key,
)

__all__ = ["NUM", "Table", "in_range", "numbers", "read_text", "read_toml"]

_UNSET: Any = object()
MAX_SITE_BYTES = 4 * 2**20
MAX_KEY_PARTS = 64
_KEY_PART = re.compile(r"^\s*\[{0,2}([A-Za-z0-9_.\s-]*)")


def read_text(path: str | Path) -> str:
    """A site file's text (ConfigError ``<file>: cannot read: <why>``)."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from exc


def read_toml(text: str, where: str) -> dict:
    """The TOML document of a site file's text, within the size and key limits (ConfigError
    ``<where>: not valid TOML: <why>``)."""
    _check_text(text, where)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML: {exc}") from exc
    except RecursionError:
        raise ConfigError(f"{where}: not valid TOML: arrays or tables nested too deeply") from None


def _check_text(text: str, where: str) -> None:
    """Size and key-length limits, before the TOML parser (which would spend gigabytes on a
    dotted key of 20 000 parts)."""
    if len(text) > MAX_SITE_BYTES:
        raise ConfigError(f"{where}: {len(text)} characters; a site file has at most "
                          f"{MAX_SITE_BYTES} (is this the right file?)")
    for lineno, line in enumerate(text.splitlines(), start=1):
        if line.count(".") > MAX_KEY_PARTS:
            m = _KEY_PART.match(line)
            if m and m[1].count(".") >= MAX_KEY_PARTS:
                raise ConfigError(f"{where}: line {lineno}: a key of more than "
                                  f"{MAX_KEY_PARTS} dotted parts")


class Table:
    """Checks one TOML table against its schema; errors name file and key path.

    Parameters
    ----------
    raw : object
        The parsed TOML value (a table, else an error).
    where : str
        The file, for messages.
    path : str
        The table's key path (``vehicles[0].axles[1]``); its declaration is looked up by it
        unless ``spec`` is given.
    spec : TableSpec, optional
        The declaration (tables whose path does not name it: ``import.columns."Weg_1"``).
    """

    def __init__(self, raw: Any, where: str, path: str, spec: TableSpec | None = None):
        self.where, self.path = where, path
        self.spec = spec if spec is not None else spec_for(path)
        if not isinstance(raw, dict):
            self.fail(path, f"expected a table, got {type(raw).__name__}")
        self.raw = raw
        self.seen: set[str] = set()
        if self.spec is not None and not self.spec.open and not self.spec.variant:
            self.done(check_read=False)  # a misspelt key is named before a missing one

    def error(self, key: str, why: str) -> ConfigError:
        """The ConfigError ``<file>: <key>: <why>`` (to raise)."""
        return ConfigError(f"{self.where}: {key}: {why}")

    def fail(self, key: str, why: str):
        raise self.error(key, why)

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def get(self, name: str, kind=None, default=_UNSET, *, positive=None, nonneg=None):
        """The value of key ``name``, checked; what is not given comes from its declaration
        (type, default, sign, range, allowed values, unit).

        Raises
        ------
        ConfigError
            A missing required key, a wrong type, a number not finite, out of its sign or
            range, a value not allowed, a quantity of another dimension.
        """
        decl = self._decl(name)
        if decl is not None:
            kind = decl.kind if kind is None else kind
            default = decl.default if default is _UNSET else default
            positive = decl.positive if positive is None else positive
            nonneg = decl.nonneg if nonneg is None else nonneg
        default = REQUIRED if default is _UNSET else default
        self.seen.add(name)
        if name not in self.raw:
            if default is REQUIRED:
                self.fail(self.key(name), "missing required key")
            return default
        value = self.raw[name]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        unit = decl.unit_text() if decl is not None else ""
        if isinstance(value, str) and str not in kinds and decl is not None and decl.unit \
                and decl.is_number:
            value = self._quantity(name, value, decl)
        if isinstance(value, bool) and bool not in kinds:
            self.fail(self.key(name), f"expected {_expected(kinds, unit)}, got a boolean")
        if not isinstance(value, kinds):
            self.fail(self.key(name), f"expected {_expected(kinds, unit)}, got "
                      f"{type(value).__name__} {value!r}")
        if isinstance(value, NUM) and not isinstance(value, bool):
            u = f" {unit}" if unit else ""
            if not math.isfinite(value):
                self.fail(self.key(name), f"must be finite, got {value}")
            if positive and value <= 0:
                self.fail(self.key(name), f"must be > 0{u}, got {value}")
            if nonneg and value < 0:
                self.fail(self.key(name), f"must be ≥ 0{u}, got {value}")
            if decl is not None and decl.range is not None:
                in_range(self, self.key(name), value, decl.range, unit)
            value = float(value) if float in kinds else value
        if decl is not None and decl.choices and value not in decl.choices:
            self.fail(self.key(name), unknown_choice(name, value, decl.choices))
        return value

    def _decl(self, name: str) -> Key | None:
        if self.spec is None or self.spec.open:
            return None
        return self.spec.key(name)

    def _quantity(self, name: str, text: str, decl: Key) -> float:
        value = quantity(text, decl.unit)
        if isinstance(value, str):
            self.fail(self.key(name), f"expected {_expected(decl.kinds, decl.unit_text())}, "
                      f"got str {text!r} ({value})")
        if float not in decl.kinds and float(value).is_integer():
            value = int(value)  # "1 GiB", "500 kbit/s": a whole number of bytes, of bit/s
        note(f"{self.where}: {self.key(name)} = {text!r} read as {value:.6g} {decl.unit_text()}")
        return value

    def list_of_tables(self, name: str, required=False) -> list[Table]:
        self.seen.add(name)
        self._decl(name)
        items = self.raw.get(name, ...)
        if items is ...:
            if required:
                self.fail(self.key(name), "missing required array of tables")
            return []
        if not isinstance(items, list):
            self.fail(self.key(name), "expected an array of tables ([[...]])")
        return [Table(item, self.where, f"{self.key(name)}[{i}]") for i, item in enumerate(items)]

    def done(self, variant: str | None = None, *, check_read: bool = True):
        """Refuse keys not declared (for ``variant``); a table without a declaration: keys not
        read (``check_read``)."""
        if self.spec is not None and not self.spec.open:
            allowed = self.spec.allowed(variant)
            unknown = sorted(set(self.raw) - set(allowed))
            if unknown:
                self.fail(self.key(unknown[0]), unknown_key(
                    unknown[0], self.spec.allowed(variant, self.raw), self._header(variant)))
            return
        unknown = sorted(set(self.raw) - self.seen) if check_read else []
        if unknown:
            self.fail(self.key(unknown[0]), "unknown key")

    def _header(self, variant: str | None) -> str:
        head = self.spec.header
        if variant and self.spec.variant:
            head += f" with {self.spec.variant} = {variant!r}"
        return head


def _expected(kinds: tuple[type, ...], unit: str) -> str:
    name = kind_name(kinds)
    if unit and float in kinds:
        return f"{name} in {unit}"
    return name


def numbers(t: Table, name: str, default=_UNSET, positive=None) -> tuple[float, ...]:
    """An array of finite numbers (its declaration's ``positive`` unless given); each may be
    written with its unit."""
    decl = t._decl(name)
    positive = decl.positive if positive is None and decl is not None else bool(positive)
    values = t.get(name, list, default)
    if values is None:
        return None
    unit = decl.unit_text() if decl is not None else ""
    out = []
    for i, v in enumerate(values):
        key = f"{t.key(name)}[{i}]"
        if isinstance(v, str) and decl is not None and decl.unit:
            q = quantity(v, decl.unit)
            if isinstance(q, str):
                t.fail(key, f"expected {_expected((float,), unit)}, got str {v!r} ({q})")
            note(f"{t.where}: {key} = {v!r} read as {q:.6g} {unit}")
            v = q
        if isinstance(v, bool) or not isinstance(v, NUM) or not math.isfinite(v):
            t.fail(key, f"expected a finite number{' in ' + unit if unit else ''}, got {v!r}")
        if positive and v <= 0:
            t.fail(key, f"must be > 0, got {v}")
        if decl is not None and decl.range is not None:
            in_range(t, key, v, decl.range, unit)
        out.append(float(v))
    return tuple(out)


def in_range(t: Table, key: str, value: float, bounds: tuple[float, float], unit: str) -> None:
    lo, hi = bounds
    if not lo <= value <= hi:
        t.fail(key, f"{value:g} {unit} is outside the physical range [{lo:g}, {hi:g}] {unit}")
