"""The fast paths of the decay detector against the plain-Python twin, and the numerics they
rest on: calm blocks (per-channel extremes), certified reference bounds, lazy references."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.errors import DataError
from pipeline.stream.detect.characteristic import first_run_reaching, onset_bounds, runs
from pipeline.stream.detect.detector import DecayDetector
from pipeline.stream.detect.reference import ChunkStats, reference_stats
from pipeline.stream.detect.types import AxleEvent, DetectParams
from pipeline.stream.ring import RingBuffer
from tests.support.oracles import detect_passages_reference
from tests.support.synth import SynthPassage, synth_record

RATE = 200.0
F1 = 3.0


def busy_record(seed: int):
    """90 s at 200 Hz, 4 displacement channels and a force channel: five passages of mixed
    size (two close together), single-sample spikes above k_on, a slow drift, and a 2 s
    stretch where one sensor holds its last value (a dropout)."""
    rng = np.random.default_rng(seed)
    starts = np.sort(rng.uniform(8.0, 75.0, 4))
    passages = [SynthPassage(float(t), float(rng.uniform(1.0, 3.0)),
                             amp=float(rng.uniform(1e-3, 8e-3)), free=float(rng.uniform(0.1, 0.5)))
                for t in starts]
    passages.append(SynthPassage(float(starts[1] + 4.0), 1.5, amp=2e-3))
    rec = synth_record(seed, 90.0, passages, rate_hz=RATE, f1_hz=F1, n_response=4, force=True)
    ch = {k: v.copy() for k, v in rec.channels.items()}
    n = len(ch["w:s0"])
    for _ in range(12):  # spikes: onset evidence too short for min_on
        ch[f"w:s{rng.integers(4)}"][rng.integers(n)] += 20e-4 * rng.choice([-1, 1])
    ch["w:s2"] += np.linspace(0.0, 3e-4, n)  # drift of three noise σ over the record
    a = int(rng.integers(n // 4, n // 2))
    ch["w:s1"][a:a + int(2 * RATE)] = ch["w:s1"][a]  # dropout: the sensor holds its value
    axles = [AxleEvent(rec.t0_ns + int(starts[2] * 1e9), rec.t0_ns + int((starts[2] + 2.0) * 1e9))]
    return rec.t0_ns, ch, axles


def stream_in_blocks(t0_ns, channels, params, axles, block, stacked):
    det = DecayDetector(RATE, t0_ns, list(channels), params)
    for ev in axles:
        det.add_axle(ev)
    names = list(channels)
    arr = np.stack([channels[c] for c in names])
    out = []
    for p in range(0, arr.shape[1], block):
        if stacked:
            det.update_stacked(arr[:, p:p + block])
        else:
            det.update({c: arr[k, p:p + block] for k, c in enumerate(names)})
        out.extend(det.pop_completed())
    return det, out


@pytest.mark.parametrize("seed", [3, 8])
@pytest.mark.parametrize("block", [1, 7, 100, 1000])
def test_fast_paths_give_the_twins_windows_at_every_block_size(seed, block):
    t0, ch, axles = busy_record(seed)
    # The default parameters take the certified-bounds path (5 s windows tiled by 1 s chunks);
    # refreshes every 0.07 s leave windows no chunking tiles: the exact path every time.
    for params in (DetectParams(f1_hz=F1, force_threshold=5e4),
                   DetectParams(f1_hz=F1, ref_every_s=0.07, k_on=4.0)):
        want = detect_passages_reference(t0, RATE, ch, params, axles=axles)
        assert len(want) >= 3
        _, got = stream_in_blocks(t0, ch, params, axles, block, stacked=block != 7)
        assert got == want, (seed, block, params)


@pytest.mark.parametrize("block", [13, 100])
def test_blocks_kept_aside_in_a_passage_end_it_at_the_same_block(block):
    """In a passage, blocks in which the quiet hold cannot be complete are kept aside and
    evaluated in one batch later: the twin's windows, each reported at the block holding its
    last sample; reading the envelope or an axle event in between evaluates them first."""
    t0, ch, axles = busy_record(4)
    params = DetectParams(f1_hz=F1, force_threshold=5e4)
    want = detect_passages_reference(t0, RATE, ch, params, axles=axles)
    names = list(ch)
    arr = np.stack([ch[c] for c in names])
    for read_envelope in (False, True):
        det = DecayDetector(RATE, t0, names, params)
        for ev in axles:
            det.add_axle(ev)
        got, kept = [], 0
        for p in range(0, arr.shape[1], block):
            stop = min(p + block, arr.shape[1])
            det.update_stacked(arr[:, p:stop])
            kept = max(kept, det._pending.n)
            assert det.samples == stop
            held = det._pending.n
            det.update_stacked(arr[:, stop:stop])  # an empty block changes nothing
            assert det._pending.n == held and det.samples == stop
            if read_envelope and p % (3 * block) == 0:
                assert det.envelope >= 0.0 and det._pending.n == 0
            for w in det.pop_completed():
                end = round((w.end_ns - t0) * RATE / 1e9)
                assert p <= end < stop, (w, p, stop)
                got.append(w)
        assert got == want
        assert kept >= (3 if read_envelope else 5) * block  # the batches were taken


def test_a_non_finite_sample_in_a_passage_is_refused_and_a_huge_finite_one_is_not():
    """In a passage a block is checked by one sum: a NaN or an infinity is refused, naming its
    channel, before anything is kept aside; finite samples whose sum overflows are accepted."""
    t0, ch, _ = busy_record(4)
    params = DetectParams(f1_hz=F1, force_threshold=5e4)
    names = list(ch)
    arr = np.stack([ch[c] for c in names])
    det = DecayDetector(RATE, t0, names, params)
    p = 0
    while det.active is None:
        det.update_stacked(arr[:, p:p + 50])
        p += 50
    held = det.samples
    bad = arr[:, p:p + 50].copy()
    bad[2, 7] = np.nan
    with pytest.raises(DataError, match=names[2]):
        det.update_stacked(bad)
    bad[2, 7] = -np.inf
    with pytest.raises(DataError, match=names[2]):
        det.update_stacked(bad)
    assert det.samples == held
    huge = arr[:, p:p + 50].copy()
    huge[1, :] = 1e308  # finite: the row's sum overflows, the elementwise test passes it
    det.update_stacked(huge)
    assert det.samples == held + 50 and det.active is not None


def test_stream_after_a_gap_restarts_like_the_twin_on_each_part():
    """A gap ends one detector and starts another on the data after it (as the passage
    assembler does); each part gives the twin's windows on that part."""
    t0, ch, _ = busy_record(5)
    cut = int(40 * RATE)
    params = DetectParams(f1_hz=F1, force_threshold=5e4)
    for part, start in ((slice(0, cut), 0), (slice(cut + int(3 * RATE), None), cut + 3 * RATE)):
        sub = {k: v[part] for k, v in ch.items()}
        t_part = t0 + int(start * 1e9 / RATE)
        want = detect_passages_reference(t_part, RATE, sub, params)
        _, got = stream_in_blocks(t_part, sub, params, (), 100, stacked=True)
        assert got == want and want


