"""Read a CSV record — bridgeid's own format or a DAQ's export — into t and channels (SI).

Parsing is pandas's C engine (``pandas.read_csv(engine="c")``): it tokenises quoted fields, any
of CR, LF and CRLF, and a decimal comma, at tens of millions of cells a second. pandas rather
than pyarrow.csv or polars because pandas is already a dependency and its C parser has the one
option DAQ files need that the others lack (``decimal=","``); one thread is plenty at that speed.
The layout it is told comes from :mod:`.sniff`, the columns from :mod:`.columns`.

Strictness: every cell read is a plain decimal (``-1.5``, ``2e-3``, ``1,5`` in a decimal-comma
file; not ``1_0``, hex floats, ``nan``, an empty cell or text), every row has the header's
width, no field exceeds :data:`FIELD_LIMIT` characters, time strictly increases on a grid
uniform within 1 %. The fast path parses the columns read straight to float64 (the C parser
refuses what the regex below refuses); if it fails or meets a NaN/inf, the slow path re-reads
the cells as strings and validates each column with the regex, vectorised, to name the first
offending row (its line number in the file) and column. Blank lines are skipped.
"""

from __future__ import annotations

import csv
import io
import re
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.core.csvimport import sniff as sn
from pipeline.core.csvimport import toa5
from pipeline.core.csvimport.columns import Column, ColumnPlan, plan
from pipeline.core.csvimport.record import Record
from pipeline.core.errors import DataError
from pipeline.core.files import read_bytes_limited
from pipeline.core.site.imports import ImportSettings
from pipeline.core.timestamps import from_excel_days, from_stamps, iso, looks_like_excel_days

FIELD_LIMIT = 131_072  # characters in one field (the csv module's default limit)
#: Largest CSV record read: 512 MiB, about 12 million rows of three channels. Measured: a
#: 208 MB file of 5 million rows peaks at 1.18 GB resident while it is read.
MAX_FILE_BYTES = 512 * 2**20
_STRICT = {mark: re.compile(r"\s*" + rx + r"\s*") for mark, rx in sn.NUMBER_PATTERN.items()}
_COMMENT = re.compile(r"(?m)^[ \t]*#[^\r\n]*")
_NONFINITE = {"nan", "inf", "-inf", "+inf", "infinity", "-infinity", "+infinity"}


def read_record(path: str | Path, settings: ImportSettings | None = None) -> Record:
    """Read and validate a CSV record (module doc); DataError/ConfigError name file, row,
    column."""
    path = Path(path)
    raw = read_bytes_limited(path, MAX_FILE_BYTES, "a CSV record", DataError,
                             hint="reading takes about 6 times its size in memory: cut it to "
                                  "the passage")
    size = len(raw)
    try:
        return parse_bytes(raw, str(path), settings)
    except MemoryError:
        raise DataError(f"{path}: not enough memory to read its {size} bytes") from None


def parse_bytes(raw: bytes, path: str, settings: ImportSettings | None = None) -> Record:
    """:func:`read_record` on a file's bytes; ``path`` names it in messages and the record."""
    if not raw.strip():
        raise DataError(f"{path}: empty file, expected a header row")
    settings = settings or ImportSettings()
    decoded = sn.decode(raw, path)
    extra = []
    if toa5.is_toa5(decoded.text):
        layout, note = toa5.layout(decoded.text, path)
        extra.append(note)
        if settings.time is None:
            settings = replace(settings, time="TIMESTAMP")
    else:
        layout = sn.sniff(decoded.text, path)
    body = decoded.text[layout.offset:].rstrip(" \t\r\n")
    end = sn.LINE_END.search(body)
    first_row = sn.cells(body[:end.start() if end else len(body)], layout.delimiter,
                         layout.delimiter != "ws")
    cols = plan(path, layout.names, layout.units, layout.ncol, settings, first_row)
    if "#" in body and _COMMENT.search(body):
        # A comment line becomes a blank line: skipped, and line numbers stay the file's.
        n = len(_COMMENT.findall(body))
        body = _COMMENT.sub("", body).rstrip(" \t\r\n")
        extra.append(f"{path}: skipped {n} comment line(s) ('#') among the data")
    used = list(cols.channels) if cols.time_text else [cols.time, *cols.channels]
    values, lines = _parse(path, body, layout, used, _long_line(raw))
    start, where = None, f"{path}: column {cols.time.name!r}"
    if cols.time_text:
        stamps = _text_column(body, layout, cols.time.index)[lines - (layout.data_line + 1)]
        t, start, zoned = from_stamps(stamps, where, lines, settings.timezone)
        extra.append(f"{path}: time from the ISO-8601 time stamps of column {cols.time.name!r} "
                     + ("(with their zone offset)" if zoned else
                        f"(zone-less, read in {settings.timezone} from import.timezone)")
                     + f", starting {iso(start)}")
        values = np.column_stack([np.zeros(len(t)), values])  # time's place, as below
    elif settings.time_format == "excel_days":
        t, start = from_excel_days(values[:, 0], where, settings.timezone)
        extra.append(f"{path}: time from Excel serial days in column {cols.time.name!r} "
                     f"(import.time_format, zone {settings.timezone}), starting {iso(start)}, "
                     "rounded to whole µs")
    else:
        t = cols.time.unit.apply(values[:, 0])
        if not cols.time.unit.unit and looks_like_excel_days(t):
            raise DataError(f"{where}: {float(t[0])!r} with a step of {float(t[1] - t[0]):.3g} "
                            "s looks like Excel serial days read as seconds: set "
                            "import.time_format = \"excel_days\" (and import.timezone)")
    _check_time(path, t, lines, cols.time.name)
    channels = {c.channel: c.unit.apply(values[:, k + 1]) for k, c in enumerate(cols.channels)}
    return Record(path, t, channels, _notes(path, decoded, layout, cols) + extra, start)


