"""CSV records as DAQ software exports them.

Format: a header row; ``t`` in s, strictly increasing and uniformly sampled; ``w:<sensor>``
displacement in m (positive downward); ``e:<sensor>`` strain; ``F:<axle or pulse>`` force in N;
``x:<vehicle>`` front-axle position in m; ``T:<sensor>`` temperature in °C (for the
environmental trend over a series of passages); ``h:<detector>`` an axle detector's hit flag
(an ``[[axle_detectors]]`` id; a run of non-zero samples is one axle on it). Every value must be a finite number written
as a plain decimal (``-1.5``, ``2e-3``; not Python's ``1_0`` or hex floats, which ``float()``
would take): a NaN, an empty cell or text is an error naming the file, the row (line number in
the file) and the column. So is a file that is not UTF-8 (naming the line and the byte) and a
cell over the csv module's field limit. Nothing is dropped silently.
"""

from __future__ import annotations

import csv
import io
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.core.errors import DataError

_DECIMAL = re.compile(r"\s*[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?\s*")
PREFIXES = {"w": "displacement (m)", "e": "strain (1)", "F": "force (N)", "x": "position (m)",
            "T": "temperature (°C)", "h": "axle hit flag (non-zero while an axle is on the detector)"}


@dataclass(frozen=True)
class Record:
    """A loaded record: t (s) and channels by name, with the file it came from."""

    path: str
    t: np.ndarray
    channels: dict[str, np.ndarray]


def read_csv(path: str | Path) -> Record:
    """Read and validate a CSV record."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DataError(f"{path}: cannot read: {exc.strerror}") from exc
    try:
        text = raw.decode("utf-8").removeprefix("\ufeff")  # a BOM is not a column name
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise DataError(f"{path}: row {line}: byte 0x{raw[exc.start]:02X} at offset {exc.start} "
                        "is not UTF-8 (export the file as UTF-8)") from None
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        rows, header = _rows(path, reader)
    except csv.Error as exc:  # e.g. a field over the limit (131 072 characters)
        raise DataError(f"{path}: row {reader.line_num}: {exc}") from None
    return _record(path, header, rows)


def _rows(path: Path, reader) -> tuple[list[list[float]], list[str]]:
    """The header (checked) and the rows of numbers, each cell checked (see module doc)."""
    try:
        header = next(reader)
    except StopIteration:
        raise DataError(f"{path}: empty file, expected a header row") from None
    header = [h.strip() for h in header]
    _check_header(path, header)
    ncol = len(header)
    rows = []
    for lineno, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != ncol:
            raise DataError(f"{path}: row {lineno}: {len(row)} values, header has {ncol}")
        values = []
        for col, cell in zip(header, row):
            try:
                if _DECIMAL.fullmatch(cell) is None and cell.strip().lower() not in (
                        "nan", "inf", "-inf", "+inf"):
                    raise ValueError(cell)
                v = float(cell)
            except ValueError:
                raise DataError(f"{path}: row {lineno}, column {col!r}: not a number: "
                                f"{cell.strip()!r}") from None
            if not math.isfinite(v):
                raise DataError(f"{path}: row {lineno}, column {col!r}: {cell.strip()} is "
                                "not a finite number")
            values.append(v)
        rows.append(values)
    return rows, header


def _record(path: Path, header: list[str], rows: list[list[float]]) -> Record:
    """The record, once the time column is strictly increasing and uniform."""
    if len(rows) < 2:
        raise DataError(f"{path}: {len(rows)} data rows; need at least 2")
    data = np.asarray(rows, dtype=np.float64)
    t = data[:, 0]
    dt = np.diff(t)
    bad = np.nonzero(dt <= 0)[0]
    if len(bad):
        i = int(bad[0])
        # float(): a numpy scalar's repr reads "np.float64(…)" in a message.
        raise DataError(f"{path}: row {i + 3}, column 't': time {float(t[i + 1])!r} s does not "
                        f"increase (previous row has {float(t[i])!r} s)")
    med = float(np.median(dt))
    jitter = np.nonzero(np.abs(dt - med) > 0.01 * med)[0]
    if len(jitter):
        i = int(jitter[0])
        raise DataError(f"{path}: row {i + 3}, column 't': step {float(dt[i])!r} s differs from "
                        f"the sample interval {med!r} s by more than 1 % (resample to a uniform "
                        "grid; a gap in the record must not be bridged silently)")
    return Record(str(path), t, {name: data[:, j] for j, name in enumerate(header) if j > 0})


def _check_header(path: Path, header: list[str]) -> None:
    if not header or header[0] != "t":
        raise DataError(f"{path}: row 1, column 1: the first column must be 't' (time in s), "
                        f"got {header[0] if header else ''!r}")
    seen = set()
    for j, name in enumerate(header[1:], start=2):
        prefix, sep, ident = name.partition(":")
        if not sep or prefix not in PREFIXES or not ident:
            raise DataError(f"{path}: row 1, column {j}: {name!r} is not a channel name "
                            f"(expected one of {', '.join(p + ':<id>' for p in PREFIXES)})")
        if name in seen:
            raise DataError(f"{path}: row 1, column {j}: duplicate column {name!r}")
        seen.add(name)


def write_csv(path: str | Path, t: np.ndarray, channels: dict[str, np.ndarray]) -> None:
    """Write a record in the same format (full float precision)."""
    names = list(channels)
    data = np.column_stack([t] + [channels[n] for n in names])
    with Path(path).open("w", newline="", encoding="utf-8") as fh:
        fh.write(",".join(["t"] + names) + "\n")
        np.savetxt(fh, data, delimiter=",", fmt="%.17g")
