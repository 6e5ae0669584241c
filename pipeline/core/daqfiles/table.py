"""A :class:`~pipeline.core.daqfiles.binary.Grid` → a record, mapped as a CSV's columns are:
the same ``[import.columns]`` names, units (the file's metadata standing where a CSV has its
units row: every place that states a unit must agree), time column and checks."""

from __future__ import annotations

import numpy as np

from pipeline.core.csvimport.columns import plan
from pipeline.core.csvimport.reader import _check_time
from pipeline.core.csvimport.record import Record
from pipeline.core.daqfiles.binary import Grid
from pipeline.core.errors import DataError
from pipeline.core.site.imports import ImportSettings
from pipeline.core.timestamps import from_datetime64, from_excel_days, iso


def grid_record(grid: Grid, settings: ImportSettings, path: str) -> Record:
    """Read a grid's time and channels into SI (DataError naming the file and column)."""
    where = grid.where
    cols = plan(where, grid.names, grid.units, len(grid.names), settings,
                units_from="the file's metadata")
    tcol = grid.columns[cols.time.index]
    n = len(tcol)
    for c in cols.channels:
        values = grid.columns[c.index]
        if values.size == 0 and n:
            raise DataError(f"{where}: column {c.name!r}: not numbers "
                            f"(mapped to {c.channel})")
        if len(values) != n:
            raise DataError(f"{where}: column {c.name!r}: {len(values)} samples, the time "
                            f"column {cols.time.name!r} has {n}")
    if n < 2:
        raise DataError(f"{where}: {n} samples; need at least 2")
    notes = list(grid.notes)
    start = grid.start
    what = f"{where}: column {cols.time.name!r}"
    if np.issubdtype(tcol.dtype, np.datetime64):
        t, start = from_datetime64(tcol, what, settings.timezone, grid.zoned)
        zone = "UTC" if grid.zoned else f"{settings.timezone} (import.timezone)"
        notes.append(f"{where}: time from the time stamps of column {cols.time.name!r} in "
                     f"{zone}, starting {iso(start)}")
    elif settings.time_format == "excel_days":
        t, start = from_excel_days(tcol.astype(np.float64), what, settings.timezone)
    else:
        t = cols.time.unit.apply(tcol.astype(np.float64))
    _check_time(where, t, np.arange(1, n + 1), cols.time.name)
    channels = {}
    for c in cols.channels:
        values = np.asarray(grid.columns[c.index], dtype=np.float64)  # widening, never a cut
        bad = ~np.isfinite(values)
        if bad.any():
            i = int(np.argmax(bad))
            raise DataError(f"{where}: column {c.name!r}, sample {i + 1}: {values[i]} is not "
                            "a finite number")
        channels[c.channel] = c.unit.apply(values)
    return Record(path, t, channels, notes + list(cols.notes), start)