def _text_column(body: str, layout: sn.Layout, j: int) -> np.ndarray:
    """Column j's cells as text, one per line of the body (blank lines included)."""
    df = pd.read_csv(io.StringIO(body), dtype=str, names=range(layout.ncol + 1),
                     **_options(layout))
    return df[j].to_numpy(dtype=object)


def _notes(path: str, decoded: sn.Decoded, layout: sn.Layout, cols: ColumnPlan) -> list[str]:
    notes = list(cols.notes)
    own = (decoded.encoding.startswith("utf-8") and layout.delimiter == "," and layout.names
           and layout.units is None and layout.skipped == 0 and not layout.trailing)
    if not own:
        delim = {"\t": "tab", "ws": "whitespace"}.get(layout.delimiter, repr(layout.delimiter))
        units = ", ".join(f"{c.name!r} in {c.unit.unit}" for c in [cols.time, *cols.channels]
                          if c.unit.unit)
        notes.insert(0, f"{path}: read as {decoded.encoding}, {delim}-separated, decimal "
                        f"{layout.decimal!r}, {layout.skipped} preamble line(s), "
                        f"{'a row of names' if layout.names else 'no row of names'}"
                        f"{' and a units row' if layout.units else ''}"
                        f"{', a trailing delimiter' if layout.trailing else ''}"
                        + (f"; units: {units}" if units else ""))
    return notes


def _long_line(raw: bytes) -> bool:
    """Whether any line is longer than FIELD_LIMIT bytes (then fields are measured exactly)."""
    arr = np.frombuffer(raw, dtype=np.uint8)

    def longest(ends: np.ndarray) -> int:
        return int(np.diff(np.concatenate(([-1], ends, [arr.size]))).max())

    # LF first, one mask at a time (a mask is as large as the file); CR only when a file's
    # LF-separated lines are long (CR line ends, or a long line indeed).
    if longest(np.flatnonzero(arr == 10)) <= FIELD_LIMIT:
        return False
    return longest(np.flatnonzero((arr == 10) | (arr == 13))) > FIELD_LIMIT


def _options(layout: sn.Layout) -> dict:
    sep = r"\s+" if layout.delimiter == "ws" else layout.delimiter
    return {"sep": sep, "header": None, "engine": "c", "skip_blank_lines": False,
            "na_filter": False, "quotechar": '"', "index_col": False}


def _parse(path: str, body: str, layout: sn.Layout, used: list[Column],
           long_line: bool) -> tuple[np.ndarray, np.ndarray]:
    """(values of the used columns, one row per sample; each row's line number in the file)."""
    idx = [c.index for c in used]
    if not long_line and body:
        # Columns not read are parsed as text (never refused); a short row leaves its last
        # cell empty ('' as text, an error as a number), so that column is checked for ''.
        # One column more than the data's: a trailing delimiter's empty field, and any row one
        # value too wide, land there (pandas drops a wider first row's extra field otherwise).
        dtype = {j: (np.float64 if j in idx else str) for j in range(layout.ncol + 1)}
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error", pd.errors.ParserWarning)
                # Bytes, not a StringIO: the C parser reads UTF-8 bytes as they are, where a
                # StringIO holds 4 bytes a character (a 200 MB file took 1.7 GB).
                df = pd.read_csv(io.BytesIO(body.encode("utf-8")), names=range(layout.ncol + 1),
                                 dtype=dtype, decimal=layout.decimal, encoding="utf-8",
                                 **_options(layout))
            values = df[idx].to_numpy(dtype=np.float64)
            last = df[layout.ncol - 1]
            short = last.dtype == object and bool((last == "").any())
            wide = bool((df[layout.ncol] != "").any())
            if np.isfinite(values).all() and len(values) >= 2 and not (short or wide):
                return values, np.arange(len(values)) + layout.data_line + 1
        except (ValueError, pd.errors.ParserError, pd.errors.ParserWarning, OverflowError):
            pass  # the slow path names the row and column
    return _validated(path, body, layout, used)


