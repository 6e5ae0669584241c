"""The streaming pipeline reports where the axle detectors contradict the site file.

passage_site identifies each passage with the speed the detectors measured; the declared speed
and axle spacing are compared with the measured ones and a discrepancy beyond 3σ and 0.5 % is a
finding in the passage's result (the form of pipeline/identification/findings.py;
pipeline/stream/declared.py). The demo's bridge and detectors, two passages, in-process (no
Zenoh): the same simulated stream goes to a pipeline whose site file declares the truth, to one
that declares the speed 10 % low and to one that declares the axles 10 % closer.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from pipeline.core.block import Event
from pipeline.sim.streams import passage_series
from pipeline.stream.identifier import PassagePipeline
from tests.support.streamed_demo import T0_NS, demo_site, stream


@pytest.fixture(scope="module")
def demo():
    site = demo_site(passages=2)
    return site, passage_series(site)


def _run(site, series):
    """The passages streamed in-process (tests/support/streamed_demo.py); no event rejected."""
    pipe = stream(site, series)
    assert pipe.counters.rejected_events == 0, pipe.last_error
    return [r for r in pipe.results if r.get("stage") == "identify"]


def test_declared_speed_10_percent_low_is_a_finding(demo):
    site, series = demo
    true_speed = site.vehicles[0].speed
    as_declared = _run(site, series)
    wrong = replace(site, vehicles=(replace(site.vehicles[0], speed=0.9 * true_speed),))
    off = _run(wrong, series)
    assert [r["status"] for r in as_declared] == ["ok", "ok"]
    assert [r["status"] for r in off] == ["ok", "ok"]
    for r in as_declared:
        assert r["findings"] == []
    for r_ok, r_off in zip(as_declared, off):
        speed = [f for f in r_off["findings"] if f["kind"] == "speed"]
        assert len(speed) == 1, r_off["findings"]
        f = speed[0]
        assert f["subject"] == "T1" and f["unit"] == "m/s"
        assert f["declared"] == pytest.approx(0.9 * true_speed)
        assert abs(f["measured"] - true_speed) < 3 * f["std"] + 1e-6
        assert 0 < f["std"] < 0.001 * true_speed
        assert "axle detectors" in f["text"]
        # The identification used the measured speed either way: the same EI within a tenth of
        # σ (the declared speed still sets when the detector expects the vehicle to have left,
        # which can move the window's end).
        assert abs(r_off["EI"] - r_ok["EI"]) < 0.1 * r_ok["EI_std"]


def test_declared_axle_spacing_10_percent_short_is_a_finding(demo):
    site, series = demo
    v = site.vehicles[0]
    true_offset = v.axles[1].offset
    short = replace(v, axles=(v.axles[0], replace(v.axles[1], offset=0.9 * true_offset)))
    off = _run(replace(site, vehicles=(short,)), series)
    assert [r["status"] for r in off] == ["ok", "ok"]
    for r in off:
        assert [f["kind"] for f in r["findings"]] == ["axle_offset"], r["findings"]
        f = r["findings"][0]
        assert f["subject"] == "T1a2" and f["unit"] == "m"
        assert f["declared"] == pytest.approx(0.9 * true_offset)
        assert abs(f["measured"] - true_offset) < 3 * f["std"]
        assert 0 < f["std"] < 0.02


@pytest.mark.parametrize("offsets", [[0.0], [0.0, float("nan")], [0.0, -4.5], "4.5",
                                     [0.0, True], [0.0, 1e3]])
def test_malformed_axle_offsets_are_rejected(demo, offsets):
    """A vehicle event whose axle_offsets are not n_axles numbers of m in [0, 100] is rejected
    with the reason, before it can reach the detector."""
    site, _ = demo
    pipe = PassagePipeline(site, diagnose=False)
    pipe.feed_event(Event("vehicle", T0_NS, "axles", data={
        "vehicle": "V1", "speed": 5.5, "entry_time_ns": T0_NS, "n_axles": 2,
        "axle_offsets": offsets}))
    assert pipe.counters.rejected_events == 1
    assert "axle_offsets must be a list of n_axles = 2 numbers of m" in pipe.last_error
