"""The loaded record type."""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime

import numpy as np


@dataclass(frozen=True)
class Record:
    """A loaded record: t (s) and channels by name (SI units), with the file it came from,
    the reader's notes (how the file was read, columns ignored) and, when the file says it,
    ``start``: the instant of t = 0 (aware, UTC; the first sample's for time stamps).
    ``hits``: for axle hits recorded on a finer grid than t (several files merged), channel →
    (arrival times in s on t, that detector's sample interval in s); the ``h:`` flags in
    ``channels`` are then those times placed on t."""

    path: str
    t: np.ndarray
    channels: dict[str, np.ndarray]
    notes: list[str] = field(default_factory=list)
    start: datetime | None = None
    hits: dict[str, tuple[np.ndarray, float]] = field(default_factory=dict)
