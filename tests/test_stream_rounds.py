"""Per-channel blocks gathered in lockstep (rounds) release what placing each block releases.

In lockstep (every channel released to the same index, nothing pending), the aligner gathers the
next block of each channel into a round and releases the round as one (channels, n) array when
the last one is in. Any block that does not continue the lockstep (another length or start, a
seq jump, a repeat, a hole, an overlap), a frame, or a counter read places the round's blocks
one by one first. Compared here with the aligner that places every block on its own
(``tests/support/oracles.py::BlockByBlockAligner``), on random streams of all of these.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.block import FrameBlock, SampleBlock
from pipeline.core.errors import DataError
from pipeline.stream.align import AlignedFrame, ChannelAligner, Gap
from tests.support.oracles import BlockByBlockAligner

RATE = 1000.0
T0 = 1_700_000_000_000_000_000
STEP = 1_000_000  # ns per sample at 1 kHz
NAMES = ["w:a", "w:b", "w:c", "w:d", "w:e"]


def _stream(seed: int) -> list:
    """Rounds of one block per channel in a random channel order; now and then a disturbance:
    a channel's block of another length, a seq jump, a repeated block, a hole, an overlap, an
    empty block, a whole frame, or a counter read (the string "read") in mid-round."""
    rng = np.random.default_rng(seed)
    items, pos, seq = [], 0, 0
    for _ in range(120):
        n = int(rng.integers(1, 40))
        event = rng.choice(["none"] * 12 + ["length", "seq", "repeat", "hole", "overlap",
                                             "empty", "frame", "read"])
        if event == "frame":
            items.append(FrameBlock("dev", T0 + pos * STEP, RATE, tuple(NAMES),
                                    ("m",) * len(NAMES), rng.normal(size=(len(NAMES), n)), seq))
            pos, seq = pos + n, seq + 1
            continue
        order = rng.permutation(len(NAMES))
        odd = int(order[int(rng.integers(0, len(NAMES)))])
        for k in order:
            name, start, m, s = NAMES[k], pos, n, seq
            if k == odd and event == "length":
                m = n + int(rng.integers(1, 5))
            if k == odd and event == "seq":
                s = seq + 2
            if k == odd and event == "hole":
                start = pos + 3
            if k == odd and event == "overlap":
                start = pos - 2
            if k == odd and event == "empty":
                items.append(SampleBlock(name, T0 + start * STEP, RATE, np.zeros(0), s))
            items.append(SampleBlock(name, T0 + start * STEP, RATE, rng.normal(size=m), s))
            if k == odd and event == "repeat":
                items.append(items[-1])
            if k == odd and event == "read":
                items.append("read")
        pos, seq = pos + n, seq + 1
    return items


def _flatten(items: list) -> tuple[dict[str, np.ndarray], list[Gap], list[tuple[int, int]]]:
    chans: dict[str, list] = {n: [] for n in NAMES}
    gaps, spans = [], []
    for it in items:
        if isinstance(it, Gap):
            gaps.append(it)
            continue
        assert isinstance(it, AlignedFrame)
        spans.append((it.index, it.n))
        for n in NAMES:
            chans[n].append(np.asarray(it.channels[n]))
    return {n: np.concatenate(v) if v else np.zeros(0) for n, v in chans.items()}, gaps, spans


COUNTERS = ("received", "released", "dropped", "pending", "phase_ns")


def _feed(al: ChannelAligner, item) -> None:
    if isinstance(item, FrameBlock):
        al.update_frame(item)
    elif isinstance(item, SampleBlock):
        al.update(item)


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_rounds_release_what_placing_each_block_releases(seed: int) -> None:
    rounds, reference = ChannelAligner(NAMES, RATE), BlockByBlockAligner(NAMES, RATE)
    got, want = [], []
    for item in _stream(seed):
        if item == "read":
            for counter in COUNTERS:
                assert getattr(rounds, counter) == getattr(reference, counter), counter
            continue
        _feed(rounds, item)
        _feed(reference, item)
        got += rounds.pop()
        want += reference.pop()
    g_chans, g_gaps, g_spans = _flatten(got)
    w_chans, w_gaps, w_spans = _flatten(want)
    assert g_gaps == w_gaps and len(w_gaps) >= 10
    for n in NAMES:
        np.testing.assert_array_equal(g_chans[n], w_chans[n])
    assert w_chans["w:a"].shape[0] > 1000
    # The same frames (start index and length), released at the same items: the round is
    # released by the block that completes it, as the last block's placing would be.
    assert g_spans == w_spans
    for counter in COUNTERS:
        assert getattr(rounds, counter) == getattr(reference, counter), counter
    # Rounds were gathered (40 % of the rounds are disturbed, and the one after a disturbance
    # is placed block by block): many frames came whole, from a round or a device frame.
    whole = sum(1 for it in got if isinstance(it, AlignedFrame) and it.stacked is not None)
    assert whole > 0.3 * len(g_spans)


def test_a_non_finite_block_in_a_round_is_refused_with_its_channel_named() -> None:
    al = ChannelAligner(NAMES, RATE)
    for seq in range(2):
        for name in NAMES:
            al.update(SampleBlock(name, T0 + 10 * seq * STEP, RATE, np.zeros(10), seq))
    first, second = al.pop()
    assert first.stacked is None and second.stacked is not None  # the second came whole
    al.update(SampleBlock("w:a", T0 + 20 * STEP, RATE, np.zeros(10), 2))
    bad = np.zeros(10)
    bad[4] = np.inf
    with pytest.raises(DataError, match="'w:c'.*non-finite"):
        al.update(SampleBlock("w:c", T0 + 20 * STEP, RATE, bad, 2))
    assert al.pending["w:a"] == 10 and al.pending["w:c"] == 0
