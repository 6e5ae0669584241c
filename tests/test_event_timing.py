"""The pipeline's results do not depend on when the events reach it.

Axle hits and vehicle events travel apart from the sample blocks (other keys, another thread on
the acquisition side, and a vehicle event is complete only once the tracker has seen no hit for
``vehicle_gap_s``), so they reach the pipeline at a varying lag behind the data: a few blocks on
a loaded machine. Here the demo's three passages, with a block of the CAN node's channel lost in
the middle of passage 2 (as in the fault-injection test), go in-process through the pipeline
with the events delivered in time and at lags up to 4 s of data: the same passages, statuses and
EI (to the last bit) every time, and nothing left open at the end.
"""

from __future__ import annotations

import numpy as np
import pytest
from reliability_harness import site_text

from acquire.axle_detector import AxleTracker, Detector
from pipeline.core.block import Event, SampleBlock
from pipeline.core.site.config import parse_site
from pipeline.sim.streams import passage_series
from pipeline.stream.identifier import PassagePipeline

BLOCK = 50
LOST = range(18_800, 18_860)  # samples of w:s3 lost (inside passage 2)


@pytest.fixture(scope="module")
def stream():
    """(site, blocks in data order, events with the data time they become known)."""
    site = parse_site(site_text(passages=3, pace=50.0, pre=14.0), "<event timing>")
    series = passage_series(site)
    rate, sig = series.rate_hz, series.signals
    t0 = 1_800_000_000_000_000_000
    step = round(1e9 / rate)
    n = len(sig["w:s3"])
    blocks = []
    for k, a in enumerate(range(0, n - BLOCK + 1, BLOCK)):
        for ch in ("w:s3", "w:s4"):
            if ch == "w:s3" and a in LOST:
                continue  # the lost block (its seq is skipped too)
            blocks.append(SampleBlock(ch, t0 + a * step, rate, sig[ch][a:a + BLOCK].copy(), k))
    tracker = AxleTracker([Detector(d.id, d.x) for d in site.axle_detectors])
    events = []  # (data time at which the event exists, event)
    hits = sig["axle:detectors"]
    for i in np.flatnonzero(hits >= 0):
        hit = Event("axle", t0 + int(i) * step, "can-node",
                    data={"detector": str(int(hits[i]))})
        for ev in tracker.update(hit):
            events.append((hit.time_ns, ev))
        events.append((hit.time_ns, hit))
    for b in blocks:  # vehicle events complete as the data clock passes vehicle_gap_s
        for ev in tracker.tick(b.end_ns):
            events.append((b.end_ns, ev))
    events.sort(key=lambda e: e[0])
    return site, blocks, events


def run(site, blocks, events, lag_ns: int):
    """Feed the blocks in order; each event once the data are ``lag_ns`` past its time."""
    pipe = PassagePipeline(site, diagnose=False)
    pending = list(events)
    for b in blocks:
        while pending and pending[0][0] + lag_ns <= b.start_ns:
            pipe.feed_event(pending.pop(0)[1])
        pipe.feed_block(b)
    for _, ev in pending:
        pipe.feed_event(ev)
    return pipe


def test_results_do_not_depend_on_when_the_events_arrive(stream):
    site, blocks, events = stream
    outcomes = {}
    for lag_s in (0.0, 0.25, 1.0, 2.5, 4.0):
        pipe = run(site, blocks, events, round(lag_s * 1e9))
        outcomes[lag_s] = [(r["passage"], r["status"], r.get("EI"), r.get("window_ns"))
                           for r in pipe.results]
        assert not pipe.active, lag_s  # no passage left open (one once never decayed)
        if lag_s >= 1.0:  # late, and still acting at their own samples
            assert pipe.axle_event_timing["late"] > 0, lag_s
    in_time = outcomes[0.0]
    assert [o[1] for o in in_time] == ["ok", "aborted", "ok"], in_time
    for lag_s, got in outcomes.items():
        assert got == in_time, lag_s
