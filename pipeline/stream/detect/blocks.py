"""How the decay detector (:mod:`pipeline.stream.detect.detector`) takes each block: stored only, kept
aside, or evaluated sample by sample; the tests that decide it, without changing any result.

- *Calm* (idle, module docstring of detect): every sample of the block lies inside per-channel
  bounds under which no onset evidence is possible (:mod:`.detect_cf`), decided from the
  block's extremes; such a block is only stored.
- *Kept aside* (in a passage): the quiet hold that would end the passage cannot be complete
  in the block, nor the time-out due, so the block is held (:class:`PendingBlocks`) and
  evaluated later with the blocks that follow, in one batch, sample for sample as it would
  have been on arrival: the same windows at the same block. Anything that could change that
  (an axle event, a read of the envelope) evaluates the blocks held first.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.core.errors import DataError
from pipeline.stream._grid import sample_time_ns


def _sum(rows: np.ndarray) -> float:
    """Σ of all samples; an overflow is no error here (it only sends the block to the
    elementwise test)."""
    with np.errstate(over="ignore", invalid="ignore"):
        return float(np.add.reduce(rows, axis=None))


class BlockTriage:
    """Mixin of :class:`pipeline.stream.detect.detector.DecayDetector`: the per-block checks and
    decisions (they read the detector's state and change none)."""

    def _check_start(self, start_ns: int) -> None:
        expect = sample_time_ns(self.t0_ns, self.rate_hz, self._i + self._pending.n)
        if abs(int(start_ns) - expect) * self.rate_hz > 0.5e9:
            raise DataError(f"frame starts at {start_ns} ns, detector expects {expect} ns "
                            "(gap: start a new detector)")

    def _quiet_through(self, n: int) -> bool:
        """True when the next ``n`` samples, if calm, can only be stored: idle, no reference
        boundary at or inside them (step 1), no axle event due before their end."""
        a = self._i
        nref = self.n.ref
        return (not self._active and a % nref != 0 and (a + n - 1) // nref == a // nref
                and not (self._events and self._events[0][0] < a + n))

    def _cannot_end_in(self, n: int) -> bool:
        """True when the passage in progress cannot end in the next ``n`` samples after those
        kept aside (step 4): its quiet hold, continuing the run of quiet samples evaluated so
        far (none before the earliest end), cannot be complete before them, nor the time-out
        due; and they fit in the ring's length (the batch stays bounded)."""
        n_ = self.n
        stop = self._i + self._pending.n + n
        decay_from = max(self._i + n_.hold - self._run_q - 1, self._ee + n_.hold - 1)
        return (stop <= min(decay_from, self._onset + n_.max_len)
                and self._pending.n + n <= self._ring.capacity)

    def _block_state(self, y: np.ndarray, f: np.ndarray) -> tuple | None:
        """(ymax, ymin, fmax, calm) of a block as :meth:`_run` takes it, None when a sample is
        not finite. In a passage every sample is decided exactly, so only finiteness is
        checked (one sum over the block: a finite sum has no NaN or infinity in it; a sum
        that overflows takes the elementwise test) and the extremes are left for :meth:`_run` to
        compute if the passage ends and a reference is taken inside the block."""
        if not self._active:
            return self._calm_block(y, f)
        for rows in (y, f):
            if rows.shape[0] and not math.isfinite(_sum(rows)) and not np.isfinite(rows).all():
                return None
        return None, None, None, False

    def _calm_block(self, y: np.ndarray, f: np.ndarray) -> tuple | None:
        """Per-channel extremes of the block and whether they are calm under the reference in
        effect (no sample can give onset evidence or exceed the force threshold); None when a
        sample is not finite."""
        if y.shape[1] == 0:
            return None, None, None, True
        ymax, ymin = np.maximum.reduce(y, axis=1), np.minimum.reduce(y, axis=1)
        fmax = np.maximum.reduce(f, axis=1) if f.shape[0] else None
        calm = self._calm(ymax, ymin, fmax)
        # NaN fails every comparison and ±inf every finite bound: a calm block is finite.
        ext = (ymax, ymin) if fmax is None else (ymax, ymin, fmax)
        if not calm and not all(np.isfinite(e).all() for e in ext):
            return None
        return (ymax, ymin, fmax, calm)

    def _calm(self, ymax: np.ndarray, ymin: np.ndarray, fmax: np.ndarray | None) -> bool:
        # Comparing the bytes of the boolean arrays with all-True ones is the cheapest "all"
        # on 16 values (a reduction costs more than the comparison); NaN compares False.
        yes = self._all_true
        ref = self._ref
        lo, hi = (self._lo, self._hi) if ref is None else (ref.lo, ref.hi)
        return (np.less_equal(ymax, hi).tobytes() == yes
                and np.greater_equal(ymin, lo).tobytes() == yes
                and (fmax is None or bool(np.all(fmax <= self._f_hi))))


class PendingBlocks:
    """Response and force rows of consecutive blocks, in arrival order; ``n`` samples held."""

    def __init__(self) -> None:
        self._y: list[np.ndarray] = []
        self._f: list[np.ndarray] = []
        self.n = 0

    def __bool__(self) -> bool:
        return self.n > 0

    def add(self, y: np.ndarray, f: np.ndarray) -> None:
        """Keep copies of ``y`` (response rows) and ``f`` (force rows) of one block: the
        caller may reuse its buffers."""
        self._y.append(y.copy())
        self._f.append(f.copy())
        self.n += y.shape[1]

    def take(self, y: np.ndarray | None = None,
             f: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The blocks held, followed by ``y``/``f`` when given, as one (rows, samples) array
        each; nothing is held afterwards."""
        ys, fs = self._y, self._f
        if y is not None:
            ys, fs = [*ys, y], [*fs, f]
        self._y, self._f, self.n = [], [], 0
        if len(ys) == 1:
            return ys[0], fs[0]
        return np.concatenate(ys, axis=1), np.concatenate(fs, axis=1)
