"""Absolute time columns: ISO-8601 time stamps and Excel serial days → seconds from the first
sample, and the first sample's instant (UTC).

A record's ``t`` is always seconds from its first sample; where the file says when that was (a
time stamp column, a TDMS ``wf_start_time``, an MDF header), the instant is kept beside it as an
aware UTC :class:`datetime.datetime` (the record's ``start``). Time stamps without a zone are
read in the site's ``[import] timezone`` (an IANA name, :mod:`zoneinfo`); without one they are
an error naming that key, because guessing the zone would shift the passage by hours.
"""

from __future__ import annotations

import re
from datetime import UTC, datetime, timedelta

import numpy as np
import pandas as pd

from pipeline.core.errors import DataError

#: The start of an ISO-8601 date and time (``2026-12-25T10:00:00`` or with a space).
STAMP = re.compile(r"\s*\d{4}-\d{2}-\d{2}[T ]\d{2}:\d{2}")
_ZONED = r"(?:Z|[+-]\d{2}(?::?\d{2})?)\s*$"
#: Excel's day 0 (the 1900 date system, as Excel and LibreOffice count from 1900-03-01 on).
EXCEL_EPOCH = datetime(1899, 12, 30)


def looks_like_stamp(cell: str) -> bool:
    """Whether a cell starts like an ISO-8601 date and time."""
    return bool(STAMP.match(cell.strip().strip('"')))


def from_stamps(cells: np.ndarray, where: str, rows: np.ndarray,
                zone: str | None) -> tuple[np.ndarray, datetime, bool]:
    """Time stamps → (t in s from the first, the first's instant in UTC, whether zoned).

    Parameters
    ----------
    cells : array of str
        The time column as written (``2026-12-25T10:00:00.005+01:00``, ``… 10:00:00.005``).
    where : str
        ``"<file>: column 'TIMESTAMP'"`` for messages.
    rows : array of int
        Each cell's line number in the file (or sample number), for messages.
    zone : str or None
        ``[import] timezone`` for stamps without an offset.

    Returns
    -------
    (ndarray, datetime, bool)
        Seconds from the first stamp; the first stamp's instant (aware, UTC); True when the
        stamps carry their own offset.

    Raises
    ------
    DataError
        A cell that is not a time stamp (naming its row), stamps with and without a zone mixed,
        or zone-less stamps without ``[import] timezone``.
    """
    s = pd.Series(cells, dtype=str).str.strip().str.strip('"')
    zoned = s.str.contains(_ZONED, regex=True).to_numpy()
    if zoned.any() and not zoned.all():
        i = int(np.argmin(zoned) if zoned[0] else np.argmax(zoned))
        raise DataError(f"{where}: row {int(rows[i])}: {s.iloc[i]!r}: time stamps with and "
                        "without a zone offset in one column")
    if not zoned[0] and zone is None:
        raise DataError(f"{where}: time stamps without a zone ({s.iloc[0]!r}): say which in the "
                        "site file, import.timezone = \"Europe/Berlin\" (or \"UTC\")")
    parsed = pd.to_datetime(s, format="ISO8601", utc=bool(zoned[0]), errors="coerce")
    bad = parsed.isna().to_numpy()
    if bad.any():
        i = int(np.argmax(bad))
        raise DataError(f"{where}: row {int(rows[i])}: not an ISO-8601 time stamp: "
                        f"{s.iloc[i]!r}")
    if not zoned[0]:
        try:
            parsed = parsed.dt.tz_localize(zone, ambiguous="infer", nonexistent="raise")
        except Exception as exc:  # pytz/zoneinfo errors on a DST change: name it
            raise DataError(f"{where}: time stamps in {zone} (import.timezone): {exc}") from exc
    ns = parsed.dt.tz_convert("UTC").to_numpy(dtype="datetime64[ns]").astype(np.int64)
    return (ns - ns[0]) / 1e9, _utc(int(ns[0])), bool(zoned[0])


def from_excel_days(days: np.ndarray, where: str, zone: str | None) -> tuple[np.ndarray, datetime]:
    """Excel serial days (days since 1899-12-30, local time) → (t in s, start in UTC).

    A float64 day number near 46 000 resolves about 0.6 µs, so t is rounded to whole
    microseconds (Excel itself shows milliseconds).

    Raises
    ------
    DataError
        Without ``[import] timezone`` (serial days carry no zone).
    """
    if zone is None:
        raise DataError(f"{where}: Excel serial days carry no time zone: say which in the site "
                        "file, import.timezone = \"Europe/Berlin\" (or \"UTC\")")
    import zoneinfo

    d0 = float(days[0])
    t = np.round((np.asarray(days, dtype=np.float64) - d0) * 86_400e6) / 1e6
    local = (EXCEL_EPOCH + timedelta(microseconds=round(d0 * 86_400e6))).replace(
        tzinfo=zoneinfo.ZoneInfo(zone))
    return t, local.astimezone(UTC)


def looks_like_excel_days(t: np.ndarray) -> bool:
    """Numbers a time column would hold were it Excel days read as seconds: a first value
    between 1970 and 2100 as serial days and a step under 2 µs (10 Hz and faster)."""
    return len(t) > 1 and 25_569 <= float(t[0]) <= 73_051 and 0 < float(t[1] - t[0]) < 2e-6


def from_datetime64(values: np.ndarray, where: str, zone: str | None,
                    zoned: bool) -> tuple[np.ndarray, datetime]:
    """A datetime64 column (UTC when ``zoned``, else local in ``zone``) → (t in s, start)."""
    ns = np.asarray(values).astype("datetime64[ns]").astype(np.int64)
    if not zoned:
        if zone is None:
            raise DataError(f"{where}: time stamps without a zone: say which in the site file, "
                            "import.timezone = \"Europe/Berlin\" (or \"UTC\")")
        local = pd.Series(ns.astype("datetime64[ns]")).dt.tz_localize(
            zone, ambiguous="infer", nonexistent="raise")
        ns = local.dt.tz_convert("UTC").to_numpy(dtype="datetime64[ns]").astype(np.int64)
    return (ns - ns[0]) / 1e9, _utc(int(ns[0]))


def _utc(ns: int) -> datetime:
    return datetime(1970, 1, 1, tzinfo=UTC) + timedelta(microseconds=ns // 1000)


def iso(moment: datetime) -> str:
    """An instant as the result's ``time`` writes it (UTC, ``Z``)."""
    return moment.astimezone(UTC).isoformat().replace("+00:00", "Z")
