"""Bad input through the whole product.

Simulated devices inject every fault kind during a real run -- a serial laser (``plain_ts``, real
pty), a binary rangefinder (real pty) and a CAN node (python-can virtual bus) -- with the
pipeline in its own process behind Zenoh on loopback. Each fault is counted by its adapter,
logged in the pipeline's MCAP as an event with its raw bytes, and the pipeline never stops: the
passage hit by a gap is reported aborted with the reason, the clean passages are identified.

Then unplug/replug end to end: the laser's pty is closed mid-passage and comes back; the fault
and the gap are in the log, acquisition resumes within 2 s of the device returning, and the
passage spanning the outage is rejected with the reason.
"""

from __future__ import annotations

import time
import uuid
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from reliability_harness import (
    Run,
    logged_blocks,
    logged_events,
    passage_results,
    site_text,
    specs_of,
)

from acquire.can.simulated import SimCanAdapter
from acquire.serial.simulated import SimSerialAdapter
from pipeline.core.block import SampleBlock
from pipeline.core.site.config import parse_site
from pipeline.sim.streams import passage_series

RANGER = """
[[devices]]
id = "ranger"
kind = "sim_serial"
protocol = "binary"
rate_hz = 200.0
block_size = 50
pace = 50.0
[[devices.channels]]
name = "w:aux"
scale = 1e-7
range = [-0.5, 0.5]
"""

# sample index -> fault (200 Hz; the first passage's axles arrive after sample 3600)
LASER_FAULTS = {200: "malformed", 600: "time_ahead", 700: "time_back", 800: "drop"}
LASER_VALUES = {300: np.nan, 400: np.inf, 500: 0.9}  # nonfinite, saturated (over-range), range
RANGER_FAULTS = {220: "checksum", 320: "malformed", 520: "time_ahead"}
RANGER_VALUES = {420: np.inf}
CAN_FAULTS = {250: "unknown_id", 350: "error_frame", 450: "truncated", 550: "drop"}
CAN_VALUES = {650: 0.2}  # outside the channel's range [-0.1, 0.1] m
# a whole block and more of the CAN node lost in the middle of passage 2 (entry at sample 14800)
MISSING_BLOCK = range(18_800, 18_860)


def _site(can_channel: str):
    text = site_text(passages=3, pace=50.0, pre=14.0, laser_protocol="plain_ts", extra=RANGER)
    text = text.replace('name = "w:s3"\nscale = 0.001', 'name = "w:s3"\nscale = 0.001\n'
                        'range = [-0.1, 0.1]').replace("bridgeid-demo", can_channel)
    return text, parse_site(text, "<faults>")


def _with(values: np.ndarray, changes: dict[int, float]) -> np.ndarray:
    out = np.array(values, dtype=np.float64)
    for i, v in changes.items():
        out[i] = v
    return out


