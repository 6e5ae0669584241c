"""The aligner's state (:mod:`pipeline.stream.align`): each channel's pending samples, the state
all channels share in lockstep, and the round of blocks being gathered in lockstep."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from pipeline.core.block import SampleBlock


@dataclass
class _Lockstep:
    """The state every channel shares in lockstep; ``samples``: received and released by each
    since the channels' own counters were last brought up to date."""

    expect_ns: int
    expect_seq: int
    idx: int
    phase_ns: int
    samples: int = 0


class Round:
    """The blocks of one time gathered in lockstep, one per channel, all starting at
    ``start_ns`` with ``n`` samples: when every channel's block is in, ``rows`` (channels, n)
    is released whole, as a device frame of them would be. Each block's samples are copied
    into its row when it comes, while they are still in the cache."""

    __slots__ = ("blocks", "filled", "n", "rows", "start_ns")

    def __init__(self, channels: int, block: SampleBlock) -> None:
        self.start_ns, self.n = block.start_ns, block.values.shape[0]
        self.rows = np.empty((channels, self.n))
        self.filled = bytearray(channels)  # 1 where the channel's block is in
        self.blocks: list[SampleBlock] = []  # in arrival order, to replay if the round breaks

    def takes(self, k: int, block: SampleBlock) -> bool:
        """Whether ``block`` (of channel row ``k``) belongs to this round: same start, same
        length, and its channel has none in the round yet."""
        return (not self.filled[k] and block.start_ns == self.start_ns
                and block.values.shape[0] == self.n)

    def add(self, k: int, block: SampleBlock) -> bool:
        """Put ``block`` in row ``k``; True when every row is filled."""
        self.rows[k] = block.values
        self.filled[k] = 1
        self.blocks.append(block)
        return len(self.blocks) == len(self.filled)


@dataclass
class _Channel:
    pieces: deque = field(default_factory=deque)  # [grid start index, values], contiguous
    expect_ns: int | None = None
    expect_seq: int = 0
    expect_idx: int = 0
    received: int = 0
    released: int = 0
    dropped: int = 0
    phase_ns: int = 0

    def first_index(self) -> int | None:
        return self.pieces[0][0] if self.pieces else None

    def covered_until(self, start: int) -> int:
        """End (exclusive) of the contiguous data from ``start``; ``start`` when none."""
        end = start
        for s, v in self.pieces:
            if s > end:
                break
            end = max(end, s + v.shape[0])
        return end

    def drop_before(self, index: int) -> int:
        n = 0
        while self.pieces and self.pieces[0][0] < index:
            s, v = self.pieces[0]
            cut = min(index - s, v.shape[0])
            n += cut
            if cut == v.shape[0]:
                self.pieces.popleft()
            else:
                self.pieces[0] = [index, v[cut:]]
        self.dropped += n
        return n

    def drop_from(self, index: int) -> int:
        """Drop the pending samples at grid indices >= ``index`` (counted)."""
        n = 0
        while self.pieces and self.pieces[-1][0] + self.pieces[-1][1].shape[0] > index:
            s, v = self.pieces[-1]
            keep = max(index - s, 0)
            n += v.shape[0] - keep
            if keep == 0:
                self.pieces.pop()
            else:
                self.pieces[-1] = [s, v[:keep]]
        self.dropped += n
        return n

    def take(self, start: int, stop: int) -> np.ndarray:
        parts = []
        while self.pieces and self.pieces[0][0] < stop:
            s, v = self.pieces[0]
            k = min(stop - s, v.shape[0])
            parts.append(v[:k])
            if k == v.shape[0]:
                self.pieces.popleft()
            else:
                self.pieces[0] = [s + k, v[k:]]
        out = parts[0] if len(parts) == 1 else np.concatenate(parts)
        self.released += out.shape[0]
        return out
