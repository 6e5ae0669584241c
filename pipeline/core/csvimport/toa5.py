"""Campbell Scientific TOA5 (a datalogger's ASCII table): four header lines, then the data.

Line 1 is the file's environment (``"TOA5","station","CR1000X",…,"table"``), line 2 the field
names, line 3 their units, line 4 the processing (``Smp``, ``Avg``); every cell is quoted and the
delimiter is a comma. ``TIMESTAMP`` holds zone-less time stamps (the logger's clock, so the
site's ``[import] timezone`` says which zone) and ``RECORD`` a counter, which is not a channel.
The layout is given to the ordinary CSV path (:mod:`.reader`) rather than sniffed, because the
processing line would otherwise read as the units row.
"""

from __future__ import annotations

import itertools

from pipeline.core.csvimport.sniff import LINE_END, Layout, cells
from pipeline.core.errors import DataError

MAGIC = '"TOA5"'
HEADER_LINES = 4


def is_toa5(text: str) -> bool:
    return text.startswith(MAGIC)


def layout(text: str, path: str) -> tuple[Layout, str]:
    """The layout of a TOA5 file and a note naming its station, logger and table."""
    starts, pos = [0], 0
    for _ in range(HEADER_LINES):
        m = LINE_END.search(text, pos)
        if m is None:
            raise DataError(f"{path}: a TOA5 file needs {HEADER_LINES} header lines (file, "
                            f"names, units, processing), got {len(starts)}")
        pos = m.end()
        starts.append(pos)
    lines = [LINE_END.sub("", text[a:b]) for a, b in itertools.pairwise(starts)]
    env, names, units, proc = (cells(ln, ",", quoted=True) for ln in lines)
    for what, row, n in (("units", units, 3), ("processing", proc, 4)):
        if len(row) != len(names):
            raise DataError(f"{path}: row {n}: {len(row)} {what} cells for {len(names)} names "
                            "(a TOA5 header is file, names, units, processing)")
    station = env[1] if len(env) > 1 else "?"
    table = env[-1] if len(env) > 2 else "?"
    logger = env[2] if len(env) > 2 else "?"
    note = (f"{path}: read as Campbell Scientific TOA5 (station {station!r}, logger {logger!r}, "
            f"table {table!r}): names, units and processing from header lines 2-4")
    return Layout(",", ".", len(names), False, HEADER_LINES, starts[HEADER_LINES], names,
                  units, 2), note
