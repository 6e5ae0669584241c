"""The ``[import]`` table: how a DAQ export's columns map to bridgeid's channels.

A CSV whose column names are bridgeid's own (``t``, ``w:<sensor>``, ``e:<sensor>`` …) needs no
``[import]``. One whose names are the DAQ's (``Zeit``, ``Weg_1``) or that has no row of names at
all (numeric columns only) is described here::

    [import]
    time = "Zeit"          # the time column: its name, or its 1-based index in a headerless file
    time_unit = "ms"       # where no units row or bracket in the name says
    [import.columns]
    "Weg_1" = { channel = "w:s4", unit = "mm" }
    "3"     = { channel = "e:g3", unit = "V", scale = 2.0e-5 }    # volts × scale = strain
    "Last"  = { channel = "F:a1", unit = "t", mass_as_force = true }  # tonnes read as weight

Keys of ``[import.columns]`` are column names, or 1-based column indexes (``"3"``) in a file
without a row of names. ``unit`` is any unit pint reads (:mod:`pipeline.core.units`); ``scale``
is a calibration factor (internal unit per unit written) for a raw quantity such as volts, or
the unit's own factor. ``mass_as_force`` reads a mass unit (``t``, ``kg``) in a force column as
that mass's weight under standard gravity; ``tf`` / ``kgf`` are forces by themselves and need
no flag. The reader checks the mapping against the file (a name not in the file, a channel
given twice, a unit that contradicts the file's units row are errors naming the column).

Time stamps and several files (docs/daq-files.md)::

    timezone = "Europe/Berlin"   # the zone of zone-less time stamps (an IANA name, zoneinfo)
    time_format = "excel_days"   # the time column holds Excel serial days (default "seconds")
    files = ["disp.csv", "axles.tdms"]   # one passage in several files (relative to the site)
    start_together = true        # files without absolute times start at the same instant
"""

from __future__ import annotations

import math
import zoneinfo
from dataclasses import dataclass, field

from pipeline.core.site.schema import NUM, Key, declare
from pipeline.core.site.table import Table

#: Channel prefixes a column may be mapped to (see pipeline.core.csvdata).
CHANNEL_PREFIXES = ("w", "e", "F", "x", "T", "h")
#: What the time column's numbers are: seconds (in ``time_unit``) or Excel serial days.
TIME_FORMATS = ("seconds", "excel_days")


@dataclass(frozen=True)
class ColumnSpec:
    """One ``[import.columns]`` entry: the channel a column carries and how to read it."""

    channel: str
    unit: str | None = None
    scale: float | None = None
    mass_as_force: bool = False


@dataclass(frozen=True)
class ImportSettings:
    """Validated ``[import]`` settings (all empty: the file names its own columns).

    time: the time column's name, or its 1-based index (int) in a headerless file; None: the
    column called ``t``/``time`` (any case, optionally with a unit suffix such as ``time_ms``).
    time_unit: the time column's unit where the file does not say (default s).
    columns: column name (or index as a string) → its channel and unit.
    timezone: IANA zone of zone-less time stamps (ISO-8601 without offset, TOA5, Excel days).
    time_format: ``"seconds"`` or ``"excel_days"`` (days since 1899-12-30 in ``timezone``).
    files: the records of one passage, relative to the site file (empty: the command's).
    start_together: files without absolute times start at the same instant.
    """

    time: str | int | None = None
    time_unit: str | None = None
    columns: dict[str, ColumnSpec] = field(default_factory=dict)
    timezone: str | None = None
    time_format: str = "seconds"
    files: tuple[str, ...] = ()
    start_together: bool = False


IMPORT = declare(
    "import", "How a DAQ export's columns map to bridgeid's channels (a CSV whose column "
    "names are bridgeid's own needs none).",
    Key("time", (str, int), None, default_doc="the column called t/time",
        doc="the time column: its name, or its 1-based index in a headerless file"),
    Key("time_unit", str, None, default_doc="s", doc="the time column's unit where the file "
        "does not say (any unit pint reads)"),
    Key("columns", dict, {}, doc="column name (or 1-based index) → its channel"),
    Key("timezone", str, None, default_doc="none: time stamps must carry their zone",
        doc="the IANA zone of zone-less time stamps ('Europe/Berlin', 'UTC')"),
    Key("time_format", str, "seconds", choices=TIME_FORMATS,
        doc="how a numeric time column counts: seconds (in time_unit) or excel_days (Excel "
        "serial days); ISO-8601 stamps are recognised as such"),
    Key("files", list, [], doc="the files of one passage (relative: to the site file), "
        "aligned on their time stamps; instead of naming them on the command line"),
    Key("start_together", bool, False, doc="the files start at the same instant (files "
        "without absolute time stamps)"),
)
COLUMNS = declare(
    "import.columns", "Column name, or 1-based column index (`\"3\"`) in a file without a "
    "row of names, → a table `{ channel, unit, scale, mass_as_force }`:",
    open="a column of the file",
)
COLUMN = declare(
    "import.columns.<column>", "One column of the file.",
    Key("channel", str, doc="the channel it carries: " + ", ".join(
        p + ":<id>" for p in CHANNEL_PREFIXES)),
    Key("unit", str, None, doc="its unit (any unit pint reads)"),
    Key("scale", NUM, None, doc="calibration factor, internal unit per unit written; finite, "
        "non-zero"),
    Key("mass_as_force", bool, False, doc="a force column in a mass unit (t, kg) is read as "
        "that mass's weight"),
)


