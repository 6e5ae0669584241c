"""The decay detector's raw-sample ring and its references (:mod:`pipeline.stream.detect.detector`,
step 1): takes a reference every ``ref`` samples as certified bounds (:mod:`.reference`),
computes one exactly when asked, and keeps every window that may still be asked for."""

from __future__ import annotations

from collections import deque

import numpy as np

from pipeline.stream.detect.characteristic import onset_bounds
from pipeline.stream.detect.reference import ChunkStats, Reference, chunk_size, reference_stats
from pipeline.stream.detect.types import DetectParams, SampleCounts
from pipeline.stream.ring import RingBuffer


class ReferenceStore:
    """The last samples of the response channels and the references taken from them.

    ``take(a, exact)`` takes the reference at sample ``a`` (exactly, or as certified bounds);
    ``exact(ref)`` gives its (μ, σ), computed from the ring the first time; ``at(idx)`` the
    reference in effect at sample ``idx`` within late_s; ``push(ys, i, current)`` stores the
    samples from index ``i`` on. The ring is ``pre + ref + max(late, env)`` samples long, so a
    reference a late event or the envelope history can still ask for is computed exactly before
    its window leaves it only when references were not taken every ``ref`` samples.
    """

    def __init__(self, n_channels: int, counts: SampleCounts, params: DetectParams) -> None:
        self.n = counts
        self.params = params
        self._keep = max(counts.late, counts.env)
        self.ring = RingBuffer(n_channels, counts.pre + counts.ref + self._keep)
        g = chunk_size(counts.pre, counts.ref)
        self._chunks = None if g is None else ChunkStats(n_channels, g, counts.pre // g)
        self._lazy: deque[Reference] = deque()  # not computed exactly yet, oldest first
        # The references of the last late_s: a late event starts its passage with the one that
        # was in effect at its sample.
        self._recent: deque[Reference] = deque()

    def take(self, a: int, exact: bool) -> Reference:
        """A new reference at sample ``a`` (a multiple of ref, ≥ pre samples held); computed
        exactly when ``exact`` or when the window is not tiled by chunks. Not yet in effect:
        :meth:`keep` it once accepted."""
        if exact or self._chunks is None:
            ref = Reference(a, None, None)
            self.exact(ref)
            return ref
        ref = Reference(a, *self._chunks.bounds(self.ring, a, self.params.k_on,
                                                self.params.sigma_floor))
        self._lazy.append(ref)
        return ref

    def keep(self, ref: Reference) -> None:
        """Record ``ref`` as the latest reference taken (for :meth:`at`)."""
        if self._recent:
            self._recent[-1].until = ref.start
        self._recent.append(ref)
        while len(self._recent) > 1 and self._recent[1].start <= ref.start - self.n.late:
            self._recent.popleft()  # the one before is no longer in effect within late_s

    def at(self, idx: int) -> Reference | None:
        """The reference in effect at sample ``idx`` (computed exactly), if still known."""
        for ref in reversed(self._recent):
            if ref.start <= idx:
                self.exact(ref)
                return ref
        return None

    def exact(self, ref: Reference) -> tuple[np.ndarray, np.ndarray]:
        """(μ, σ) of ``ref``; the first time from the ring (its window is there: :meth:`push`),
        and its calm bounds become the exact ones."""
        if ref.mu is None:
            # A fresh array, not a kept scratch: it is needed about once per passage, and with
            # many channels it is as large as the ring's window.
            window = self.ring.copy_range(ref.start - self.n.pre, ref.start)
            ref.mu, ref.sig = reference_stats(window, self.params.sigma_floor, overwrite=True)
            ref.lo, ref.hi = onset_bounds(ref.mu, ref.sig, self.params.k_on)
        return ref.mu, ref.sig

    def push(self, ys: np.ndarray, i: int, current: Reference | None) -> None:
        """Store samples ``i …`` in the ring, computing first every reference whose window they
        would push out while it may still be asked for: ``current`` (the one in effect), and
        any other that a late event (within late_s) or the envelope history can reach."""
        n = ys.shape[1]
        oldest_kept = i + n - self.ring.capacity
        lazy = self._lazy
        while lazy and lazy[0].start - self.n.pre < oldest_kept:
            ref = lazy.popleft()
            if (ref.mu is None and (ref is current or ref.until is None
                                    or ref.until > i + n - self._keep)):
                self.exact(ref)
        self.ring.push(ys)
