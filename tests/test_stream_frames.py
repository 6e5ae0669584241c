"""A device's frame (FrameBlock) through the aligner and the passage pipeline gives what its rows
fed one by one as SampleBlocks give: the same aligned samples, gaps, counters and results.

The aligner releases a frame that continues every channel's stream whole (lockstep, no step per
channel); anything else (first frame, a gap, a frame missing channels, blocks between frames)
goes the per-channel way. Both are compared here with the per-block reference.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.block import FrameBlock, SampleBlock
from pipeline.sim.streams import passage_series
from pipeline.stream.align import AlignedFrame, ChannelAligner, Gap
from tests.support.streamed_demo import demo_site, stream

RATE = 1000.0
T0 = 1_700_000_000_000_000_000
STEP = 1_000_000  # ns per sample at 1 kHz
NAMES = ["w:a", "w:b", "w:c", "w:d"]


def _frames(seed: int) -> list[FrameBlock]:
    """Frames of NAMES (the device's order differs from the aligner's, plus a row it does not
    know), random lengths, with a seq jump, a time hole and an overlap."""
    rng = np.random.default_rng(seed)
    order = ("w:c", "x:extra", "w:a", "w:d", "w:b")
    out, pos, seq = [], 0, 0
    for j in range(40):
        n = int(rng.integers(0, 30))
        if j == 12:
            seq += 3  # seq jump, contiguous time
        if j == 20:
            pos += 7  # a hole of 7 samples
        if j == 28:
            pos -= 4  # overlap: the clock went back
        out.append(FrameBlock("dev", T0 + pos * STEP, RATE, order, ("m",) * 5,
                              rng.normal(size=(5, n)), seq))
        pos += n
        seq += 1
    return out


def _flatten(items: list) -> tuple[dict[str, np.ndarray], list[Gap]]:
    chans = {n: [] for n in NAMES}
    gaps = []
    for it in items:
        if isinstance(it, Gap):
            gaps.append(it)
            continue
        assert isinstance(it, AlignedFrame)
        for n in NAMES:
            chans[n].append(np.asarray(it.channels[n]))
    return {n: np.concatenate(v) if v else np.zeros(0) for n, v in chans.items()}, gaps


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_frames_align_as_their_rows_do(seed: int) -> None:
    frames = _frames(seed)
    by_frame, by_block = ChannelAligner(NAMES, RATE), ChannelAligner(NAMES, RATE)
    got, want = [], []
    for f in frames:
        by_frame.update_frame(f)
        got += by_frame.pop()
        for k, name in enumerate(f.channels):
            if name in NAMES:
                by_block.update(f.block(k))
        want += by_block.pop()
    g_chans, g_gaps = _flatten(got)
    w_chans, w_gaps = _flatten(want)
    assert g_gaps == w_gaps and len(w_gaps) == 3 * len(NAMES)  # each channel breaks
    for n in NAMES:
        np.testing.assert_array_equal(g_chans[n], w_chans[n])
    assert sum(w_chans["w:a"].shape) > 500
    # the lockstep path released whole frames (one item per frame in steady state)
    assert any(isinstance(it, AlignedFrame) and it.stacked is not None for it in got)
    for counter in ("received", "released", "dropped", "pending", "phase_ns"):
        assert getattr(by_frame, counter) == getattr(by_block, counter), counter


def test_blocks_between_frames_leave_the_lockstep_exactly() -> None:
    rng = np.random.default_rng(5)
    a, b = ChannelAligner(NAMES, RATE), ChannelAligner(NAMES, RATE)
    got, want = [], []
    pos = 0
    for seq in range(10):
        f = FrameBlock("dev", T0 + pos * STEP, RATE, tuple(NAMES), ("m",) * 4,
                       rng.normal(size=(4, 10)), seq)
        if seq in (4, 5):  # this frame's rows come as blocks, w:d first
            for blk in sorted(f.blocks(), key=lambda x: x.channel != "w:d"):
                a.update(blk)
        else:
            a.update_frame(f)
        for blk in f.blocks():
            b.update(blk)
        got += a.pop()
        want += b.pop()
        pos += 10
    for n in NAMES:
        np.testing.assert_array_equal(_flatten(got)[0][n], _flatten(want)[0][n])
    assert a.received == b.received == {n: 100 for n in NAMES}
    assert a.released == b.released


def test_non_finite_frame_is_refused_with_the_channel_named() -> None:
    al = ChannelAligner(NAMES, RATE)
    v = np.zeros((4, 5))
    al.update_frame(FrameBlock("dev", T0, RATE, tuple(NAMES), ("m",) * 4, v, 0))
    al.update_frame(FrameBlock("dev", T0 + 5 * STEP, RATE, tuple(NAMES), ("m",) * 4, v, 1))
    v = v.copy()
    v[2, 3] = np.nan
    with pytest.raises(Exception, match="w:c"):
        al.update_frame(FrameBlock("dev", T0 + 10 * STEP, RATE, tuple(NAMES), ("m",) * 4, v, 2))


def test_pipeline_results_from_frames_equal_those_from_blocks() -> None:
    site = demo_site(passages=2)
    series = passage_series(site)
    blocks, frames = stream(site, series), stream(site, series, frames=True)
    assert [r["status"] for r in blocks.results] == ["ok", "ok"]
    assert frames.results == blocks.results  # every field, EI to the last bit
    assert frames.counters.blocks == blocks.counters.blocks
    assert frames.counters.samples == blocks.counters.samples
    # the T: row is not aligned (counted as an ignored block) but its mean is kept
    assert frames.counters.ignored_blocks == blocks.counters.blocks["w:s3"]
    assert blocks.counters.ignored_blocks == 0
    assert frames._take_temperature() == 12.5 and blocks._take_temperature() is None


def test_frame_block_checks_its_shape() -> None:
    with pytest.raises(ValueError, match="shape"):
        FrameBlock("dev", T0, RATE, ("a", "b"), ("m", "m"), np.zeros((3, 4)), 0)
    with pytest.raises(ValueError, match="duplicate"):
        FrameBlock("dev", T0, RATE, ("a", "a"), ("m", "m"), np.zeros((2, 4)), 0)
    with pytest.raises(ValueError, match="starts at"):
        FrameBlock.of_blocks("dev", [SampleBlock("a", T0, RATE, np.zeros(3), 0),
                                     SampleBlock("b", T0 + STEP, RATE, np.zeros(3), 0)])


def test_the_same_refusal_frame_after_frame_is_logged_once_and_counted(caplog) -> None:
    """Frames at a rate the detector cannot take (2.56 MHz: its envelope and reference windows
    would exceed 2^20 and 2^21 samples) are each refused; the refusal is logged once."""
    from pipeline.stream.identifier import PassagePipeline

    site = demo_site(passages=1)
    pipe = PassagePipeline(site, diagnose=False)
    names = tuple(pipe.channels)
    rate = 2.56e6
    with caplog.at_level("WARNING", logger="pipeline.stream.identifier"):
        for seq in range(5):
            pipe.feed_frame(FrameBlock("dev", T0 + seq * 10 * 390, rate, names,
                                       ("m",) * len(names), np.zeros((len(names), 10)), seq))
    assert pipe.counters.errors == 5
    assert "ConfigError" in pipe.last_error and "2560000" in pipe.last_error
    logged = [r for r in caplog.records if "restarts its streaming stages" in r.getMessage()]
    assert len(logged) == 1
