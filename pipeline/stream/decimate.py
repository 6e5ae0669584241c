"""Decimation for display: blocks of one channel in, bins of ``factor`` samples out (mean, min,
max), at a rate a plot needs.

A bin holds ``factor = ceil(rate_hz / max_rate_hz)`` consecutive samples; its time is the middle
of its samples, ``t_first + (factor − 1)/2 · dt``. Bins run across block boundaries (a partial
bin waits for the next block), so any chunking of a stream gives the bins of one batch call
(:func:`decimate`), bit for bit. A non-finite sample is left out of its bin's mean, min and max;
a bin with no finite sample is dropped. A block that does not continue the previous one (a gap,
another rate) drops the partial bin and starts afresh at its own first sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.core.block import SampleBlock


@dataclass(frozen=True)
class Bins:
    """Decimated bins: ``t_ns`` (int64, ns, the middle of each bin), ``mean``, ``min``, ``max``
    (float64, the channel's unit)."""

    t_ns: np.ndarray
    mean: np.ndarray
    min: np.ndarray
    max: np.ndarray

    @property
    def n(self) -> int:
        return int(self.t_ns.shape[0])


def decimation_factor(rate_hz: float, max_rate_hz: float) -> int:
    """Samples per bin: the smallest integer that brings ``rate_hz`` to ≤ ``max_rate_hz``."""
    return max(1, math.ceil(rate_hz / max_rate_hz - 1e-9))


def _bins(values: np.ndarray, t0_ns: int, rate_hz: float, factor: int, first: int = 0) -> Bins:
    """Whole bins of ``values``; ``values[0]`` is sample ``first`` of a run whose sample 0 is at
    ``t0_ns`` (times from the run's start, so chunking does not move them)."""
    nb = values.shape[0] // factor
    b = values[: nb * factor].reshape(nb, factor)
    finite = np.isfinite(b)
    count = finite.sum(axis=1)
    keep = count > 0
    mean = np.where(finite, b, 0.0).sum(axis=1)[keep] / count[keep]
    lo = np.where(finite, b, np.inf).min(axis=1)[keep]
    hi = np.where(finite, b, -np.inf).max(axis=1)[keep]
    centre = (first + np.arange(nb) * factor + (factor - 1) / 2.0) * (1e9 / rate_hz)
    t = t0_ns + np.round(centre).astype(np.int64)
    return Bins(t[keep], mean, lo, hi)


def decimate(values: np.ndarray, t0_ns: int, rate_hz: float, factor: int) -> Bins:
    """The batch twin: the whole bins of one record (a trailing partial bin is not emitted)."""
    return _bins(np.asarray(values, dtype=np.float64), int(t0_ns), rate_hz, factor)


class Decimator:
    """Streaming decimation of one channel: ``update(block) -> Bins`` (the bins completed).

    max_rate_hz: the highest bin rate wanted, Hz; the factor is fixed by the first block's rate.
    """

    def __init__(self, max_rate_hz: float) -> None:
        self.max_rate_hz = float(max_rate_hz)
        self.factor = 0
        self.rate_hz = 0.0
        self._t0_ns = 0  # time of sample 0 of the run (since the last restart)
        self._first = 0  # index in the run of the first pending sample
        self._pending = np.empty(0)
        self._next_ns: int | None = None  # where the next block must start to continue

    def update(self, block: SampleBlock) -> Bins:
        """Add a block; return the bins it completed (with the samples held from before)."""
        if block.rate_hz != self.rate_hz or not self._continues(block):
            self.rate_hz = block.rate_hz
            self.factor = decimation_factor(block.rate_hz, self.max_rate_hz)
            self._pending = np.empty(0)
            self._t0_ns, self._first = block.start_ns, 0
        values = np.concatenate([self._pending, block.values]) if self._pending.size \
            else block.values
        out = _bins(values, self._t0_ns, self.rate_hz, self.factor, self._first)
        used = values.shape[0] // self.factor * self.factor
        self._pending = values[used:].copy()
        self._first += used
        self._next_ns = block.end_ns
        return out

    def _continues(self, block: SampleBlock) -> bool:
        # Within half a sample of where the previous block ended (host clocks jitter).
        return self._next_ns is not None and \
            abs(block.start_ns - self._next_ns) * block.rate_hz < 0.5e9