def test_every_fault_kind_counted_logged_with_raw_bytes_and_survived(tmp_path: Path) -> None:
    text, site = _site(f"faults-{uuid.uuid4().hex}")
    series = passage_series(site)
    sig = series.signals
    specs = specs_of(site)
    can_faults = {**CAN_FAULTS, **{i: "drop" for i in MISSING_BLOCK}}
    laser = SimSerialAdapter(specs["laser4"], {"w:s4": _with(sig["w:s4"], LASER_VALUES)},
                             faults=LASER_FAULTS)
    ranger = SimSerialAdapter(specs["ranger"], {"w:aux": _with(sig["w:s4"], RANGER_VALUES)},
                              faults=RANGER_FAULTS)
    node = SimCanAdapter(specs["can-node"], {"w:s3": _with(sig["w:s3"], CAN_VALUES),
                                             "axle:detectors": sig["axle:detectors"]},
                         faults=can_faults)
    with Run(site, text, [laser, ranger, node], tmp_path) as run:
        run.start_child()
        acq = run.start_acquisition()
        results = run.wait_results(3, timeout=120.0)
        # every device has sent everything before acquisition stops
        for ad in (laser, ranger):
            assert ad.sensor is not None and ad.sensor.wait_done(30.0)
        assert node.node is not None and node.node.wait_done(30.0)
        assert run.wait_until(lambda: sum(acq.counters.blocks.values()) >= 3 * 2 * 140, 30.0)
        acq.stop()
        acq_counts = dict(acq.counters.blocks)
        run.acq = None
        # the child has logged every block it was sent once it counts them all (or times out)
        blocks_sent = sum(acq_counts.values())
        run.wait_until(lambda: len(logged_blocks(sorted(run.pipe_log.glob("*.mcap"))))
                       >= blocks_sent, 20.0)
        run.child.stop()
    child = run.child
    results = passage_results(child)  # all of them, also any that came after the three awaited
    # a clean stop on SIGTERM (the SUMMARY line is printed after the log is closed)
    assert child.summary is not None and child.proc.returncode in (0, -15), child.lines[-5:]

    # -- counted, by adapter and reason
    assert laser.stats.lines_or_frames_rejected == {"malformed": 1, "nonfinite": 1,
                                                    "saturated": 2}
    assert ranger.stats.lines_or_frames_rejected == {"checksum": 1, "sync": 1, "saturated": 1}
    assert node.stats.lines_or_frames_rejected == {"unknown_id": 1, "error_frame": 1,
                                                   "truncated": 1, "saturated": 1}
    # gaps: every lost sample and every clock glitch starts a new run with a gap event
    assert laser.stats.gaps >= 6 and ranger.stats.gaps >= 4 and node.stats.gaps >= 3

    # -- logged in the pipeline's MCAP, each reject with its raw bytes
    logs = sorted(run.pipe_log.glob("*.mcap"))
    events = logged_events(logs)
    # (the axle tracker's own rejects, source "axles", are not device input)
    rejected = [e for e in events if e.kind == "rejected" and e.source != "axles"]
    by_source = Counter((e.source, e.data["reason"]) for e in rejected)
    expected = Counter()
    for ad in (laser, ranger, node):
        for reason, k in ad.stats.lines_or_frames_rejected.items():
            expected[(ad.id, reason)] = k
    assert by_source == expected
    assert all(e.raw for e in rejected)
    raws = {(e.source, e.data["reason"]): e.raw for e in rejected}
    assert b"#" in raws[("laser4", "malformed")]  # the garbled line itself
    assert raws[("laser4", "nonfinite")].endswith(b"nan")
    assert raws[("ranger", "sync")] == b"\x55\x13\x37"  # the junk instead of a frame
    assert len(raws[("ranger", "checksum")]) == 12
    can_id = int.from_bytes(raws[("can-node", "unknown_id")][:4], "little")
    assert can_id == 0x7FF
    gaps = [e for e in events if e.kind == "gap"]
    assert {e.source for e in gaps} == {"laser4", "ranger", "can-node"}
    lost = [e for e in gaps if e.source == "can-node" and e.data["missing"] == len(MISSING_BLOCK)]
    assert len(lost) == 1, [e.data for e in gaps if e.source == "can-node"]

    # -- the pipeline never stopped: every published block reached its log
    blocks = logged_blocks(logs)
    per_channel = Counter(b.channel for b in blocks)
    assert dict(per_channel) == acq_counts
    for ch, n in acq_counts.items():
        assert sorted(b.seq for b in blocks if b.channel == ch) == list(range(n))
    # the local acquisition log has the same blocks
    local = logged_blocks(sorted(run.acq_log.glob("*.mcap")))
    assert Counter(b.channel for b in local) == per_channel

    # -- the passage hit by the missing block is aborted with the reason; the others identified
    # After the gap the data resume while the vehicle is still on the bridge: the detector takes
    # no reference from them (not quiet) and arms once the bridge is at rest again, so the rest
    # of passage 2 is never a passage of its own and passage 3 is found and identified, however
    # late the vehicle events arrive (they once armed a passage there that never decayed).
    statuses = [r["status"] for r in results]
    assert statuses == ["ok", "aborted", "ok"], [(r["status"], r.get("reason")) for r in results]
    # one number per passage reported, whatever its outcome (it was 1, 2, 2, 3)
    assert [r["passage"] for r in results] == [1, 2, 3]
    aborted = results[1]
    assert "gap" in aborted["reason"] and "w:s3" in aborted["reason"], aborted
    for r in (results[0], results[2]):
        assert abs(r["EI"] / series.recording.EI - 1) < 5e-3, r
    print(f"\nFAULTS injected and survived: {sum(expected.values())} rejects "
          f"{dict(sorted(expected.items()))}; gaps laser {laser.stats.gaps}, ranger "
          f"{ranger.stats.gaps}, can {node.stats.gaps}; results {statuses}")


@pytest.mark.parametrize("protocol", ["plain_ts", "binary"])
def test_time_jumps_are_gaps_never_bridged(protocol: str) -> None:
    """A device clock glitch ahead or back starts a new run with a gap event; no block spans it
    and no block overlaps the one before."""
    from pipeline.core.site.devices import ChannelSpec, DeviceSpec
    from tests.support.adapters import collect

    n = 1000
    vals = np.linspace(0.0, 0.01, n)
    spec = DeviceSpec(id="d", kind="sim_serial", rate_hz=1000.0, protocol=protocol,
                      block_size=100, channels=(ChannelSpec("w:s1", scale=1e-7 if protocol ==
                                                            "binary" else 1e-3),))
    ad = SimSerialAdapter(spec, {"w:s1": vals}, faults={300: "time_ahead", 600: "time_back"})
    with ad:
        got = collect(ad, n)
    gaps = got.kind("gap")
    assert len(gaps) == 4, [g.data for g in gaps]  # into and out of each glitched sample
    assert got.values("w:s1").size == n  # nothing rejected: the samples are valid
    blocks: list[SampleBlock] = got.channel("w:s1")
    period = 1e6  # ns at 1 kHz
    for b in blocks:  # uniform by construction; the glitched samples are blocks of their own
        assert b.n == 1 or b.end_ns - b.start_ns == round(b.n * period)
    singles = [b for b in blocks if b.n == 1]
    assert len(singles) == 2


