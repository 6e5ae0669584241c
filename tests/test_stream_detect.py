"""Passage detection: fast vs plain-Python twin, one trigger per passage, none on noise, chunking."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.core.errors import ConfigError, DataError
from pipeline.stream.detect.detector import DecayDetector, _runs, detect_passages
from pipeline.stream.detect.types import AxleEvent, DetectParams
from tests.support.oracles import detect_passages_reference
from tests.support.synth import SynthPassage, synth_record

F1, ZETA, SIGMA = 3.0, 0.02, 1e-4
PARAMS = DetectParams(f1_hz=F1, n_periods=5.0, k_on=5.0, k_off=2.0)


def stream(rec, params, sizes_seed, axles=(), max_block=400):
    """Feed a record through DecayDetector in seeded random block sizes (0 and 1 included)."""
    rng = np.random.default_rng(sizes_seed)
    det = DecayDetector(rec.rate_hz, rec.t0_ns, list(rec.channels), params)
    for ev in axles:
        det.add_axle(ev)
    n = len(next(iter(rec.channels.values())))
    pos, out, fired_while = 0, [], []
    while pos < n:
        k = int(rng.choice([0, 1, int(rng.integers(2, max_block))]))
        k = min(k, n - pos)
        det.update({c: v[pos:pos + k] for c, v in rec.channels.items()})
        got = det.pop_completed()
        out.extend(got)
        fired_while.append(len(got))
        pos += k
    return det, out, fired_while


def three_passages(seed=1, force=False):
    passages = (SynthPassage(10.0, 3.0), SynthPassage(30.0, 2.0, amp=3e-3),
                SynthPassage(52.0, 1.5, amp=8e-3, free=0.5))
    return synth_record(seed, 75.0, passages, f1_hz=F1, zeta=ZETA, sigma=SIGMA, force=force)


def test_runs_helper_matches_python():
    rng = np.random.default_rng(0)
    for carry in (0, 3):
        flags = rng.random(200) < 0.7
        r, want = carry, []
        for f in flags:
            r = r + 1 if f else 0
            want.append(r)
        assert _runs(flags, carry).tolist() == want


def test_fast_detector_equals_plain_python_twin():
    rec = three_passages(force=True)
    for params in (PARAMS, DetectParams(f1_hz=F1, force_threshold=5e4, lead_s=0.2)):
        axles = [AxleEvent(rec.t0_ns + 30_000_000_000, rec.t0_ns + 32_500_000_000)]
        fast = detect_passages(rec.t0_ns, rec.rate_hz, rec.channels, params, axles=axles)
        slow = detect_passages_reference(rec.t0_ns, rec.rate_hz, rec.channels, params, axles=axles)
        assert len(fast) == 3
        assert fast == slow


def test_fires_once_per_passage_within_bounded_delay():
    rec = three_passages()
    det, windows, fired = stream(rec, PARAMS, sizes_seed=5)
    assert len(windows) == 3 and det.fired == 3 and max(fired) == 1
    hold = PARAMS.hold_s
    for w, p in zip(windows, rec.passages):
        onset = (w.onset_ns - rec.t0_ns) * 1e-9
        end = (w.end_ns - rec.t0_ns) * 1e-9
        decay = (w.decay_ns - rec.t0_ns) * 1e-9
        assert not w.timed_out
        assert p.t_in <= onset < p.t_in + 0.5  # fires at the start...
        assert end > p.t_out + hold  # ...never during the passage
        assert w.start_ns <= w.onset_ns < w.decay_ns < w.end_ns
        assert (w.end_ns - w.decay_ns) * 1e-9 == pytest.approx(hold, abs=1.5e-3)
        # RMS envelope sqrt(A²/2 + σ²) < k_off σ  <=>  A < sqrt(2(k_off² − 1)) σ
        true_decay = p.decay_time(math.sqrt(2 * (PARAMS.k_off**2 - 1)) * SIGMA, F1, ZETA)
        assert true_decay - 0.5 < decay < true_decay + 2.0  # bounded delay after true decay


def test_no_trigger_in_ten_minutes_of_noise_at_1khz():
    rec = synth_record(99, 600.0, (), sigma=SIGMA, n_response=2)
    det = DecayDetector(rec.rate_hz, rec.t0_ns, list(rec.channels), PARAMS)
    n = 600_000
    for pos in range(0, n, 100_000):  # large blocks keep this cheap (vectorised)
        det.update({c: v[pos:pos + 100_000] for c, v in rec.channels.items()})
    assert det.armed and det.samples == n
    assert det.pop_completed() == [] and det.active is None and det.fired == 0
    assert det.envelope < PARAMS.k_off


@pytest.mark.parametrize("seed", [2, 3])
def test_random_chunking_gives_batch_windows(seed):
    rec = three_passages(seed=seed, force=True)
    params = DetectParams(f1_hz=F1, force_threshold=5e4)
    axles = [AxleEvent(rec.t0_ns + 52_000_000_000, rec.t0_ns + 56_000_000_000)]
    batch = detect_passages(rec.t0_ns, rec.rate_hz, rec.channels, params, axles=axles)
    _, windows, _ = stream(rec, params, sizes_seed=seed + 10, axles=axles)
    assert len(batch) == 3 and windows == batch


def test_time_out_when_response_never_decays():
    rec = synth_record(4, 80.0, (SynthPassage(10.0, 3.0),), sigma=SIGMA)
    for c in rec.channels.values():  # a permanent offset after the crossing
        c[13_000:] += 2e-3
    params = DetectParams(f1_hz=F1, max_duration_s=20.0)
    windows = detect_passages(rec.t0_ns, rec.rate_hz, rec.channels, params)
    assert windows[0].timed_out
    assert windows[0].end_ns - windows[0].onset_ns == 20_000_000_000
    assert windows[0].decay_ns == windows[0].end_ns
    assert windows == detect_passages_reference(rec.t0_ns, rec.rate_hz, rec.channels, params)


def test_axle_event_onset_and_earliest_end():
    rec = three_passages()
    t_in = rec.t0_ns + 10_000_000_000
    late_end = rec.t0_ns + 25_000_000_000  # long after the natural decay
    plain = detect_passages(rec.t0_ns, rec.rate_hz, rec.channels, PARAMS)[0]
    held = detect_passages(rec.t0_ns, rec.rate_hz, rec.channels, PARAMS,
                           axles=[AxleEvent(t_in, late_end)])[0]
    assert held.onset_ns == t_in and plain.onset_ns > t_in
    assert plain.decay_ns < late_end <= held.decay_ns
    assert held.end_ns - held.decay_ns == plain.end_ns - plain.decay_ns


def test_force_channel_starts_the_passage():
    rec = three_passages(force=True)
    w = detect_passages(rec.t0_ns, rec.rate_hz, rec.channels,
                        DetectParams(f1_hz=F1, force_threshold=5e4))[0]
    assert w.onset_ns == rec.t0_ns + 10_000_000_000  # first sample with the load on


def test_params_and_input_errors_name_the_key_or_channel():
    with pytest.raises(ConfigError, match="k_off"):
        DetectParams(f1_hz=3.0, k_off=-1.0)
    with pytest.raises(ConfigError, match="max_duration_s"):
        DetectParams(f1_hz=0.1, max_duration_s=10.0)
    det = DecayDetector(1000.0, 0, ["w:a", "w:b"], PARAMS)
    with pytest.raises(DataError, match="w:b"):
        det.update({"w:a": np.zeros(5), "w:b": np.array([0, 0, np.nan, 0, 0.0])})
    with pytest.raises(DataError, match="w:b"):
        det.update({"w:a": np.zeros(5)})
    with pytest.raises(ConfigError, match="no response channel"):
        DecayDetector(1000.0, 0, ["F:x"], PARAMS)


def stream_with_late_events(rec, params, events, lag_s, sizes_seed=5):
    """Feed a record in seeded random blocks; each event is added only once the detector has
    processed ``lag_s`` of data past its time (events and blocks travel separately)."""
    rng = np.random.default_rng(sizes_seed)
    det = DecayDetector(rec.rate_hz, rec.t0_ns, list(rec.channels), params)
    pending = sorted(events, key=lambda e: e.time_ns)
    n = len(next(iter(rec.channels.values())))
    pos, out = 0, []
    while pos < n:
        k = min(int(rng.integers(1, 300)), n - pos)
        det.update({c: v[pos:pos + k] for c, v in rec.channels.items()})
        pos += k
        now = rec.t0_ns + pos * 1_000_000
        while pending and pending[0].time_ns + lag_s * 1e9 <= now:
            det.add_axle(pending.pop(0))
        out.extend(det.pop_completed())
    return det, out


@pytest.mark.parametrize("lag_s", [0.3, 2.0, 4.5])  # + < 0.3 s of block: within late_s
def test_late_axle_events_give_the_windows_of_events_in_time(lag_s):
    """An axle hit that reaches the detector after the samples at its time (up to late_s) starts
    the passage at its own sample, and a vehicle event moves the earliest end, as in time."""
    rec = three_passages(seed=4)
    t0 = rec.t0_ns
    events = [AxleEvent(t0 + 9_500_000_000, t0 + 20_000_000_000),   # before passage 1's onset
              AxleEvent(t0 + 29_800_000_000, t0 + 33_000_000_000),  # passage 2
              AxleEvent(t0 + 31_000_000_000, t0 + 34_000_000_000)]  # its vehicle event
    batch = detect_passages(t0, rec.rate_hz, rec.channels, PARAMS, axles=events)
    assert [w.onset_ns for w in batch[:2]] == [events[0].time_ns, events[1].time_ns]
    det, windows = stream_with_late_events(rec, PARAMS, events, lag_s)
    assert windows == batch
    assert det.late_events == 3 and det.ignored_events == 0


def test_an_axle_event_too_late_or_inside_an_ended_passage_starts_nothing():
    rec = three_passages(seed=4)
    t0 = rec.t0_ns
    plain = detect_passages(t0, rec.rate_hz, rec.channels, PARAMS)
    # 6 s late (late_s = 5) in the quiet between passages 2 and 3: acting at the sample it
    # arrived would start a passage 6 s after the vehicle it announced
    det, windows = stream_with_late_events(
        rec, PARAMS, [AxleEvent(t0 + 40_000_000_000, t0 + 40_500_000_000)], lag_s=6.0)
    assert windows == plain
    assert det.late_events == 1 and det.ignored_events == 1
    # a vehicle event of passage 1 that arrives after the passage ended
    ended = plain[0].end_ns
    det, windows = stream_with_late_events(
        rec, PARAMS, [AxleEvent(ended - 500_000_000, ended)], lag_s=1.0)
    assert windows == plain and det.ignored_events == 1


def test_first_reference_after_a_gap_waits_for_the_structure_at_rest():
    """Data that resume while a vehicle is on the structure are no quiet reference: given the
    noise before the gap, the detector arms only once the response has died away, so the rest
    of that passage is never a passage of its own, and the next one is found as in the whole
    record. Without the hint it arms on the moving structure and never decays back to it."""
    slow = SynthPassage(10.0, 20.0, amp=2e-2)  # a slow crossing: 10 s to 30 s
    rec = synth_record(6, 90.0, (slow, SynthPassage(60.0, 2.0, amp=3e-3)), f1_hz=F1,
                       zeta=ZETA, sigma=SIGMA)
    params = DetectParams(f1_hz=F1, pre_s=2.0)
    resume = 19_000  # samples: the data resume near the peak of the slow crossing
    tail = {c: v[resume:] for c, v in rec.channels.items()}
    t_resume = rec.t0_ns + resume * 1_000_000
    whole = detect_passages(rec.t0_ns, rec.rate_hz, rec.channels, params)
    assert len(whole) == 2
    # the slow vehicle's event (its timing from the axle detectors) comes in after the resumption
    vehicle = AxleEvent(t_resume + 2_500_000_000, rec.t0_ns + 30_000_000_000)
    hinted = DecayDetector(rec.rate_hz, t_resume, list(tail), params,
                           noise_hint=np.full(2, SIGMA)).add_axle(vehicle).update(tail)
    assert hinted.pop_completed() == whole[1:]
    assert hinted.refused_references >= 10 and hinted.armed and hinted.ignored_events == 1
    blind = DecayDetector(rec.rate_hz, t_resume, list(tail), params).add_axle(vehicle)
    assert blind.update(tail).pop_completed() == [] and blind.active is not None
