"""The decay detector's characteristic functions (:mod:`pipeline.stream.detect.detector`, step 2), as
array operations over stacked channels: the squared normalised deviation, its quantised form, the
per-channel sample bounds inside which no onset can be evidenced, and the lazily kept history of
quantised samples the envelope sums need.

Why bounds: while idle the detector only needs to know *whether* any sample of a block has
``d² > k_on²``. ``d² = fl(fl(fl(y − μ)/σ)²)`` is a monotone function of ``y`` on each side of
``μ`` (every IEEE operation rounds monotonically), so a sample with ``lo ≤ y ≤ hi`` — where
``d²(lo) ≤ k_on²`` and ``d²(hi) ≤ k_on²`` — has ``d² ≤ k_on²`` exactly. Comparing the block's
per-channel minimum and maximum with ``lo`` and ``hi`` decides a quiet block bit for bit with two
reductions, without evaluating d² per sample.

Why a lazy history: the moving envelope sums need the quantised d² of the last ``env`` samples
when a passage is in progress. While idle nothing needs them, so they are computed only when
asked (:meth:`QuantisedHistory.catch_up`), from the raw samples the detector keeps anyway, each
with the reference that was in effect when that sample was processed: the same integers as
quantising every sample on arrival.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pipeline.stream.detect.reference import Reference
from pipeline.stream.detect.types import CLIP, QMAX, SCALE
from pipeline.stream.ring import RingBuffer

_BIG = np.finfo(np.float64).max
_MAX_STEPS = 64  # nextafter steps allowed to settle a bound (a few suffice; see onset_bounds)


def runs(flags: np.ndarray, carry: int) -> np.ndarray:
    """Length of the run of True ending at each position, continuing a run of ``carry``."""
    idx = np.arange(flags.shape[0])
    last_false = np.where(flags, -1, idx)
    np.maximum.accumulate(last_false, out=last_false)
    run = idx - last_false
    return np.where(last_false < 0, run + carry, run)


def first_run_reaching(flags: np.ndarray, carry: int, need: int) -> tuple[int, int]:
    """(first position where the run of True, continuing a run of ``carry``, reaches ``need``,
    or −1; the run's length at the end). All-False and all-True flags take no scan."""
    m = flags.shape[0]
    if m == 0:
        return -1, carry
    if not flags.any():
        return -1, 0
    if flags.all():
        j = max(need - carry - 1, 0)
        return (j if j < m else -1), carry + m
    r = runs(flags, carry)
    hit = r >= need
    j = int(np.argmax(hit))
    return (j if hit[j] else -1), int(r[-1])


def squared_deviation(y: np.ndarray, mu: np.ndarray, sig: np.ndarray) -> np.ndarray:
    """``d² = ((y − μ)/σ)²`` per sample of a (channels, n) array; μ, σ per channel (units of y)."""
    d = (y - mu[:, None]) / sig[:, None]
    return np.multiply(d, d, out=d)


def quantise(sq: np.ndarray, keep: bool = False) -> np.ndarray:
    """d² clipped at ``CLIP`` and rounded to integer multiples of 2⁻²⁰ (int64); overwrites sq
    unless ``keep``."""
    x = np.minimum(sq, CLIP, out=None if keep else sq)
    x *= SCALE
    return np.rint(x, out=x).astype(np.int64)


def onset_bounds(mu: np.ndarray, sig: np.ndarray, k_on: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel sample bounds (lo, hi) with ``d²(lo) ≤ k_on²`` and ``d²(hi) ≤ k_on²``, d² as
    :func:`squared_deviation` computes it (module docstring); units of y.

    Starts at ``μ ∓ k_on·σ`` and steps each bound towards μ one float at a time until it holds
    (the start is off by a few ulps at most). A channel that does not settle gets bounds that no
    sample can satisfy, so its blocks always take the exact per-sample path.
    """
    kon2 = k_on * k_on
    out = []
    for sign in (-1.0, 1.0):
        b = np.clip(mu + sign * k_on * sig, -_BIG, _BIG)
        for _ in range(_MAX_STEPS):
            d = (b - mu) / sig
            bad = d * d > kon2
            if not bad.any():
                break
            b = np.where(bad, np.nextafter(b, mu), b)
        else:
            d = (b - mu) / sig
            b = np.where(d * d > kon2, np.nan, b)  # comparisons with NaN fail: never calm
        out.append(b)
    return out[0], out[1]


class QuantisedHistory:
    """Quantised d² of the newest ``env`` samples of each response channel, computed when asked.

    ``set_reference(i, ref)`` records the reference in effect from sample ``i`` on (None: no
    reference yet, every sample counts ``QMAX``); ``catch_up(ring, now, stats)`` quantises the
    samples not yet quantised up to ``now`` (exclusive) from the ring of raw samples, with
    ``stats(ref)`` giving a reference's (μ, σ), and returns the
    (channels, env) int64 array of samples ``now − env … now − 1``; ``advance(q, now)`` stores
    the newest ``env`` quantised samples a caller computed itself.
    """

    def __init__(self, n_channels: int, env: int) -> None:
        self.env = env
        self._q = np.full((n_channels, env), QMAX, dtype=np.int64)
        self._upto = 0  # samples before this index are quantised in _q
        self._refs: list[tuple[int, Reference | None]] = [(0, None)]

    def set_reference(self, index: int, ref: Reference) -> None:
        if self._refs[-1][0] == index:
            self._refs.pop()
        self._refs.append((index, ref))

    def catch_up(self, ring: RingBuffer, now: int,
                 stats: Callable[[Reference], tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        k = min(now - self._upto, self.env)
        if k > 0:
            first = now - k
            raw = ring.copy_range(first, now)
            q = np.empty(raw.shape, dtype=np.int64)
            for j, (start, ref) in enumerate(self._refs):
                stop = self._refs[j + 1][0] if j + 1 < len(self._refs) else now
                a, b = max(start, first) - first, min(stop, now) - first
                if a >= b:
                    continue
                if ref is None:
                    q[:, a:b] = QMAX
                else:
                    q[:, a:b] = quantise(squared_deviation(raw[:, a:b], *stats(ref)))
            self._q = q if k == self.env else np.concatenate((self._q[:, k:], q), axis=1)
        self._set_upto(now)
        return self._q

    def advance(self, q_newest: np.ndarray, now: int) -> None:
        self._q = q_newest
        self._set_upto(now)

    def _set_upto(self, now: int) -> None:
        self._upto = now
        while len(self._refs) > 1 and self._refs[1][0] <= now:
            self._refs.pop(0)  # no sample left to quantise with the first one