def _validated(path: str, body: str, layout: sn.Layout,
               used: list[Column]) -> tuple[np.ndarray, np.ndarray]:
    """The slow path: cells as strings, each column checked with the strict regex."""
    first = layout.data_line + 1  # 1-based line number of the body's first line
    width = layout.ncol + 1  # as in the fast path
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", pd.errors.ParserWarning)
            df = pd.read_csv(io.StringIO(body), dtype=str, names=range(width),
                             **_options(layout))
    except pd.errors.ParserError as exc:
        m = re.search(r"Expected (\d+) fields in line (\d+), saw (\d+)", str(exc))
        if m:
            raise DataError(f"{path}: row {first + int(m[2]) - 1}: {m[3]} values, header has "
                            f"{layout.ncol}") from None
        raise DataError(f"{path}: row {first}: cannot be parsed: {exc}") from None
    except (ValueError, OverflowError, pd.errors.ParserWarning) as exc:
        raise DataError(f"{path}: row {first}: cannot be parsed: {exc}") from None
    if df.empty:
        raise DataError(f"{path}: 0 data rows; need at least 2")
    rows = df.to_numpy(dtype=object)
    for j in range(width):
        long = df[j].str.len().to_numpy() > FIELD_LIMIT
        if long.any():
            raise DataError(f"{path}: row {first + int(np.argmax(long))}: field larger than "
                            f"field limit ({FIELD_LIMIT})")
    strict = _STRICT[layout.decimal]
    good = np.column_stack([df[c.index].str.fullmatch(strict).to_numpy(dtype=bool)
                            for c in used] + [(df[layout.ncol] == "").to_numpy()])
    blank = np.zeros(len(df), dtype=bool)
    body_lines = None
    for i in np.flatnonzero(~good.all(axis=1)):
        if body_lines is None:
            body_lines = sn.LINE_END.split(body)
        line = body_lines[i] if i < len(body_lines) else ""
        if not line.strip():
            blank[i] = True
            continue
        _raise_cell(path, first + int(i), line, layout, used, rows[i], good[i])
    keep = ~blank
    if keep.sum() < 2:
        raise DataError(f"{path}: {int(keep.sum())} data rows; need at least 2")
    cells = df.loc[keep, [c.index for c in used]]
    if layout.decimal == ",":
        cells = cells.apply(lambda s: s.str.replace(",", ".", regex=False))
    values = cells.astype(np.float64).to_numpy()
    lines = np.flatnonzero(keep) + first
    bad = ~np.isfinite(values)
    if bad.any():
        i, k = np.argwhere(bad)[0]
        raise DataError(f"{path}: row {int(lines[i])}, column {used[k].name!r}: "
                        f"{cells.iloc[i, k].strip()} is not a finite number")
    return values, lines


def _raise_cell(path: str, lineno: int, line: str, layout: sn.Layout, used: list[Column],
                row, good) -> None:
    """Raise the error of one row that failed validation: its width, else its first bad cell."""
    if layout.delimiter == "ws":
        n = len(line.split())
    else:
        n = len(next(csv.reader([line], delimiter=layout.delimiter)))
    n -= 1 if n == layout.ncol + 1 and line.rstrip().endswith(layout.delimiter) else 0
    if n != layout.ncol:
        raise DataError(f"{path}: row {lineno}: {n} values, header has {layout.ncol}")
    k = int(np.argmin(good))
    if k == len(used):  # the column beyond the data's is not empty
        raise DataError(f"{path}: row {lineno}: {layout.ncol + 1} values, header has "
                        f"{layout.ncol}")
    cell = str(row[used[k].index]).strip()
    if cell.lower() in _NONFINITE:
        raise DataError(f"{path}: row {lineno}, column {used[k].name!r}: {cell} is not a finite "
                        "number")
    raise DataError(f"{path}: row {lineno}, column {used[k].name!r}: not a number: {cell!r}")


def _check_time(path: str, t: np.ndarray, lines: np.ndarray, name: str) -> None:
    """Time strictly increasing and uniform within 1 % (a gap must not be bridged silently)."""
    dt = np.diff(t)
    bad = np.nonzero(~(dt > 0))[0]
    if len(bad):
        i = int(bad[0])
        # float(): a numpy scalar's repr reads "np.float64(…)" in a message.
        raise DataError(f"{path}: row {int(lines[i + 1])}, column {name!r}: time "
                        f"{float(t[i + 1])!r} s does not increase (previous row has "
                        f"{float(t[i])!r} s)")
    med = float(np.median(dt))
    jitter = np.nonzero(np.abs(dt - med) > 0.01 * med)[0]
    if len(jitter):
        i = int(jitter[0])
        raise DataError(f"{path}: row {int(lines[i + 1])}, column {name!r}: step "
                        f"{float(dt[i])!r} s differs from the sample interval {med!r} s by more "
                        "than 1 % (resample to a uniform grid; a gap in the record must not be "
                        "bridged silently)")
