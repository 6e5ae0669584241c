"""Binary DAQ files → :class:`Grid` s: named columns on one time base, with their units and the
time base as the file's own metadata gives them.

Each reader returns one grid per time base in the file (a TDMS file whose displacement is at
200 Hz and its axle detector at 1 kHz has two), each with a time column: the file's own (an MDF
master channel, an HDF5 ``t``/``time`` dataset, a Parquet/Arrow time stamp or ``t`` column) or,
where the file gives the base as metadata (TDMS ``wf_increment``, HDF5 ``dt``/``sample_rate``),
one built from it and named ``t``. Units come from the metadata (TDMS ``unit_string``, MDF
channel units, Arrow field metadata ``unit``/``units``, HDF5 attributes ``unit``/``units``);
every grid's ``notes`` say what was read from where. The columns are then mapped as a CSV's are
(:mod:`pipeline.core.csvimport.columns`, by :mod:`.table`).
"""

from __future__ import annotations

import gc
import logging
import sys
from dataclasses import dataclass, field
from datetime import UTC, datetime

import numpy as np

from pipeline.core.daqfiles.detect import require
from pipeline.core.errors import DataError


@dataclass
class Grid:
    """Columns sharing one time base. ``where``: the file (and group) for messages; ``units``:
    one per column ('' where the file says none); ``start``: the instant of time 0 (UTC) where
    the file says it; ``zoned``: a datetime64 time column is UTC (else local, see
    ``[import] timezone``)."""

    where: str
    names: list[str]
    units: list[str]
    columns: list[np.ndarray]
    start: datetime | None = None
    zoned: bool = True
    notes: list[str] = field(default_factory=list)

    def add(self, name: str, unit: str, values: np.ndarray, first: bool = False) -> None:
        at = 0 if first else len(self.names)
        self.names.insert(at, name)
        self.units.insert(at, unit)
        self.columns.insert(at, np.asarray(values))


class _Caught(logging.Handler):
    """Keeps the warnings a library logs while it reads a file."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def _text(value) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    return "" if value is None else str(value)


def _utc(moment: datetime) -> datetime:
    """An instant as aware UTC; a naive one is taken as UTC (MDF and TDMS store UTC)."""
    return moment.replace(tzinfo=UTC) if moment.tzinfo is None else moment.astimezone(
        UTC)


def _datetime64(value) -> datetime:
    ns = int(np.datetime64(value, "ns").astype(np.int64))
    return datetime.fromtimestamp(ns // 1000 / 1e6, tz=UTC)


def read_tdms(path: str) -> list[Grid]:
    """A TDMS file's channels, one grid per (``wf_increment``, length, ``wf_start_time``)."""
    nptdms = require("tdms", path)
    # npTDMS reads what it can of a cut file and only logs it: such a file is refused here.
    # Its own console handler would print them above the one error: quiet while reading.
    caught = _Caught()
    log = logging.getLogger("nptdms")
    log.addHandler(caught)
    console = getattr(getattr(nptdms, "log", None), "log_manager", None)
    console = getattr(console, "console_handler", None)
    level = console.level if console is not None else None
    if console is not None:
        console.setLevel(logging.CRITICAL + 1)
    try:
        f = nptdms.TdmsFile.read(path)
    except Exception as exc:  # npTDMS raises ValueError/KeyError/struct.error on a bad file
        raise DataError(f"{path}: not a readable TDMS file: {type(exc).__name__}: {exc}") from exc
    finally:
        log.removeHandler(caught)
        if console is not None:
            console.setLevel(level)
    if caught.messages:
        raise DataError(f"{path}: a truncated or damaged TDMS file ({caught.messages[0]})")
    chans = [(g.name, c) for g in f.groups() for c in g.channels()]
    if not chans:
        raise DataError(f"{path}: a TDMS file without channels")
    counts: dict[str, int] = {}
    for _, c in chans:
        counts[c.name] = counts.get(c.name, 0) + 1
    grids: dict[tuple, Grid] = {}
    for group, c in chans:
        p = c.properties
        name = c.name if counts[c.name] == 1 else f"{group}/{c.name}"
        if "wf_increment" not in p:
            raise DataError(f"{path}: channel {name!r}: no wf_increment property (the "
                            "sample interval, s): a TDMS channel without its time base")
        dt = float(p["wf_increment"])
        start = _datetime64(p["wf_start_time"]) if "wf_start_time" in p else None
        offset = float(p.get("wf_start_offset", 0.0))
        key = (dt, start, offset)
        if key in grids and len(c) != len(grids[key].columns[0]):
            raise DataError(f"{path}: channel {name!r}: {len(c)} samples, "
                            f"{grids[key].names[1]!r} on the same time base has "
                            f"{len(grids[key].columns[0])} (a truncated file?)")
        if key not in grids:
            grid = Grid(f"{path} (TDMS, {1 / dt:g} Hz)", [], [], [], start)
            grid.add("t", "s", offset + np.arange(len(c)) * dt)
            grid.notes.append(f"{grid.where}: time from wf_increment {dt:g} s"
                              + (f", start from wf_start_time {start.isoformat()}"
                                 if start else ", no wf_start_time"))
            grids[key] = grid
        grid = grids[key]
        unit = _text(p.get("unit_string", ""))
        grid.add(name, unit, c[:])
        if unit:
            grid.notes.append(f"{grid.where}: {name!r} in {unit} (unit_string)")
    return list(grids.values())


