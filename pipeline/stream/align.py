"""Align per-channel sample blocks onto one time base, releasing multi-channel frames.

What is implemented
-------------------
Blocks of several channels (same nominal rate, possibly different start times, arriving
interleaved in any order between channels) are placed on a common sample grid whose origin is the
start of the first block seen: sample k lies at ``grid_t0 + round(k·1e9/rate)`` ns. A channel's
first block is placed at the nearest grid index (its sub-sample phase is kept in ``phase_ns``, not
interpolated away); each later block continues at the next index when it is contiguous: its ``seq``
is the previous + 1 and its ``start_ns`` is the previous block's end within half a sample.

Anything else is a discontinuity, reported as a :class:`Gap` (``kind`` ``"time"`` for a hole,
``"overlap"`` for data that starts before the previous end, ``"seq"`` for a sequence jump with
contiguous times) and never bridged: no frame crosses it. Frames are released up to the latest
grid index every channel has reached. At the start, and again after a gap, the frames resume at
the first index where every channel has data; samples of other channels before it are dropped
and counted (``dropped``), as are overlapping samples: when a block starts before the previous
end (a device clock that went back), it replaces the channel's pending samples it overlaps, and its
samples at indices already released are dropped.

``pop()`` returns released :class:`AlignedFrame` and :class:`Gap` items in time order.

Device frames (:class:`~pipeline.core.block.FrameBlock`, ``update_frame``) are the same as their
rows fed as blocks, and are treated so, except in the common case: once every channel has been
released up to the same index with nothing pending (lockstep), a frame holding every channel
that continues all of them (seq and start as expected) is released at once as one
(channels, n) array (:class:`Rows`), without a step per channel. The channels' own counters and
expectations are brought up to date only when something else comes (a block, a frame that does
not continue, a counter read).

Per-channel blocks get the same in lockstep: the next block of each channel (same start, same
length, the expected seq) is gathered into a :class:`~pipeline.stream.align_state.Round`, and
the round is released as one (channels, n) array by the block that completes it, which is
where placing the blocks one by one would release it. Anything else first places the round's
blocks one by one, in the order they came (``tests/test_stream_rounds.py`` compares both).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.core.block import FrameBlock, SampleBlock
from pipeline.core.errors import DataError
from pipeline.stream._grid import sample_time_ns
from pipeline.stream.align_state import Round, _Channel, _Lockstep
from pipeline.stream.detect.stacking import row_selector


class Rows(Mapping):
    """The rows of a (channels, n) array as a read-only mapping name → row (views), made
    without a step per channel: a frame of thousands of channels is passed on as one array."""

    __slots__ = ("_index", "names", "stacked")

    def __init__(self, names: tuple[str, ...], stacked: np.ndarray,
                 index: dict[str, int] | None = None) -> None:
        self.names = names
        self.stacked = stacked
        self._index = index if index is not None else {n: k for k, n in enumerate(names)}

    def __getitem__(self, name: str) -> np.ndarray:
        return self.stacked[self._index[name]]

    def __iter__(self) -> Iterator[str]:
        return iter(self.names)

    def __len__(self) -> int:
        return len(self.names)


@dataclass(frozen=True)
class AlignedFrame:
    """Samples of every channel on the common grid: ``channels[name][k]`` is at grid index
    ``index + k``, time ``start_ns`` for k = 0. All arrays have ``n`` samples. ``channels`` is a
    dict, or :class:`Rows` over one (channels, n) array when the frame came whole from a
    :class:`~pipeline.core.block.FrameBlock` (:attr:`stacked` is then that array)."""

    start_ns: int
    rate_hz: float
    index: int
    channels: Mapping[str, np.ndarray]

    @property
    def n(self) -> int:
        """Samples per channel."""
        if isinstance(self.channels, Rows):
            return self.channels.stacked.shape[1]
        return next(iter(self.channels.values())).shape[0] if self.channels else 0

    @property
    def stacked(self) -> np.ndarray | None:
        """The (channels, n) array in channel order when there is one already, else None."""
        return self.channels.stacked if isinstance(self.channels, Rows) else None


@dataclass(frozen=True)
class Gap:
    """A discontinuity in one channel; the aligned output breaks at grid ``index``.

    kind: ``"time"``, ``"overlap"`` or ``"seq"``. expected_ns / got_ns: where the block should have
    started and where it did (int ns). expected_seq / got_seq: block sequence numbers.
    missing_samples: samples missing by time (negative for an overlap, 0 for a pure seq jump).
    """

    channel: str
    kind: str
    index: int
    expected_ns: int
    got_ns: int
    expected_seq: int
    got_seq: int
    missing_samples: int


def nonfinite_rows(names: Sequence[str], rows: np.ndarray) -> list[str]:
    """Names of the rows holding a NaN or an infinity."""
    bad = ~np.isfinite(rows).all(axis=1)
    return [names[k] for k in np.flatnonzero(bad)]


class ChannelAligner:
    """Streaming aligner of ``channels`` (names) sampled at ``rate_hz`` Hz.

    ``update(block)`` takes one SampleBlock of any of the channels and returns ``self``;
    ``pop()`` returns the frames and gaps released since the last call. ``received``,
    ``released`` and ``dropped`` count samples per channel (received = released + dropped +
    pending).
    """

    def __init__(self, channels: Sequence[str], rate_hz: float) -> None:
        if not channels:
            raise DataError("aligner needs at least one channel")
        if len(set(channels)) != len(channels):
            raise DataError(f"duplicate channel names in {list(channels)}")
        if not rate_hz > 0:
            raise DataError(f"rate_hz must be > 0, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self._names = list(channels)
        self._ch = {name: _Channel() for name in self._names}
        self._grid_t0: int | None = None
        self._next: int | None = None  # next grid index to release; None while (re)syncing
        self._gaps: list[Gap] = []  # pending, sorted by index
        self._out: list[AlignedFrame | Gap] = []
        # The channels with no data at _next (or, while syncing, with no data at all), which
        # hold every release back; None = not known. While one of them still has none, a
        # contiguous block cannot release anything and update() skips the scan over every
        # channel, which would make a round of one block per channel quadratic in the number
        # of channels.
        self._waiting: set[str] | None = None
        self._names_t = tuple(self._names)
        self._index = {n: k for k, n in enumerate(self._names)}
        # Lockstep: every channel released up to _next, nothing pending, no gap, each expecting
        # the same seq at the same time (what whole frames of every channel leave behind). A
        # frame that continues it is released as it is, with no step per channel; the
        # channels' own state is brought up to date (_sync) only when something else comes.
        self._lock: _Lockstep | None = None
        self._plans: dict[tuple[str, ...], tuple[list[int], slice | list[int] | None]] = {}
        self._round: Round | None = None  # blocks gathered in lockstep (update)

    # -- counters ----------------------------------------------------------------------------
    @property
    def received(self) -> dict[str, int]:
        self._settle()
        return {n: c.received for n, c in self._ch.items()}

    @property
    def released(self) -> dict[str, int]:
        self._settle()
        return {n: c.released for n, c in self._ch.items()}

    @property
    def dropped(self) -> dict[str, int]:
        self._settle()
        return {n: c.dropped for n, c in self._ch.items()}

    @property
    def pending(self) -> dict[str, int]:
        self._settle()
        return {n: sum(v.shape[0] for _, v in c.pieces) for n, c in self._ch.items()}

    @property
    def phase_ns(self) -> dict[str, int]:
        """Offset of each channel's latest block start from the grid, ns (|.| <= half a sample
        for contiguous data; grows if a device clock runs off the nominal rate)."""
        self._sync()
        return {n: c.phase_ns for n, c in self._ch.items()}

    def _sync(self) -> None:
        """Write the lockstep's shared state back into every channel (it stays in lockstep)."""
        lock = self._lock
        if lock is None or not lock.samples:
            return
        for c in self._ch.values():
            c.received += lock.samples
            c.released += lock.samples
            c.expect_ns, c.expect_seq, c.expect_idx = lock.expect_ns, lock.expect_seq, lock.idx
            c.phase_ns = lock.phase_ns
        lock.samples = 0

    def _settle(self) -> None:
        """Bring the channels' own state up to date (for a counter read): a round being
        gathered is placed block by block, which leaves lockstep; otherwise it is kept."""
        if self._round is not None:
            self._leave_lockstep()
        else:
            self._sync()

    def _leave_lockstep(self) -> None:
        """Leave lockstep: every channel's own state brought up to date, and a round being
        gathered placed block by block (:meth:`_place`), as it would have been without it."""
        blocks = self._round.blocks if self._round is not None else ()
        self._round = None
        self._sync()
        self._lock = None
        for b in blocks:
            self._place(b)

    def _try_lockstep(self) -> None:
        if self._lock is not None or self._gaps or self._next is None:
            return
        first = next(iter(self._ch.values()))
        key = (first.expect_ns, first.expect_seq, first.expect_idx)
        if key[0] is None or key[2] != self._next:
            return
        for c in self._ch.values():
            if c.pieces or (c.expect_ns, c.expect_seq, c.expect_idx) != key:
                return
        self._lock = _Lockstep(key[0], key[1], key[2], first.phase_ns)

    def _at_rate(self, rate_hz: float) -> bool:
        """Whether a block's or frame's rate is the aligner's (to 1e-9 of it)."""
        return abs(rate_hz - self.rate_hz) <= 1e-9 * self.rate_hz

    def grid_time(self, index: int) -> int:
        return sample_time_ns(self._grid_t0, self.rate_hz, index)

    # -- input -------------------------------------------------------------------------------
    def update(self, block: SampleBlock) -> ChannelAligner:
        """Place one block and release what every channel now covers.

        In lockstep, a block that continues it is gathered into a :class:`Round` instead; when
        every channel's block of that time is in, the round is released as one (channels, n)
        array: the frame placing each block would release, with no step per channel."""
        if self._lock is not None:
            if self._gather(block):
                return self
            self._leave_lockstep()
        self._place(block)
        ch = self._ch[block.channel]
        if self._next == ch.expect_idx and not ch.pieces:
            self._try_lockstep()  # this block completed a release: every channel may be level
        return self

    def _gather(self, block: SampleBlock) -> bool:
        """Put ``block`` in the round when it continues the lockstep; False when it does not."""
        lock = self._lock
        k = self._index.get(block.channel)
        if (k is None or block.seq != lock.expect_seq or not block.values.shape[0]
                or abs(block.start_ns - lock.expect_ns) > 0.5e9 / self.rate_hz
                or not self._at_rate(block.rate_hz)
                or self._round is not None and not self._round.takes(k, block)):
            return False
        values = block.values
        # v·v is finite when every sample is (and |v| < 1e154): one pass, where isfinite is two
        if not math.isfinite(values.dot(values)) and not np.isfinite(values).all():
            raise DataError(f"channel {block.channel!r}: block seq {block.seq} has non-finite "
                            "samples")
        if self._round is None:
            self._round = Round(len(self._names), block)
        if self._round.add(k, block):
            rows, self._round = self._round.rows, None
            self._release_whole(rows, block.start_ns, block.end_ns, block.seq)
        return True

    def _release_whole(self, rows: np.ndarray, start_ns: int, end_ns: int, seq: int) -> None:
        """Release ``rows`` (channels, n), every channel's samples from ``start_ns`` to
        ``end_ns`` with sequence number ``seq``, as the next frame of the lockstep."""
        lock = self._lock
        n, start = rows.shape[1], lock.idx
        lock.phase_ns = start_ns - self.grid_time(start)
        if n:
            self._out.append(AlignedFrame(self.grid_time(start), self.rate_hz, start,
                                          Rows(self._names_t, rows, self._index)))
            lock.idx += n
            self._next = lock.idx
        lock.samples += n
        lock.expect_ns, lock.expect_seq = end_ns, seq + 1

    def _place(self, block: SampleBlock) -> None:
        """Place one block on its channel (not in lockstep) and release what can be."""
        ch = self._ch.get(block.channel)
        if ch is None:
            raise DataError(f"block of unknown channel {block.channel!r} (aligner has "
                            f"{self._names})")
        if not self._at_rate(block.rate_hz):
            raise DataError(f"channel {block.channel!r}: block seq {block.seq} at "
                            f"{block.rate_hz} Hz, aligner expects {self.rate_hz} Hz")
        if not np.all(np.isfinite(block.values)):
            raise DataError(f"channel {block.channel!r}: block seq {block.seq} has non-finite "
                            "samples")
        if self._grid_t0 is None:
            self._grid_t0 = block.start_ns
        half = 0.5e9 / self.rate_hz
        values = block.values
        ch.received += block.n
        if ch.expect_ns is None:
            idx = self._nearest(block.start_ns)
        elif abs(block.start_ns - ch.expect_ns) <= half and block.seq == ch.expect_seq:
            idx = ch.expect_idx
        else:
            if abs(block.start_ns - ch.expect_ns) <= half:
                kind, idx = "seq", ch.expect_idx
            else:
                idx = self._nearest(block.start_ns)
                kind = "time" if idx > ch.expect_idx else "overlap"
                if idx == ch.expect_idx:  # off by more than half a sample but rounds back
                    kind = "time" if block.start_ns > ch.expect_ns else "overlap"
            gap = Gap(block.channel, kind, ch.expect_idx, ch.expect_ns, block.start_ns,
                      ch.expect_seq, block.seq, idx - ch.expect_idx)
            self._gaps.append(gap)
            self._gaps.sort(key=lambda g: g.index)
            if idx < ch.expect_idx:
                # Overlap (the device clock went back): the newer block wins over the pending,
                # unreleased samples it overlaps, which are dropped and counted, so the pieces stay
                # ordered by index. New samples at indices already released are dropped by
                # _release (a released frame cannot be taken back).
                ch.drop_from(idx)
            end_idx = idx + block.n
            if values.shape[0]:
                ch.pieces.append([idx, values])
            ch.expect_ns, ch.expect_seq, ch.expect_idx = block.end_ns, block.seq + 1, end_idx
            ch.phase_ns = block.start_ns - self.grid_time(idx)
            self._release()
            return
        if values.shape[0]:
            ch.pieces.append([idx, values])
        ch.phase_ns = block.start_ns - self.grid_time(idx)
        ch.expect_ns, ch.expect_seq, ch.expect_idx = block.end_ns, block.seq + 1, idx + block.n
        if self._waiting is not None:
            if values.shape[0]:
                self._waiting.discard(block.channel)  # its data now reaches past _next
            if self._waiting:
                return  # still held back: nothing to release
        self._release()

    def update_frame(self, frame: FrameBlock) -> ChannelAligner:
        """Place a frame: its rows of this aligner's channels (other rows are not looked at).

        The same as :meth:`update` with each row as a block (seq = the frame's seq), and done
        so when the frame does not simply continue a lockstep of every channel; when it does, it
        is released whole as one (channels, n) array, with no step per channel.
        """
        plan = self._plans.get(frame.channels)
        if plan is None:
            at = {n: k for k, n in enumerate(frame.channels)}
            rows = [at[n] for n in self._names if n in at]
            whole = row_selector(rows) if len(rows) == len(self._names) else None
            if len(self._plans) > 64:
                self._plans.clear()
            plan = self._plans[frame.channels] = (sorted(rows), whole)  # slow path: frame order
        rows, whole = plan
        lock = self._lock
        if (whole is not None and lock is not None and self._round is None
                and frame.seq == lock.expect_seq
                and abs(frame.start_ns - lock.expect_ns) <= 0.5e9 / self.rate_hz
                and self._at_rate(frame.rate_hz)):
            values = frame.values[whole]
            if not np.isfinite(values).all():
                raise DataError(f"frame of {frame.source!r}: seq {frame.seq} has non-finite "
                                f"samples in {nonfinite_rows(self._names, values)[:5]}")
            self._release_whole(values, frame.start_ns, frame.end_ns, frame.seq)
            return self
        for k in rows:
            self.update(frame.block(k))
        if whole is not None:
            self._try_lockstep()
        return self

    def pop(self) -> list[AlignedFrame | Gap]:
        """Frames and gaps released since the last call, in time order."""
        out, self._out = self._out, []
        return out

    # -- internals ---------------------------------------------------------------------------
    def _nearest(self, t_ns: int) -> int:
        k = round((t_ns - self._grid_t0) * self.rate_hz / 1e9)
        # settle float round-off on the exact grid
        while abs(self.grid_time(k + 1) - t_ns) < abs(self.grid_time(k) - t_ns):
            k += 1
        while abs(self.grid_time(k - 1) - t_ns) < abs(self.grid_time(k) - t_ns):
            k -= 1
        return k

    def _resync(self) -> bool:
        firsts = [c.first_index() for c in self._ch.values()]
        if any(f is None for f in firsts):
            self._waiting = {n for n, c in self._ch.items() if c.first_index() is None}
            return False
        start = max(firsts)
        if self._next is not None:
            start = max(start, self._next)
        for c in self._ch.values():
            c.drop_before(start)
        self._next = start
        return True

    def _release(self) -> None:
        self._waiting = None
        while True:
            if self._next is None and not self._resync():
                return
            if self._gaps and self._gaps[0].index <= self._next:
                self._out.append(self._gaps.pop(0))
                # every channel's data before the break is released; resume where all have data
                # (all data before the break has been released, so what is left lies after it)
                self._next = None
                if not self._resync():
                    return
                continue
            # Samples arriving for indices already released or skipped are dropped, counted.
            for c in self._ch.values():
                if c.pieces and c.pieces[0][0] < self._next:
                    c.drop_before(self._next)
            covered = {n: c.covered_until(self._next) for n, c in self._ch.items()}
            stop = min(covered.values())
            if stop <= self._next:
                self._waiting = {n for n, end in covered.items() if end <= self._next}
                return
            if self._gaps:
                stop = min(stop, self._gaps[0].index)
            start = self._next
            chans = {name: self._ch[name].take(start, stop) for name in self._names}
            self._out.append(AlignedFrame(self.grid_time(start), self.rate_hz, start, chans))
            self._next = stop
