"""Which column is which: the file's names (or the site's ``[import]``) → time and channels, each
with the map from its written unit to the internal SI unit (:mod:`pipeline.core.units`).

A column's unit may be said in up to three places: the units row under the names, the name
itself (``w:s4 [mm]``, ``t (ms)``, ``time_ms``) and the site's ``[import]`` (``unit``, or
``time_unit`` for the time column). Where two say it, they must agree (the same map to SI),
else the column is refused by name: a contradiction is never settled by picking one. Where
none says it, the values are in the internal unit (s, m, 1, N, °C) as in bridgeid's own files.

Columns: the time column is ``import.time`` or the one column named ``t``/``time``/``Time``
(with a unit suffix or bracket); a column mapped in ``[import.columns]`` carries the channel
given there; a column named ``<prefix>:<id>`` with a known prefix carries that channel; a name
with another prefix (``a:acc1``, an accelerometer bridgeid does not use) and any other column
(``Temperature``, ``Accel_1``) are ignored and named in a note. A time column of ISO-8601 time
stamps (``2026-12-25T10:00:00.005Z``) is read as text (:mod:`pipeline.core.timestamps`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from pipeline.core.errors import DataError
from pipeline.core.site.imports import ColumnSpec, ImportSettings
from pipeline.core.timestamps import looks_like_stamp
from pipeline.core.units import IDENTITY, LinearUnit, convert, kind_of

PREFIXES = {"w": "displacement (m)", "e": "strain (1)", "F": "force (N)", "x": "position (m)",
            "T": "temperature (°C)", "h": "axle hit flag (non-zero while an axle is on the detector)"}
_BRACKET = re.compile(r"(?P<base>.*?)\s*(?:\[(?P<a>[^\[\]]*)\]|\((?P<b>[^()]*)\))")
_TIME = re.compile(r"(?:t|[Tt]ime|TIME)(?:_(?P<unit>[A-Za-zµμ]{1,4}))?")


@dataclass(frozen=True)
class Column:
    """A column read into the record: 0-based position, name as written, channel, unit map."""

    index: int
    name: str
    channel: str  # "t" for time
    unit: LinearUnit


@dataclass(frozen=True)
class ColumnPlan:
    """The time column, the channel columns and notes; ``time_text``: the time column holds
    ISO-8601 time stamps (its unit map is then the identity)."""

    time: Column
    channels: list[Column]
    notes: list[str]
    time_text: bool = False


@dataclass(frozen=True)
class _Name:
    written: str  # the cell as in the file
    base: str  # without a bracketed unit
    unit: str | None  # from a bracket or a time suffix


def _split_name(cell: str) -> _Name:
    m = _BRACKET.fullmatch(cell)
    base, unit = (m["base"], m["a"] if m["a"] is not None else m["b"]) if m else (cell, None)
    t = _TIME.fullmatch(base)
    if t and t["unit"]:
        base, unit = base[: t.start("unit") - 1], unit or t["unit"]
    return _Name(cell, base, unit.strip() if unit is not None else None)


def plan(path: str, names: list[str] | None, units: list[str] | None, ncol: int,
         settings: ImportSettings | None, first_row: list[str] | None = None,
         units_from: str = "the units row") -> ColumnPlan:
    """The columns to read (see module doc). Raises DataError/ConfigError naming the column.

    ``first_row``: the first data row's cells, to tell a time stamp column; ``units_from``:
    where ``units`` came from, for messages (a binary file's metadata)."""
    settings = settings or ImportSettings()
    split = [_split_name(c) for c in names] if names is not None else None
    keys = _keys(path, split, ncol, settings)
    time_j = _time_column(path, split, ncol, settings)
    if time_j in keys:
        raise DataError(f"{path}: column {_label(split, time_j)!r}: claimed twice: it is the "
                        "time column and is mapped in [import.columns]")
    notes, out, seen = [], [], {}
    ignored, unknown = [], []
    for j in range(ncol):
        label = _label(split, j)
        spec = keys.get(j)
        if j == time_j:
            continue
        if spec is not None:
            channel = spec.channel
        elif split and _is_channel(split[j].base):
            channel, spec = split[j].base, None
        else:
            (unknown if split and ":" in split[j].base else ignored).append(label)
            continue
        if channel in seen:
            raise DataError(f"{path}: column {label!r}: channel {channel!r} is already read "
                            f"from column {seen[channel]!r}")
        seen[channel] = label
        out.append(Column(j, label, channel,
                          _unit(path, j, label, channel, split, units, spec, units_from)))
    if ignored:
        notes.append(f"{path}: ignored column(s) that are not channels: "
                     f"{', '.join(repr(c) for c in ignored)} (map them in [import.columns] "
                     "to read them)")
    if unknown:
        notes.append(f"{path}: ignored column(s) with a prefix bridgeid does not read: "
                     f"{', '.join(repr(c) for c in unknown)} (its channels are "
                     f"{', '.join(p + ':<id>' for p in PREFIXES)})")
    tlabel = _label(split, time_j)
    text = first_row is not None and time_j < len(first_row) and looks_like_stamp(
        first_row[time_j])
    if text:
        if settings.time_unit is not None:
            raise DataError(f"{path}: column {tlabel!r}: time stamps, but the site's "
                            "import.time_unit says they are numbers: drop time_unit")
        tunit = IDENTITY
    else:
        tunit = _unit(path, time_j, tlabel, "t", split, units,
                      ColumnSpec("t", settings.time_unit), units_from)
    return ColumnPlan(Column(time_j, tlabel, "t", tunit), out, notes, text)


def _label(split: list[_Name] | None, j: int) -> str:
    return split[j].written if split else f"column {j + 1}"


def _keys(path: str, split: list[_Name] | None, ncol: int,
          settings: ImportSettings) -> dict[int, ColumnSpec]:
    """[import.columns] resolved to column positions: a name (as written or without its
    bracketed unit) in a file with names, a 1-based index in a headerless one."""
    out: dict[int, ColumnSpec] = {}
    for key, spec in settings.columns.items():
        j = _find(path, split, ncol, key, f"import.columns.{key!r}")
        if j in out:
            raise DataError(f"{path}: column {key!r}: claimed twice in [import.columns]")
        out[j] = spec
    return out


def _find(path: str, split: list[_Name] | None, ncol: int, key: str, what: str) -> int:
    if split is None:
        if not key.isdigit() or not 1 <= int(key) <= ncol:
            raise DataError(f"{path}: {what}: the file has no row of names, so columns are "
                            f"1-based indexes 1 … {ncol}, got {key!r}")
        return int(key) - 1
    hits = [j for j, n in enumerate(split) if key in (n.written, n.base)]
    if len(hits) > 1:
        raise DataError(f"{path}: {what}: {len(hits)} columns are named {key!r} (columns "
                        f"{', '.join(str(j + 1) for j in hits)})")
    if not hits:
        listing = ", ".join(repr(n.written) for n in split)
        raise DataError(f"{path}: {what}: no column {key!r} in the file (its columns: "
                        f"{listing[:300]})")
    return hits[0]


def _time_column(path: str, split: list[_Name] | None, ncol: int,
                 settings: ImportSettings) -> int:
    if settings.time is not None:
        return _find(path, split, ncol, str(settings.time), "import.time")
    if split is None:
        raise DataError(f"{path}: no row of column names above the data: say which column is "
                        "which in the site file's [import] (time = <index>, [import.columns])")
    hits = [j for j, n in enumerate(split) if _TIME.fullmatch(n.base)]
    if not hits:
        raise DataError(f"{path}: row 1, column 1: no time column (named 't', 'time' or 'Time', "
                        f"or given by import.time); got {split[0].written!r} first")
    if len(hits) > 1:
        raise DataError(f"{path}: two time columns, {split[hits[0]].written!r} and "
                        f"{split[hits[1]].written!r}: name the one in import.time")
    return hits[0]


def _is_channel(base: str) -> bool:
    prefix, sep, ident = base.partition(":")
    return bool(sep) and prefix in PREFIXES and bool(ident)


def _unit(path: str, j: int, label: str, channel: str, split: list[_Name] | None,
          units: list[str] | None, spec: ColumnSpec | None,
          units_from: str = "the units row") -> LinearUnit:
    """The column's unit map; every place that states a unit must agree."""
    kind = kind_of(channel)
    what = f"{path}: column {label!r}"
    said = []
    if units is not None and units[j].strip("[]() "):
        said.append((units_from, units[j].strip("[]() ")))
    if split is not None and split[j].unit:
        said.append(("its name", split[j].unit))
    declared = spec.unit if spec is not None else None
    scale = spec.scale if spec is not None else None
    mass = spec.mass_as_force if spec is not None else False
    if declared:
        said.append(("the site's [import]", declared))
    if not said:
        return IDENTITY if scale is None else LinearUnit("", scale)
    maps = [(where, convert(u, kind, what=what, scale=scale, mass_as_force=mass))
            for where, u in said]
    first = maps[0]
    for where, m in maps[1:]:
        if (m.scale, m.offset) != (first[1].scale, first[1].offset) and not (
                abs(m.scale - first[1].scale) <= 1e-12 * abs(first[1].scale)
                and m.offset == first[1].offset):
            raise DataError(f"{what}: {first[0]} says {first[1].unit!r} but {where} says "
                            f"{m.unit!r}: give the unit in one place")
    return first[1]