def read_mdf(path: str) -> list[Grid]:
    """An MDF4 file's channel groups, each with its master channel as time (s from the header's
    start time)."""
    asammdf = require("mdf", path)
    why = None
    # asammdf's half-built object complains from __del__ when a bad file is refused: let it be
    # collected here, quietly, so that the user sees the one error below.
    hook, sys.unraisablehook = sys.unraisablehook, lambda _: None
    try:
        try:
            mdf = asammdf.MDF(path)
        except Exception as exc:  # noqa: BLE001 - asammdf raises many types on a bad file
            why = f"{type(exc).__name__}: {exc}"
        gc.collect()
    finally:
        sys.unraisablehook = hook
    if why is not None:
        raise DataError(f"{path}: not a readable MDF file: {why}")
    try:
        start = _utc(mdf.header.start_time)
        out = []
        for i, group in enumerate(mdf.groups):
            master = np.asarray(mdf.get_master(i), dtype=np.float64)
            signals = [(j, ch) for j, ch in enumerate(group.channels) if ch.channel_type != 2]
            if not signals or master.size == 0:
                continue
            grid = Grid(f"{path} (MDF group {i})", [], [], [], start)
            grid.add("t", "s", master)
            names = []
            for j, ch in signals:
                sig = mdf.get(group=i, index=j)
                grid.add(sig.name, _text(sig.unit), np.asarray(sig.samples))
                names.append(f"{sig.name!r}" + (f" in {sig.unit}" if sig.unit else ""))
            grid.notes.append(f"{grid.where}: time from its master channel, start from the "
                              f"header's start time {start.isoformat()}; {', '.join(names)} "
                              "(channel units)")
            out.append(grid)
    finally:
        mdf.close()
    if not out:
        raise DataError(f"{path}: an MDF file without channels")
    return out


def read_arrow(path: str, fmt: str) -> list[Grid]:
    """A Parquet or Arrow IPC (Feather) table: columns with their field metadata's unit; a time
    stamp column is the time (UTC when typed with a zone)."""
    pa = require(fmt, path)
    try:
        if fmt == "parquet":
            import pyarrow.parquet as pq

            table = pq.read_table(path)
        else:
            from pyarrow import feather

            table = feather.read_table(path)
    except Exception as exc:  # ArrowInvalid and OSError on a bad file
        raise DataError(f"{path}: not a readable {fmt} file: {type(exc).__name__}: "
                        f"{exc}") from exc
    grid = Grid(f"{path} ({'Parquet' if fmt == 'parquet' else 'Arrow'})", [], [], [])
    units = []
    for fld, col in zip(table.schema, table.columns):
        meta = {_text(k): _text(v) for k, v in (fld.metadata or {}).items()}
        unit = meta.get("unit", meta.get("units", ""))
        if pa.types.is_timestamp(fld.type):
            grid.zoned = fld.type.tz is not None
            values = col.cast(pa.timestamp("ns", tz=fld.type.tz)).to_numpy().astype(
                "datetime64[ns]")
            grid.add(fld.name, "", values)
            grid.notes.append(f"{grid.where}: {fld.name!r}: time stamps ({fld.type})")
            continue
        if not (pa.types.is_floating(fld.type) or pa.types.is_integer(fld.type)
                or pa.types.is_boolean(fld.type)):
            grid.add(fld.name, unit, np.zeros(0))  # not numbers: read only if mapped (an error)
            continue
        if col.null_count:
            i = int(np.argmax(col.is_null().to_numpy(zero_copy_only=False)))
            raise DataError(f"{path}: column {fld.name!r}, row {i + 1}: a null value")
        grid.add(fld.name, unit, col.to_numpy())
        if unit:
            units.append(f"{fld.name!r} in {unit}")
    if units:
        grid.notes.append(f"{grid.where}: units from field metadata: {', '.join(units)}")
    return [grid]