def test_reference_stats_are_numpys_mean_and_std_to_the_bit():
    rng = np.random.default_rng(0)
    for _ in range(50):
        w = rng.standard_normal((4, 1000)) * rng.uniform(1e-7, 1e3) + rng.uniform(-1e6, 1e6, (4, 1))
        mu, sig = reference_stats(w.copy(), 0.0, overwrite=True)
        assert np.array_equal(mu, w.mean(axis=1)) and np.array_equal(sig, w.std(axis=1, ddof=1))


def exact_d2(y, mu, sig):
    d = (y - mu) / sig
    return d * d


def test_certified_bounds_lie_inside_the_exact_references_calm_bounds():
    """Over offsets up to 10⁶ σ (both summaries of a chunk), scales 10⁻⁹…10³, drift and steps: every sample between the
    certified bounds has d² ≤ k_on² under the exact reference, and for stationary noise the
    certified interval is nearly as wide as the exact one."""
    rng = np.random.default_rng(1)
    k_on, g, k = 5.0, 200, 5
    for trial in range(200):
        scale = 10.0 ** rng.uniform(-9, 3)
        # offsets up to 10³ σ take the raw sums, larger ones the centred ones
        offset = rng.uniform(-1e6, 1e6, (3, 1)) * scale * rng.choice([0.0, 1e-3, 1.0])
        x = rng.standard_normal((3, g * (k + 2))) * scale + offset
        if trial % 3 == 1:
            x += np.linspace(0, 5 * scale, x.shape[1])  # drift
        if trial % 3 == 2:
            x[:, x.shape[1] // 2:] += 4 * scale  # a step inside the window
        ring = RingBuffer(3, x.shape[1])
        ring.push(x)
        stop = x.shape[1]
        lo, hi = ChunkStats(3, g, k).bounds(ring, stop, k_on, 0.0)
        mu, sig = reference_stats(x[:, stop - g * k:].copy(), 0.0)
        for c in range(3):
            if not lo[c] <= hi[c]:
                continue  # never calm: always safe
            assert exact_d2(hi[c], mu[c], sig[c]) <= k_on * k_on
            assert exact_d2(lo[c], mu[c], sig[c]) <= k_on * k_on
        if trial % 3 == 0:
            elo, ehi = onset_bounds(mu, sig, k_on)
            assert np.all(hi - lo >= 0.98 * (ehi - elo))


def test_run_helpers_match_a_plain_loop():
    rng = np.random.default_rng(2)
    for flags in (np.zeros(9, bool), np.ones(9, bool), rng.random(300) < 0.9):
        for carry, need in ((0, 5), (3, 5), (2, 400)):
            r, first, want = carry, -1, []
            for j, f in enumerate(flags):
                r = r + 1 if f else 0
                want.append(r)
                if first < 0 and r >= need:
                    first = j
            assert runs(flags, carry).tolist() == want
            assert first_run_reaching(flags, carry, need) == (first, want[-1])


def test_ring_copy_range_across_the_wrap():
    ring = RingBuffer(2, 10)
    data = np.arange(2 * 37, dtype=float).reshape(2, 37)
    for p in range(0, 37, 3):
        ring.push(data[:, p:p + 3])
    assert np.array_equal(ring.copy_range(27, 37), data[:, 27:37])
    assert np.array_equal(ring.copy_range(30, 33), data[:, 30:33])
    with pytest.raises(ValueError):
        ring.copy_range(26, 30)