def parse_import(table: dict, where: str) -> ImportSettings:
    """Validate a TOML ``[import]`` table; ConfigError ``<file>: import.<key>: <why>``."""
    t = Table(table, where, "import")
    time = t.get("time")
    if isinstance(time, int) and time < 1:
        t.fail("import.time", f"a column index is 1-based, got {time}")
    if isinstance(time, str) and not time.strip():
        t.fail("import.time", "expected a column name or a 1-based index, got ''")
    time_unit = t.get("time_unit")
    cols = Table(t.get("columns"), where, "import.columns")
    columns: dict[str, ColumnSpec] = {}
    channels: dict[str, str] = {}
    for key in cols.raw:
        spec = _column(Table(cols.get(key, dict), where, f"import.columns.{_quoted(key)}",
                             COLUMN), key)
        if spec.channel in channels:
            cols.fail(f"import.columns.{_quoted(key)}.channel", f"channel {spec.channel!r} is "
                      f"already given to column {channels[spec.channel]!r}")
        if spec.channel == "t":
            cols.fail(f"import.columns.{_quoted(key)}.channel", "the time column is named by "
                      "import.time, not in import.columns")
        channels[spec.channel] = key
        columns[key] = spec
    if time is not None and str(time) in columns:
        t.fail("import.time", f"column {str(time)!r} is also mapped in import.columns")
    cols.done()
    timezone = t.get("timezone")
    if timezone is not None:
        try:
            zoneinfo.ZoneInfo(timezone)
        except (zoneinfo.ZoneInfoNotFoundError, ValueError):
            t.fail("import.timezone", f"not a time zone (an IANA name such as "
                   f"'Europe/Berlin' or 'UTC'): {timezone!r}")
    time_format = t.get("time_format")
    if time_format == "excel_days" and time_unit is not None:
        t.fail("import.time_unit", "Excel serial days carry their own unit (days): drop "
               "time_unit or time_format")
    files = t.get("files")
    if any(not isinstance(f, str) or not f.strip() for f in files):
        t.fail("import.files", f"expected a list of file names, got {files!r}")
    start_together = t.get("start_together")
    t.done()
    return ImportSettings(time=time, time_unit=time_unit, columns=columns, timezone=timezone,
                          time_format=time_format, files=tuple(files),
                          start_together=start_together)


def _column(t: Table, key: str) -> ColumnSpec:
    if not key.strip():
        t.fail(t.path, "a column name must not be empty")
    channel = t.get("channel")
    prefix, sep, ident = channel.partition(":")
    if not sep or prefix not in CHANNEL_PREFIXES or not ident or any(c in ident for c in "/*$?# "):
        t.fail(t.key("channel"), f"expected a channel name {', '.join(p + ':<id>' for p in CHANNEL_PREFIXES)}, got {channel!r}")
    unit = t.get("unit")
    scale = t.get("scale")
    if scale is not None and (scale == 0 or not math.isfinite(scale)):
        t.fail(t.key("scale"), f"must be a finite non-zero number, got {scale}")
    mass_as_force = t.get("mass_as_force")
    if mass_as_force and prefix != "F":
        t.fail(t.key("mass_as_force"), f"only a force channel (F:) reads a mass as its weight, "
               f"not {channel!r}")
    t.done()
    return ColumnSpec(channel=channel, unit=unit, scale=None if scale is None else float(scale),
                      mass_as_force=mass_as_force)


def _quoted(key: str) -> str:
    """A key as TOML writes it in a dotted path (bare when it can be)."""
    return key if key.replace("_", "").replace("-", "").isalnum() and key.isascii() else f'"{key}"'
