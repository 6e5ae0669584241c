"""Channel alignment and passage assembly: chunk invariance, gaps, bounded memory, oracles."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.block import SampleBlock
from pipeline.core.errors import DataError
from pipeline.stream.align import AlignedFrame, ChannelAligner, Gap
from pipeline.stream.detect.detector import detect_passages
from pipeline.stream.detect.types import AxleEvent, DetectParams, SampleCounts
from pipeline.stream.integrator import integrate
from pipeline.stream.windows import PassageAssembler, assemble_passages
from tests.support.oracles import FullScanAligner
from tests.support.synth import SynthPassage, synth_record

RATE = 1000.0
NS = 1_000_000  # ns per sample at 1 kHz
PARAMS = DetectParams(f1_hz=3.0, force_threshold=5e4)


def interleaved_blocks(rec, rng, max_block=300, skip=None):
    """SampleBlocks of every channel in seeded random sizes (0 and 1 included), randomly
    interleaved; ``skip`` = (channel, block number) to drop (a lost block)."""
    names = list(rec.channels)
    n = len(rec.channels[names[0]])
    pos = dict.fromkeys(names, 0)
    seq = dict.fromkeys(names, 0)
    while any(pos[c] < n for c in names):
        c = names[int(rng.integers(len(names)))]
        if pos[c] >= n:
            continue
        k = min(int(rng.choice([0, 1, int(rng.integers(2, max_block))])), n - pos[c])
        block = SampleBlock(c, rec.t0_ns + pos[c] * NS, RATE, rec.channels[c][pos[c]:pos[c] + k],
                            seq[c])
        if skip != (c, seq[c]):
            yield block
        pos[c] += k
        seq[c] += 1


def run_stream(rec, seed, axles=(), skip=None):
    rng = np.random.default_rng(seed)
    aligner = ChannelAligner(list(rec.channels), RATE)
    asm = PassageAssembler(PARAMS)
    for ev in axles:
        asm.add_axle(ev)
    items = []
    for block in interleaved_blocks(rec, rng, skip=skip):
        for item in aligner.update(block).pop():
            items.append(item)
            asm.update(item)
    return aligner, asm, items


def record():
    passages = (SynthPassage(8.0, 3.0), SynthPassage(28.0, 2.0, amp=3e-3),
                SynthPassage(29.5, 1.0, amp=2e-3))  # a second vehicle before the first decayed
    return synth_record(21, 50.0, passages, force=True)


# -- alignment --------------------------------------------------------------------------------

def test_aligner_interleaved_with_different_starts():
    rng = np.random.default_rng(1)
    data = {c: rng.standard_normal(3000) for c in ("w:a", "w:b", "F:c")}
    starts = {"w:a": 0, "w:b": 7, "F:c": 120}  # channels start at different samples
    aligner = ChannelAligner(list(data), RATE)
    pos = dict(starts)
    seq = dict.fromkeys(data, 0)
    while any(pos[c] < 3000 for c in data):
        c = list(data)[int(rng.integers(3))]
        if pos[c] >= 3000:
            continue
        k = min(int(rng.integers(0, 90)), 3000 - pos[c])
        aligner.update(SampleBlock(c, 5_000 * NS + pos[c] * NS + 200, RATE,
                                   data[c][pos[c]:pos[c] + k], seq[c]))  # 200 ns jitter-free phase
        pos[c] += k
        seq[c] += 1
    items = aligner.pop()
    assert all(isinstance(i, AlignedFrame) for i in items)
    index = items[0].index
    for f in items:  # contiguous frames on the common grid
        assert f.index == index and f.start_ns == aligner.grid_time(f.index)
        index += f.n
    for c in data:
        got = np.concatenate([f.channels[c] for f in items])
        assert np.array_equal(got, data[c][120:])  # released from the latest start, exactly
    assert aligner.dropped == {"w:a": 120, "w:b": 113, "F:c": 0}
    for c in data:
        assert aligner.received[c] == aligner.released[c] + aligner.dropped[c] + aligner.pending[c]


def test_aligner_reports_gaps_and_never_bridges_them():
    rng = np.random.default_rng(2)
    data = {c: rng.standard_normal(2000) for c in ("w:a", "w:b")}
    aligner = ChannelAligner(list(data), RATE)
    for k in range(20):  # 100-sample blocks; w:a loses block 5, w:b has a seq jump at 12
        for c in data:
            if c == "w:a" and k == 5:
                continue
            seq = k + 1 if (c == "w:b" and k >= 12) else k
            aligner.update(SampleBlock(c, k * 100 * NS, RATE, data[c][k * 100:(k + 1) * 100],
                                       seq))
    items = aligner.pop()
    gaps = [i for i in items if isinstance(i, Gap)]
    assert [(g.channel, g.kind, g.index, g.missing_samples) for g in gaps] == [
        ("w:a", "time", 500, 100), ("w:b", "seq", 1200, 0)]
    frames = [i for i in items if isinstance(i, AlignedFrame)]
    for f in frames:  # no frame spans a break
        assert not (f.index < 500 < f.index + f.n) and not (f.index < 1200 < f.index + f.n)
        for c in data:
            assert np.array_equal(f.channels[c], data[c][f.index:f.index + f.n])
    assert aligner.dropped == {"w:a": 0, "w:b": 100}  # w:b's samples in w:a's hole
    assert sum(f.n for f in frames) == 1900


@pytest.mark.parametrize("seed", [5, 6])
def test_aligner_shortcut_releases_exactly_what_a_full_scan_does(seed):
    """40 channels, different starts, random block sizes and interleaving, a lost block, a
    sequence jump and a clock that goes back: the same frames, gaps and counters as the aligner
    that scans every channel on every block."""
    rng = np.random.default_rng(seed)
    names = [f"w:{i}" for i in range(40)]
    n = 4000
    data = {c: rng.standard_normal(n) for c in names}
    pos = {c: int(rng.integers(0, 50)) for c in names}
    seq = dict.fromkeys(names, 0)
    blocks = []
    while any(pos[c] < n for c in names):
        c = names[int(rng.integers(len(names)))]
        if pos[c] >= n:
            continue
        k = min(int(rng.integers(0, 120)), n - pos[c])
        start = pos[c]
        if c == "w:3" and seq[c] == 9:
            start -= 30  # the device clock went back 30 samples
        blocks.append(SampleBlock(c, start * NS, RATE, data[c][start:start + k], seq[c]))
        if c == "w:7" and seq[c] == 5:
            blocks.pop()  # lost
        if c == "w:11" and seq[c] == 12:
            seq[c] += 1  # sequence jump, times contiguous
        pos[c] = start + k
        seq[c] += 1
    fast, full = ChannelAligner(names, RATE), FullScanAligner(names, RATE)
    out_fast, out_full = [], []
    for b in blocks:
        out_fast += fast.update(b).pop()
        out_full += full.update(b).pop()
    assert [type(i) for i in out_fast] == [type(i) for i in out_full]
    assert sum(isinstance(i, Gap) for i in out_fast) == 3
    for a, b in zip(out_fast, out_full):
        if isinstance(a, Gap):
            assert a == b
        else:
            assert (a.index, a.start_ns, a.n) == (b.index, b.start_ns, b.n)
            assert all(np.array_equal(a.channels[c], b.channels[c]) for c in names)
    assert (fast.received, fast.released, fast.dropped, fast.pending) == (
        full.received, full.released, full.dropped, full.pending)


def test_aligner_rejects_bad_blocks():
    aligner = ChannelAligner(["w:a"], RATE)
    with pytest.raises(DataError, match="w:zz"):
        aligner.update(SampleBlock("w:zz", 0, RATE, np.zeros(3), 0))
    with pytest.raises(DataError, match="w:a"):
        aligner.update(SampleBlock("w:a", 0, 500.0, np.zeros(3), 0))


# -- assembly ---------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [3, 4])
def test_random_blocks_give_batch_passages_exactly(seed):
    rec = record()
    axles = [AxleEvent(rec.t0_ns + 28_000_000_000, rec.t0_ns + 30_500_000_000)]
    want = assemble_passages(rec.t0_ns, RATE, rec.channels, PARAMS, axles=axles)
    windows = detect_passages(rec.t0_ns, RATE, rec.channels, PARAMS, axles=axles)
    assert [p.window for p in want] == windows and len(windows) == 2
    _, asm, _ = run_stream(rec, seed, axles=axles)
    got = asm.pop_completed()
    assert [p.window for p in got] == windows
    pre = SampleCounts.of(PARAMS, RATE).pre
    for g, w in zip(got, want):
        assert g.t0_ns == w.t0_ns and g.n_pre == w.n_pre == pre
        assert list(g.channels) == list(rec.channels)
        for c in rec.channels:
            assert np.array_equal(g.channels[c], w.channels[c])
            # the running integral equals the batch one on the same samples, to the last bit
            assert g.integrals[c] == w.integrals[c]
            assert g.integrals[c] == integrate(g.t0_ns, RATE, g.channels[c],
                                               (g.window.start_ns, g.window.end_ns))
        # numpy oracle on the window samples
        y = g.channels["w:s1"][g.n_pre:]
        assert g.integrals["w:s1"].integral == pytest.approx(np.trapezoid(y, dx=1e-3), rel=1e-12)


def test_live_integral_during_passage_matches_trapezoid():
    rec = record()
    asm = PassageAssembler(PARAMS)
    seen = 0
    for pos in range(0, 12_000, 250):
        frame = AlignedFrame(rec.t0_ns + pos * NS, RATE, pos,
                             {c: v[pos:pos + 250] for c, v in rec.channels.items()})
        asm.update(frame)
        live = asm.live_integrals()
        if live:
            seen += 1
            start = 8_000 - 500  # force onset at 8 s, lead 0.5 s
            y = rec.channels["w:s1"][start:pos + 250]
            assert live["w:s1"] == pytest.approx(np.trapezoid(y, dx=1e-3), rel=1e-12)
    assert asm.active and seen > 5


def test_memory_bounded_on_long_noise():
    rec = synth_record(5, 600.0, (), n_response=2)
    asm = PassageAssembler(DetectParams(f1_hz=3.0))
    for pos in range(0, 600_000, 100):
        asm.update(AlignedFrame(rec.t0_ns + pos * NS, RATE, pos,
                                {c: v[pos:pos + 100] for c, v in rec.channels.items()}))
    c = SampleCounts.of(asm.params, RATE)
    assert asm.pop_completed() == [] and not asm.active
    assert asm.max_buffered <= c.pre + c.lead + c.min_on + 1 + c.late + 100


def test_gap_during_passage_aborts_it_and_detection_restarts():
    rec = record()
    aligner = ChannelAligner(list(rec.channels), RATE)
    asm = PassageAssembler(PARAMS)
    items = []
    for k in range(500):  # 100-sample blocks; w:s0 loses block 95 (9.5 s, first passage)
        for c, v in rec.channels.items():
            if (c, k) != ("w:s0", 95):
                aligner.update(SampleBlock(c, rec.t0_ns + k * 100 * NS, RATE,
                                           v[k * 100:(k + 1) * 100], k))
            for item in aligner.pop():
                items.append(item)
                asm.update(item)
    gaps = [i for i in items if isinstance(i, Gap)]
    assert [(g.channel, g.kind, g.index, g.missing_samples) for g in gaps] == [
        ("w:s0", "time", 9500, 100)]
    assert len(asm.aborted) == 1 and asm.aborted[0].gap == gaps[0]
    assert asm.aborted[0].onset_ns == rec.t0_ns + 8_000_000_000
    got = asm.pop_completed()
    # detection restarted after the gap: the vehicles at 28 s and 29.5 s still make one passage
    assert len(got) == 1 and got[0].gaps == (gaps[0],)
    assert got[0].window.onset_ns == rec.t0_ns + 28_000_000_000
    assert got[0].t0_ns > rec.t0_ns + 9_600_000_000
    assert aligner.dropped == {"w:s0": 0, "w:s1": 100, "F:T1": 100}
