"""A campaign's manifest: one passage (a record in any DAQ format) or one MCAP log per row.

Format (CSV, UTF-8 with or without a BOM, a header row; read with pandas, every cell as text so
nothing is guessed):

- ``file`` (required): the record, relative to the manifest's folder; ``.mcap`` is a log whose
  passages are re-identified as when it was recorded (its own site and absolute times), any
  other file one passage in any format ``bridgeid identify`` reads (CSV, TOA5, TDMS, MDF4,
  Parquet, HDF5, …: docs/daq-files.md);
- ``start``: ISO 8601 time of the record's t = 0 with its UTC offset (``2026-06-01T08:00:00Z``,
  ``…+02:00``): passages are put on one clock (UTC) for the time of day; empty for a log, and
  may be empty for a record that carries its own start (time stamps, TDMS ``wf_start_time``,
  an MDF header: the row fails, saying so, if it does not);
- ``vehicle``: the ``[[vehicles]]`` id of the site that crossed (the site is restricted to it);
  empty for a log;
- ``T`` (optional column): air temperature, °C; empty: the mean of the record's ``T:`` channels.

Any other column, a missing required cell, an unknown vehicle, a file that does not exist, a
time without an offset or a T that is not a number is an error naming the manifest, the row
(its line in the file) and the column.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import pandas as pd

from pipeline.core.errors import ConfigError
from pipeline.core.files import read_text_limited
from pipeline.core.site.config import SiteConfig

COLUMNS = ("file", "start", "vehicle", "T")
#: Largest manifest read, bytes: a row is a file name and a time, so about 400 000 rows.
MAX_MANIFEST_BYTES = 32 * 2**20
REQUIRED = ("file", "start", "vehicle")


@dataclass(frozen=True)
class ManifestRow:
    """One row: its line in the manifest, the file (resolved), the UTC start of a CSV record
    (None for a log), the vehicle id (None for a log), and T (°C) if given."""

    line: int
    file: Path
    name: str  # as written in the manifest
    start: datetime | None
    vehicle: str | None
    T: float | None

    @property
    def is_log(self) -> bool:
        return self.file.suffix.lower() == ".mcap"


def read_manifest(path: str | Path, site: SiteConfig) -> list[ManifestRow]:
    """Read and validate a manifest against the site (module docstring)."""
    path = Path(path)
    if not path.exists() and not path.is_symlink():
        raise ConfigError(f"{path}: no such manifest")
    # utf-8-sig: a BOM is allowed; other bytes that are not UTF-8 are named by line and offset
    text = read_text_limited(path, MAX_MANIFEST_BYTES, "a campaign manifest",
                             encoding="utf-8-sig")
    try:
        frame = pd.read_csv(io.StringIO(text), dtype=str, keep_default_na=False,
                            skip_blank_lines=False, skipinitialspace=True)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such manifest") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError,
            OSError) as exc:
        raise ConfigError(f"{path}: not a readable CSV manifest: {exc}") from None
    header = [str(c).strip() for c in frame.columns]
    for j, col in enumerate(header, start=1):
        if col not in COLUMNS:
            raise ConfigError(f"{path}: row 1, column {j}: unknown column {col!r} (expected "
                              f"{', '.join(COLUMNS)})")
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise ConfigError(f"{path}: row 1: missing column(s) {', '.join(missing)} (expected "
                          f"{', '.join(COLUMNS)}; T is optional)")
    frame.columns = header
    rows = []
    for i, rec in enumerate(frame.to_dict("records")):
        cells = {k: str(v).strip() for k, v in rec.items()}
        if not any(cells.values()):
            continue  # a blank line
        rows.append(_row(path, i + 2, cells, site))
    if not rows:
        raise ConfigError(f"{path}: no passages listed")
    return rows


def _row(path: Path, line: int, cells: dict[str, str], site: SiteConfig) -> ManifestRow:
    def fail(col: str, why: str):
        raise ConfigError(f"{path}: row {line}, column {col!r}: {why}")

    name = cells["file"]
    if not name:
        fail("file", "empty (the record, relative to the manifest)")
    file = (path.parent / name).resolve()
    if not file.is_file():
        fail("file", f"{name!r}: no such file ({file})")
    T = None
    if cells.get("T"):
        try:
            T = float(cells["T"])
        except ValueError:
            fail("T", f"not a number: {cells['T']!r} (°C)")
        if not math.isfinite(T) or not -80.0 <= T <= 80.0:
            fail("T", f"{cells['T']} °C is not an air temperature")
    if file.suffix.lower() == ".mcap":
        for col in ("start", "vehicle"):
            if cells.get(col):
                fail(col, "leave it empty for an MCAP log: its passages carry their own "
                     "times and vehicles")
        return ManifestRow(line, file, name, None, None, T)
    # Empty: the record's own start (time stamps, a TDMS wf_start_time), read by the worker.
    start = _start(cells["start"], lambda why: fail("start", why)) if cells["start"] else None
    vid = cells["vehicle"]
    known = [v.id for v in site.vehicles]
    if vid not in known:
        fail("vehicle", f"{vid!r} is not a [[vehicles]] id of {site.path} (declared: "
             f"{', '.join(known) or 'none'})")
    return ManifestRow(line, file, name, start, vid, T)


def _start(text: str, fail) -> datetime:
    if not text:
        fail("empty (ISO 8601 time of the record's t = 0, e.g. 2026-06-01T08:00:00Z)")
    try:
        when = datetime.fromisoformat(text)
    except ValueError:
        fail(f"{text!r} is not an ISO 8601 time (e.g. 2026-06-01T08:00:00Z)")
    if when.tzinfo is None:
        fail(f"{text!r} has no UTC offset: write …Z or …+02:00 so every passage is on one "
             "clock")
    return when.astimezone(UTC)