def read_hdf5(path: str) -> list[Grid]:
    """An HDF5 file's 1-D numeric datasets (the root's, else the one group's that has them),
    with ``unit``/``units`` attributes; time from a ``t``/``time`` dataset or the group's
    ``dt`` (s) or ``sample_rate`` (Hz) attribute, start from a ``start_time`` attribute
    (ISO-8601)."""
    h5py = require("hdf5", path)
    try:
        f = h5py.File(path, "r")
    except Exception as exc:  # OSError on a bad file
        raise DataError(f"{path}: not a readable HDF5 file: {exc}") from exc
    with f:
        groups = [f] + [g for g in f.values() if isinstance(g, h5py.Group)]
        found = [(g, [d for d in g.values() if isinstance(d, h5py.Dataset) and d.ndim == 1])
                 for g in groups]
        found = [(g, ds) for g, ds in found if ds]
        if not found:
            raise DataError(f"{path}: an HDF5 file without 1-D datasets (channels)")
        if len(found) > 1 and found[0][0] is not f:
            raise DataError(f"{path}: channels in several groups "
                            f"({', '.join(g.name for g, _ in found)}): keep one passage's "
                            "channels in one group")
        group, datasets = found[0]
        grid = Grid(f"{path} (HDF5 {group.name})", [], [], [])
        attrs = {k: group.attrs[k] for k in group.attrs}
        if "start_time" in attrs:
            text = _text(attrs["start_time"])
            try:
                grid.start = _utc(datetime.fromisoformat(text))
            except ValueError:
                raise DataError(f"{path}: attribute {group.name}start_time: not an ISO-8601 "
                                f"time: {text!r}") from None
            if datetime.fromisoformat(text).tzinfo is None:
                raise DataError(f"{path}: attribute start_time {text!r} has no zone offset "
                                "(write it as UTC, '…Z' or '+00:00')")
        units = []
        for d in datasets:
            name = d.name.rsplit("/", 1)[-1]
            unit = _text(d.attrs.get("unit", d.attrs.get("units", "")))
            if not np.issubdtype(d.dtype, np.number) and d.dtype != bool:
                grid.add(name, unit, np.zeros(0))
                continue
            grid.add(name, unit, d[()])
            if unit:
                units.append(f"{name!r} in {unit}")
        has_time = any(n in ("t", "time", "Time") for n in grid.names)
        how = "its time dataset" if has_time else None
        if not has_time:
            n = max(len(c) for c in grid.columns)
            if "dt" in attrs:
                dt = float(attrs["dt"])
                how = f"attribute dt = {dt:g} s"
            elif "sample_rate" in attrs:
                dt = 1.0 / float(attrs["sample_rate"])
                how = f"attribute sample_rate = {float(attrs['sample_rate']):g} Hz"
            else:
                dt = None
            if dt is not None:
                grid.add("t", "s", np.arange(n) * dt, first=True)
        grid.notes.append(f"{grid.where}: time from {how or 'the column import.time names'}"
                          + (f", start from attribute start_time {grid.start.isoformat()}"
                             if grid.start else "")
                          + (f"; units from attributes: {', '.join(units)}" if units else ""))
    return [grid]


#: TOB1 field types → numpy dtypes (Campbell Scientific: little-endian, but FP2 big-endian).
TOB1_TYPES = {"IEEE4": "<f4", "IEEE8": "<f8", "IEEE4L": "<f4", "IEEE8L": "<f8", "ULONG": "<u4",
              "LONG": "<i4", "UINT4": "<u4", "INT4": "<i4", "UINT2": "<u2", "INT2": "<i2",
              "SHORT": "<i2", "USHORT": "<u2", "BOOL": "u1", "BOOL4": "<u4", "FP2": ">u2",
              "IEEE4B": ">f4", "IEEE8B": ">f8", "UINT4B": ">u4", "INT4B": ">i4"}
_TOB1_EPOCH = np.datetime64("1990-01-01T00:00:00", "ns")  # the loggers' clock origin


