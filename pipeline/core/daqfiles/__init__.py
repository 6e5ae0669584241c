"""Every file a bridge DAQ writes, read into one record: text exports (CSV, catman, Dewesoft,
Campbell TOA5: :mod:`pipeline.core.csvimport`) and binary files (NI TDMS, ASAM MDF4, Parquet,
Arrow/Feather, HDF5: :mod:`.binary`), the format told by its magic bytes (:mod:`.detect`);
one passage in several files or on several time bases merged on the response grid
(:mod:`.merge`). The site's ``[import]`` maps every format's columns alike (docs/daq-files.md).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from pipeline.core.csvimport.record import Record
from pipeline.core.daqfiles.detect import BINARY, describe, detect
from pipeline.core.errors import DataError
from pipeline.core.files import open_regular, read_bytes_limited
from pipeline.core.site.imports import ImportSettings

__all__ = ["BINARY", "Record", "describe", "detect", "read_record"]


def read_record(paths: str | Path | Sequence[str | Path],
                settings: ImportSettings | None = None) -> Record:
    """Read one passage from one file or several, of any format this package reads.

    Parameters
    ----------
    paths : path or sequence of paths
        The record's file(s); several files (or one file with several time bases) are merged
        on the response grid (:mod:`.merge`).
    settings : ImportSettings, optional
        The site's ``[import]``: column mapping, units, time zone, time format.

    Returns
    -------
    Record
        ``t`` (s), ``channels`` (SI), ``notes`` (what was read from where, offsets, resampling)
        and ``start`` (the instant of t = 0, UTC, where the files say it).

    Raises
    ------
    DataError, ConfigError
        Naming the file, row or sample, column or channel, or the ``[import]`` key.
    """
    from pipeline.core.daqfiles.merge import merge, subset

    settings = settings or ImportSettings()
    paths = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    if not paths:
        raise DataError("no record given")
    several = len(paths) > 1
    sources = [(str(p), _open(str(p))) for p in paths]
    several = several or any(len(grids) > 1 for _, grids in sources if grids is not None)
    records, found = [], set()
    for path, grids in sources:
        if grids is None:  # text
            from pipeline.core.csvimport.reader import parse_bytes

            raw = _bytes(path)
            mine = subset(settings, _text_names(raw, path)) if several else settings
            records.append(parse_bytes(raw, path, mine))
            found.update(mine.columns)
            continue
        from pipeline.core.daqfiles.table import grid_record

        for grid in grids:
            mine = subset(settings, grid.names) if several else settings
            if several and not mine.columns and not any(_is_read(n) for n in grid.names):
                continue  # a time base with nothing bridgeid reads
            records.append(grid_record(grid, mine, grid.where if several else path))
            found.update(mine.columns)
    lost = [k for k in settings.columns if k not in found]
    if lost:
        raise DataError(f"{', '.join(str(p) for p in paths)}: import.columns.{lost[0]!r}: no "
                        "column of that name in the file(s)")
    if len(records) == 1:
        return records[0]
    return merge(records, settings)


def _is_read(name: str) -> bool:
    from pipeline.core.csvimport.columns import PREFIXES, _split_name

    prefix, sep, ident = _split_name(name).base.partition(":")
    return bool(sep) and prefix in PREFIXES and bool(ident)


def _open(path: str):
    """The grids of a binary file, None for a text one."""
    from pipeline.core.daqfiles.binary import read_binary

    # A FIFO would block this open and /dev/zero never end: only a regular file is read
    # (pipeline.core.files), whatever its format.
    fd, _ = open_regular(path, "a record", DataError)
    try:
        with os.fdopen(fd, "rb") as fh:
            head = fh.read(16)
    except OSError as exc:
        raise DataError(f"{path}: cannot read: {exc.strerror}") from exc
    fmt = detect(head, path)
    return None if fmt == "text" else read_binary(path, fmt)


def _bytes(path: str) -> bytes:
    from pipeline.core.csvimport.reader import MAX_FILE_BYTES

    # the size from the open file, before reading (pipeline.core.files)
    return read_bytes_limited(path, MAX_FILE_BYTES, "a CSV record", DataError,
                              hint="reading takes about 6 times its size in memory: cut it to "
                                   "the passage")


def _text_names(raw: bytes, path: str) -> list[str] | None:
    """A text file's column names from its head (None when headerless), to give it its share
    of ``[import.columns]``."""
    from pipeline.core.csvimport import sniff as sn
    from pipeline.core.csvimport import toa5

    head = raw[:sn.HEAD_CHARS]
    cut = max(head.rfind(b"\n"), head.rfind(b"\r"))
    if len(raw) > len(head) and cut > 0:
        head = head[:cut]
    text = sn.decode(head, path).text
    if toa5.is_toa5(text):
        return toa5.layout(text, path)[0].names
    return sn.sniff(text, path).names

