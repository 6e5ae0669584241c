"""CSV records as bridgeid and DAQ software export them.

bridgeid's own format: a header row; ``t`` in s, strictly increasing and uniformly sampled;
``w:<sensor>`` displacement in m (positive downward); ``e:<sensor>`` strain; ``F:<axle or
pulse>`` force in N; ``x:<vehicle>`` front-axle position in m; ``T:<sensor>`` temperature in °C
(for the environmental trend over a series of passages); ``h:<detector>`` an axle detector's hit
flag (an ``[[axle_detectors]]`` id; a run of non-zero samples is one axle on it).

DAQ exports are read too (:mod:`pipeline.core.csvimport`): the encoding, line ends, delimiter,
decimal comma, preamble, units row and units in the names are detected; the time column may be
``t``/``time``/``Time`` (``time_ms``, ``t [ms]``) in any position; other names are mapped by the
site file's ``[import]`` (:mod:`pipeline.core.site.imports`) and unknown columns are ignored
with a note. Every value must be a finite number written as a plain decimal (``-1.5``,
``2e-3``; not Python's ``1_0`` or hex floats, which ``float()`` would take): a NaN, an empty
cell or text is an error naming the file, the row (line number in the file) and the column.
Nothing is dropped silently.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.core.csvimport.columns import PREFIXES
from pipeline.core.csvimport.reader import read_record
from pipeline.core.csvimport.record import Record
from pipeline.core.site.imports import ImportSettings

__all__ = ["PREFIXES", "Record", "read_csv", "write_csv"]


def read_csv(path: str | Path, settings: ImportSettings | None = None) -> Record:
    """Read and validate a CSV record, bridgeid's own format or a DAQ export.

    Parameters
    ----------
    path : str or Path
        The CSV file.
    settings : ImportSettings, optional
        The site's ``[import]``: column mapping, units, time column and format.

    Returns
    -------
    Record
        ``t`` (s), ``channels`` (SI units), ``notes`` (what was read and how).

    Raises
    ------
    DataError
        An empty, unreadable or too large file, or a value that is not a finite plain
        decimal (naming the file, line and column).
    ConfigError
        An ``[import]`` setting the file does not fit.
    """
    return read_record(path, settings)


def write_csv(path: str | Path, t: np.ndarray, channels: dict[str, np.ndarray]) -> None:
    """Write a record in bridgeid's own format, every value to full float precision (17
    significant digits).

    Parameters
    ----------
    path : str or Path
        The file to write (replaced if it exists).
    t : numpy.ndarray
        Sample times, s.
    channels : dict of str to numpy.ndarray
        Columns on ``t``, named and in the units of the module's format (``w:`` m, ``F:`` N,
        ...), written in the dict's order after ``t``.
    """
    names = list(channels)
    data = np.column_stack([t] + [channels[n] for n in names])
    with Path(path).open("w", newline="", encoding="utf-8") as fh:
        fh.write(",".join(["t"] + names) + "\n")
        np.savetxt(fh, data, delimiter=",", fmt="%.17g")
