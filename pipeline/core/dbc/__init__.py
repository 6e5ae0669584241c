"""DBC files for the CAN adapter and a cached loader (cantools)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

#: the shipped database: displacement sensors, truck axle loads, axle detector
BRIDGEID_DBC = str(Path(__file__).with_name("bridgeid.dbc"))


@lru_cache(maxsize=16)
def _load(path: str, mtime_ns: int):
    import cantools

    return cantools.database.load_file(path, database_format="dbc", strict=True)


def load_dbc(path: str | Path = BRIDGEID_DBC):
    """Load (and cache, keyed by path and mtime) a DBC file as a cantools Database."""
    p = str(Path(path).resolve())
    return _load(p, Path(p).stat().st_mtime_ns)