def fp2(raw: np.ndarray) -> np.ndarray:
    """Campbell FP2 (big-endian uint16: sign, 2-bit decimal exponent, 13-bit mantissa) → float:
    (−1)^s · m / 10^e; the mantissas 8190 and 8191 at exponent 0 are NaN and ±inf."""
    raw = np.asarray(raw, dtype=np.uint16)
    sign = np.where(raw & 0x8000, -1.0, 1.0)
    exp = (raw >> 13) & 0x3
    mant = (raw & 0x1FFF).astype(np.float64)
    out = sign * mant / 10.0 ** exp
    special = exp == 0
    out[special & (mant == 8191)] = sign[special & (mant == 8191)] * np.inf
    out[special & (mant == 8190)] = np.nan
    return out


def read_tob1(path: str) -> list[Grid]:
    """A Campbell Scientific TOB1 file: five quoted header lines (file, names, units,
    processing, types) and fixed-size binary records; time from ``SECONDS`` and
    ``NANOSECONDS`` (since 1990-01-01 on the logger's clock, a local time: see
    ``[import] timezone``); ``RECORD`` is a counter, not a channel."""
    import csv

    from pipeline.core.csvimport.reader import MAX_FILE_BYTES
    from pipeline.core.files import read_bytes_limited

    # read whole: bounded from its size before reading, as a CSV record
    raw = read_bytes_limited(path, MAX_FILE_BYTES, "a TOB1 file", DataError)
    pos, lines = 0, []
    for _ in range(5):
        end = raw.find(b"\n", pos)
        if end < 0:
            raise DataError(f"{path}: a TOB1 file needs 5 header lines (file, names, units, "
                            f"processing, types), got {len(lines)}")
        line = raw[pos:end].rstrip(b"\r")
        try:
            lines.append(line.decode("utf-8"))
        except UnicodeDecodeError:  # a Windows logger program's °C, µm/m
            lines.append(line.decode("cp1252", "replace"))
        pos = end + 1
    env, names, units, _, types = (next(csv.reader([ln])) for ln in lines)
    if not len(names) == len(units) == len(types):
        raise DataError(f"{path}: TOB1 header: {len(names)} names, {len(units)} units, "
                        f"{len(types)} types")
    unknown = [ty for ty in types if ty not in TOB1_TYPES]
    if unknown:
        raise DataError(f"{path}: TOB1 field type {unknown[0]!r} is not read (known: "
                        f"{', '.join(TOB1_TYPES)})")
    dtype = np.dtype([(f"f{k}", TOB1_TYPES[ty]) for k, ty in enumerate(types)])
    body = raw[pos:]
    if len(body) % dtype.itemsize:
        raise DataError(f"{path}: {len(body)} bytes of records is not a whole number of "
                        f"{dtype.itemsize}-byte records (a truncated file?)")
    rec = np.frombuffer(body, dtype=dtype)
    grid = Grid(f"{path} (TOB1, table {env[-1]!r})", [], [], [], zoned=False)
    if "SECONDS" not in names:
        raise DataError(f"{path}: a TOB1 table without SECONDS (and NANOSECONDS): no time")
    secs = rec[f"f{names.index('SECONDS')}"].astype(np.int64)
    nanos = (rec[f"f{names.index('NANOSECONDS')}"].astype(np.int64) if "NANOSECONDS" in names
             else np.zeros_like(secs))
    grid.add("t", "", _TOB1_EPOCH + (secs * 1_000_000_000 + nanos).astype("timedelta64[ns]"))
    for k, (name, unit, ty) in enumerate(zip(names, units, types)):
        if name in ("SECONDS", "NANOSECONDS"):
            continue
        col = rec[f"f{k}"]
        grid.add(name, unit, fp2(col) if ty == "FP2" else col)
    said = ", ".join(f"{n!r} in {u} ({ty})" for n, u, ty in zip(names, units, types)
                     if u and n not in ("SECONDS", "NANOSECONDS", "RECORD"))
    grid.notes.append(f"{grid.where}: names, units and types from its header ({said}); time "
                      "from SECONDS + NANOSECONDS since 1990-01-01 (logger clock)")
    return [grid]


def read_binary(path: str, fmt: str) -> list[Grid]:
    """The grids of a binary file of format ``fmt`` (:func:`pipeline.core.daqfiles.detect`)."""
    if fmt == "tdms":
        return read_tdms(path)
    if fmt == "mdf":
        return read_mdf(path)
    if fmt == "tob1":
        return read_tob1(path)
    if fmt in ("parquet", "arrow"):
        return read_arrow(path, fmt)
    return read_hdf5(path)