# ---- unplug and replug, end to end -----------------------------------------------------

def _repoint(link: Path, target: str) -> None:
    tmp = link.with_suffix(".new")
    tmp.unlink(missing_ok=True)
    tmp.symlink_to(target)
    tmp.replace(link)  # atomic, as udev repoints /dev/serial/by-id/


def test_unplug_replug_mid_passage_end_to_end(tmp_path: Path) -> None:
    """The laser's pty is closed during passage 2 (real time) and a new one appears 1 s later
    behind the same by-id style symlink: fault and gap are logged, acquisition resumes within
    2 s of the device's return, passage 2 is rejected with the reason, 1 and 3 identified."""
    from reliability_harness import SHORT_SPAN

    from acquire.serial.adapter import SerialAdapter
    from acquire.serial.simulated import SimulatedSerialSensor

    site = parse_site(SHORT_SPAN, "<short span>")
    series = passage_series(site)
    y = series.signals["w:s1"]
    rate = series.rate_hz
    cut, back = int(10.6 * rate), int(11.6 * rate)  # passage 2: onset at 10.0 s, decay 12.9 s
    link = tmp_path / "ttyLASER"
    spec = replace(specs_of(site)["laser"], kind="serial", port=str(link), pace=None)
    sim1 = SimulatedSerialSensor(y[:cut], rate, "keyence", pace=1.0)
    sim2 = None
    _repoint(link, sim1.port_path)
    laser = SerialAdapter(spec)
    try:
        with Run(site, SHORT_SPAN, [laser], tmp_path) as run:
            run.start_child()
            acq = run.start_acquisition()
            sim1.start()
            assert sim1.wait_done(30.0)
            sim1.close()  # unplug
            assert run.wait_until(lambda: acq.counters.events.get("fault", 0) == 1, 5.0)
            blocks_before = acq.counters.blocks.get("w:s1", 0)
            # the device is away for the samples [cut, back), then comes back on a new pty
            run.wait_until(lambda: False, (back - cut) / rate)  # the outage lasts 1 s
            sim2 = SimulatedSerialSensor(y[back:], rate, "keyence", pace=1.0)
            _repoint(link, sim2.port_path)
            sim2.start()
            t_back = time.monotonic()
            assert run.wait_until(lambda: acq.counters.blocks.get("w:s1", 0) > blocks_before, 5.0)
            resumed_s = time.monotonic() - t_back
            results = run.wait_results(3, timeout=60.0)
            assert sim2.wait_done(30.0)
            acq.stop()
            run.acq = None
            sent = sum(acq.counters.blocks.values())
            run.wait_until(lambda: len(logged_blocks(sorted(run.pipe_log.glob("*.mcap"))))
                           >= sent, 20.0)
            run.child.stop()
    finally:
        sim1.close()
        if sim2 is not None:
            sim2.close()
    results = passage_results(run.child)  # all of them, also any after the three awaited
    assert resumed_s < 2.0, resumed_s
    assert laser.stats.reconnects == 1 and laser.stats.faults >= 1
    events = logged_events(sorted(run.pipe_log.glob("*.mcap")))
    (fault,) = [e for e in events if e.kind == "fault"]
    (gap,) = [e for e in events if e.kind == "gap" and e.data["reason"] == "fault"]
    assert gap.data["start_ns"] == fault.time_ns < gap.data["end_ns"]
    outage_s = (gap.data["end_ns"] - gap.data["start_ns"]) / 1e9
    assert 0.5 < outage_s < 3.0 and gap.data["missing"] > 0
    statuses = [r["status"] for r in results]
    assert statuses == ["ok", "aborted", "ok"], [(r["status"], r.get("reason")) for r in results]
    assert [r["passage"] for r in results] == [1, 2, 3]
    assert "gap" in results[1]["reason"], results[1]
    for r in (results[0], results[2]):
        assert abs(r["EI"] / series.recording.EI - 1) < 1e-2, r
    blocks = logged_blocks(sorted(run.pipe_log.glob("*.mcap")))
    assert sorted(b.seq for b in blocks) == list(range(acq.counters.blocks["w:s1"]))
    print(f"\nUNPLUG: outage {outage_s:.2f} s, {gap.data['missing']} samples missing (marked), "
          f"resumed {resumed_s * 1e3:.0f} ms after the device returned; results {statuses}")
