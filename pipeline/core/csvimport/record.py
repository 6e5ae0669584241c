"""The loaded record type."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Record:
    """A loaded record: t (s) and channels by name (SI units), with the file it came from and
    the reader's notes (how the file was read, columns ignored)."""

    path: str
    t: np.ndarray
    channels: dict[str, np.ndarray]
    notes: list[str] = field(default_factory=list)
