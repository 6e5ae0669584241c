"""Simulated devices through the registry, the acquisition loop (unplug/replug) and the
axle-detector logic."""

from __future__ import annotations

import os
import queue
import time
import uuid

import numpy as np
import pytest

from acquire.arrival_anchor import ArrivalAnchor
from acquire.axle_detector import AxleTracker, Detector
from acquire.node import AcquisitionNode
from acquire.registry import make_adapter
from acquire.serial.adapter import SerialAdapter
from acquire.serial.simulated import SimulatedSerialSensor
from pipeline.core.block import Event, SampleBlock
from pipeline.core.site.devices import ChannelSpec, DeviceSpec, parse_devices
from tests.support.adapters import collect, no_leaks


@pytest.fixture(autouse=True)
def _leak_check():
    with no_leaks():
        yield


def _get(q: queue.Queue, pred, timeout: float):
    """Next item from the sink queue satisfying pred (fails after timeout)."""
    deadline = time.monotonic() + timeout
    seen = []
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError(f"timed out; saw {[getattr(i, 'kind', 'block') for i in seen]}")
        try:
            item = q.get(timeout=left)
        except queue.Empty:
            continue
        seen.append(item)
        if pred(item):
            return item, seen


def test_sim_serial_from_config_through_registry():
    rng = np.random.default_rng(2)
    n = 500
    sig = {"w:s1": rng.uniform(-0.01, 0.01, n), "w:s2": rng.uniform(-0.01, 0.01, n)}
    (spec,) = parse_devices([{
        "id": "sim1", "kind": "sim_serial", "protocol": "keyence", "rate_hz": 1000.0,
        "block_size": 128,
        "channels": [{"name": "w:s1", "scale": 0.001, "head": 0},
                     {"name": "w:s2", "scale": 0.001, "head": 1}]}], "sim.toml")
    ad = make_adapter(spec, sig)
    with ad:
        got = collect(ad, 2 * n)
    for name, expect in sig.items():
        np.testing.assert_allclose(got.values(name), expect, rtol=0, atol=1e-11)
        assert [b.seq for b in got.channel(name)] == [0, 1, 2, 3]
    assert ad.sensor is not None and ad.stats.rejected_total == 0


def test_sim_can_from_config_through_registry():
    n = 300
    sig = {"w:s3": np.linspace(-0.01, 0.01, n), "F:T1a2": np.linspace(40e3, 60e3, n)}
    (spec,) = parse_devices([{
        "id": "simcan", "kind": "sim_can", "rate_hz": 500.0, "block_size": 100,
        "channel": f"t-{uuid.uuid4().hex}",
        "channels": [{"name": "w:s3", "message": "DISP_B", "signal": "Disp3", "scale": 0.001},
                     {"name": "F:T1a2", "message": "LOAD_T1A", "signal": "Axle2",
                      "scale": 1000.0}]}], "sim.toml")
    ad = make_adapter(spec, sig)
    with ad:
        got = collect(ad, 2 * n)
    np.testing.assert_allclose(got.values("w:s3"), sig["w:s3"], atol=0.5e-7 * 1.001)
    np.testing.assert_allclose(got.values("F:T1a2"), sig["F:T1a2"], atol=0.5 * 1.001)
    assert [b.seq for b in got.channel("w:s3")] == [0, 1, 2]


def test_paced_sensor_delivers_everything():
    vals = np.arange(200) * 1e-6
    sim = SimulatedSerialSensor(vals, 1000.0, "plain", pace=20.0)
    spec = DeviceSpec(id="p", kind="serial", rate_hz=1000.0, protocol="plain",
                      channels=(ChannelSpec("w:s1", scale=1e-3),), port=sim.port_path)
    try:
        ad = SerialAdapter(spec)
        ad.open()
        sim.start()
        got = collect(ad, 200)
    finally:
        sim.close()
    np.testing.assert_allclose(got.values("w:s1"), vals, atol=0.5e-7)


def _read_all(ad: SerialAdapter, n: int, timeout: float = 10.0) -> tuple[list, list[int]]:
    """Poll ``ad`` until it has emitted ``n`` samples: its items and the host lags seen."""
    deadline = time.monotonic() + timeout
    items, lags = [], []
    while ad.stats.samples_ok < n and time.monotonic() < deadline:
        before = ad.stats.samples_ok
        items += ad.poll(0.05)
        if ad.stats.samples_ok > before:
            lags.append(ad.stats.host_lag_ns)
    return items, lags


def _real_time_sensor(values: np.ndarray, rate: float, protocol: str = "plain",
                      **options) -> tuple[SimulatedSerialSensor, DeviceSpec]:
    """A one-channel simulated sensor sending in real time, and the spec that reads it."""
    sim = SimulatedSerialSensor(values, rate, protocol, pace=1.0, **options)
    spec = DeviceSpec(id="p", kind="serial", rate_hz=rate, protocol=protocol,
                      channels=(ChannelSpec("w:s1", scale=1e-3),), port=sim.port_path)
    return sim, spec


def _clock_maps(items: list) -> list[Event]:
    return [e for e in items if isinstance(e, Event) and e.kind == "clock_map"]


def test_arrival_anchor_takes_the_least_bound_of_its_span():
    """Reads of a device paced 20× (h = 1/20 host s per device s) with seeded latencies ≥ 0:
    the anchor is the least ``a − d·h`` over the first 0.25 host s, later reads change nothing;
    a device sending as fast as the host takes it (h = 0) is anchored on its first read."""
    rng = np.random.default_rng(3)
    T, h = 1_000_000_000, 1 / 20
    d = np.arange(0, 20_000_000_000, 5_000_000)  # device ns of each read's last sample
    late = T + np.round(d * h).astype(np.int64) + rng.integers(20_000, 2_000_000, d.size)
    arrivals = np.maximum.accumulate(late)  # reads come in order
    anchor = ArrivalAnchor(h)
    for di, ai in zip(d, arrivals):
        anchor.offer(int(di), int(ai))
    in_span = arrivals - arrivals[0] < 0.25e9
    assert anchor.fixed and anchor.reads == int(in_span.sum()) + 1
    assert anchor.host_ns == int(np.min((arrivals - np.round(d * h))[in_span]))
    assert 0 < anchor.host_ns - T < 300_000 < arrivals[0] - T
    fast = ArrivalAnchor(0.0)
    fast.offer(5_000_000, 7)
    assert fast.fixed and fast.host_ns == 7


def test_late_first_read_does_not_delay_the_time_base():
    """A host that reads a real-time sensor late gets many samples in its first read; they were
    sent over the time it was away. Each read's last sample bounds the time base, so no sample
    is stamped later than it arrived (anchored on the first sample, every stamp of the run was
    late by the whole wait: 60 samples = 120 ms here)."""
    rate, n_late = 500.0, 60
    sim, spec = _real_time_sensor(np.zeros(400), rate)
    try:
        ad = SerialAdapter(spec)
        ad.open()
        sim.start()
        deadline = time.monotonic() + 10.0
        line = len(b"0.000000000\r\n")  # at least this many bytes per sample
        while sim.bytes_written < n_late * line and time.monotonic() < deadline:
            time.sleep(0.002)  # the host is busy elsewhere: the scenario, not synchronisation
        items, lags = _read_all(ad, 400)
        ad.close()
    finally:
        sim.close()
    maps = _clock_maps(items + ad.drain())
    assert ad.stats.samples_ok == 400 and len(lags) > 5
    assert len(maps) == 1
    T = maps[0].data["host_ns"]
    # The device took sample 0 at started_ns; the time base is within half a period of it,
    # and the read it rests on came at least as late as its last sample's stamp.
    assert abs(T - sim.started_ns) < 0.5e9 / rate, (T - sim.started_ns) / 1e6
    anchor = maps[0].data["anchor"]
    assert anchor["arrival_ns"] - T >= anchor["device_ns"] and anchor["reads"] > 1
    # Later reads: each last sample stamped no later than its arrival, less the anchor's own
    # latency (a few periods at most on a busy machine).
    assert min(lags) > -3e9 / rate, [lag / 1e6 for lag in lags]


@pytest.mark.parametrize("protocol", ["plain", "plain_ts"])
def test_a_late_first_burst_does_not_delay_the_time_base(protocol):
    """A USB-serial bridge that holds the device's first 50 samples 30 ms (its latency timer
    at start-up): the first read's last sample came 30 ms after it was taken, and a time base
    anchored on that read alone was 30 ms late for the whole run (15 samples at 500 Hz), a lag
    against every other device. The time base is the least bound over the reads of its first
    quarter second, which the samples on schedule after the burst pin to the device's start.
    With a device clock (``plain_ts``) the same holds for the clock's offset."""
    rate, n = 500.0, 400
    delay = np.zeros(n)
    delay[:50] = 0.030
    values = np.linspace(-1e-3, 1e-3, n)
    sim, spec = _real_time_sensor(values, rate, protocol, latency_s=delay, decimals=6)
    try:
        ad = SerialAdapter(spec)
        ad.open()
        sim.start()
        items, _ = _read_all(ad, n)
        ad.close()
    finally:
        sim.close()
    items += ad.drain()
    maps = _clock_maps(items)
    assert ad.stats.samples_ok == n and len(maps) == 1, ad.stats
    T = maps[0].data["host_ns"]
    assert abs(T - sim.started_ns) < 0.5e9 / rate, (T - sim.started_ns) / 1e6
    blocks = [b for b in items if isinstance(b, SampleBlock)]
    assert blocks[0].start_ns == T and not [e for e in items if getattr(e, "kind", "") == "gap"]
    np.testing.assert_allclose(np.concatenate([b.values for b in blocks]), values, atol=1e-9)


def test_a_run_shorter_than_the_anchor_span_loses_nothing():
    """A device closed before the anchor's quarter second has passed: its held samples go out
    on the reads so far, stamped, and counted."""
    rate, n = 1000.0, 50
    sim, spec = _real_time_sensor(np.zeros(n), rate)
    try:
        ad = SerialAdapter(spec)
        ad.open()
        sim.start()
        assert sim.wait_done(5.0)
        items = ad.poll(0.05)  # the reads; the anchor's span has not passed
        held = ad.stats.samples_ok
        ad.close()
    finally:
        sim.close()
    items += ad.drain()
    assert held < n and ad.stats.samples_ok == n
    assert sum(b.values.size for b in items if isinstance(b, SampleBlock)) == n
    assert len(_clock_maps(items)) == 1


def _repoint(link: str, target: str) -> None:
    tmp = f"{link}.new"
    os.symlink(target, tmp)
    os.replace(tmp, link)  # atomic, as udev does


def test_node_unplug_replug_resumes_within_2s(tmp_path):
    link = str(tmp_path / "ttyLASER")
    vals = np.linspace(0.0, 0.01, 20_000)
    sim1 = SimulatedSerialSensor(vals, 1000.0, "plain", pace=1.0)
    _repoint(link, sim1.port_path)
    spec = DeviceSpec(id="laser", kind="serial", rate_hz=1000.0, protocol="plain",
                      block_size=50, channels=(ChannelSpec("w:s1", scale=1e-3),), port=link)
    ad = SerialAdapter(spec)
    q: queue.Queue = queue.Queue()
    node = AcquisitionNode([ad], q.put)
    sim2 = None
    try:
        with node:
            sim1.start()
            first, _ = _get(q, lambda i: isinstance(i, SampleBlock), 5.0)
            assert first.channel == "w:s1" and ad.port_opened == sim1.port_path
            sim1.close()  # unplug
            fault, before = _get(q, lambda i: isinstance(i, Event) and i.kind == "fault", 5.0)
            last_seq = max(b.seq for b in [first, *before] if isinstance(b, SampleBlock))
            # the device comes back under a new pty; the by-id style symlink is repointed
            sim2 = SimulatedSerialSensor(vals, 1000.0, "plain", pace=1.0)
            _repoint(link, sim2.port_path)
            sim2.start()
            t_back = time.monotonic()
            gap, _ = _get(q, lambda i: isinstance(i, Event) and i.kind == "gap", 2.0)
            block, _ = _get(q, lambda i: isinstance(i, SampleBlock), 2.0)
            resumed_after = time.monotonic() - t_back
        assert resumed_after < 2.0
        assert ad.port_opened == sim2.port_path
        assert gap.data["start_ns"] == fault.time_ns < gap.data["end_ns"]
        assert gap.data["reason"] == "fault" and gap.data["missing"] >= 0
        assert block.seq > last_seq  # numbering continues across the reconnect
        assert ad.stats.reconnects == 1 and ad.stats.faults >= 1
        assert node.stats.faults == 1 and not node.running and not ad.is_open
    finally:
        sim1.close()
        if sim2 is not None:
            sim2.close()


def test_node_sink_errors_do_not_stop_acquisition():
    sim = SimulatedSerialSensor(np.zeros(5000), 1000.0, "plain", pace=5.0)
    spec = DeviceSpec(id="z", kind="serial", rate_hz=1000.0, protocol="plain",
                      channels=(ChannelSpec("w:s1"),), port=sim.port_path, block_size=100)
    ad = SerialAdapter(spec)
    q: queue.Queue = queue.Queue()
    blocks = []

    def sink(item):
        if isinstance(item, SampleBlock):
            blocks.append(item)
            if len(blocks) == 1:
                raise RuntimeError("broken sink")
            q.put(item)

    try:
        with AcquisitionNode([ad], sink) as node:
            sim.start()  # paced: lines written before the port opened are flushed, later ones come
            _get(q, lambda b: b.seq >= 3, 5.0)
    finally:
        sim.close()
    assert node.stats.sink_errors == 1 and blocks[0].seq == 0


# ---- axle detectors ------------------------------------------------------------------------

def _hits(t_front: float, v: float, offsets: list[float], dets=((-10.0, "A"), (0.0, "B"))):
    """Axle events of a vehicle whose front axle passes x=-10 m at t_front (s), speed v."""
    ev = []
    for d in offsets:
        for x, name in dets:
            t = t_front + (x + 10.0 + d) / v
            ev.append(Event(kind="axle", time_ns=round(t * 1e9), data={"detector": name}))
    return ev


def _feed(tracker: AxleTracker, events: list[Event]) -> list[Event]:
    out = []
    for e in sorted(events, key=lambda e: e.time_ns):
        out += tracker.update(e)
    return out


def test_axle_tracker_speed_entry_and_axles():
    tr = AxleTracker([Detector("A", -10.0), Detector("B", 0.0)], x_entry=0.0,
                     vehicle_gap_s=1.0)
    ev = _hits(1.0, 20.0, [0.0, 3.5, 8.0]) + _hits(10.0, 12.5, [0.0, 4.0])
    out = _feed(tr, ev) + tr.tick(round(60e9))
    vehicles = [e for e in out if e.kind == "vehicle"]
    assert [v.data["vehicle"] for v in vehicles] == ["V1", "V2"]
    v1, v2 = (v.data for v in vehicles)
    assert v1["n_axles"] == 3 and v2["n_axles"] == 2
    assert v1["speed"] == pytest.approx(20.0, rel=1e-9)
    assert v2["speed"] == pytest.approx(12.5, rel=1e-9)
    assert v1["entry_time_ns"] == pytest.approx(1.5e9, abs=2)  # 10 m at 20 m/s after 1 s
    assert v2["entry_time_ns"] == pytest.approx(10.8e9, abs=2)
    # Each axle's distance behind the first, as the site file declares its offset.
    assert v1["axle_offsets"] == pytest.approx([0.0, 3.5, 8.0], abs=1e-6)
    assert v2["axle_offsets"] == pytest.approx([0.0, 4.0], abs=1e-6)


def test_axle_tracker_entry_detector_offset_and_three_detectors():
    dets = [Detector("1", -20.0), Detector("2", -10.0), Detector("3", 5.0)]
    tr = AxleTracker(dets, x_entry=0.0)
    ev = []
    for d in (0.0, 6.0):
        for det in dets:
            t = 2.0 + (det.x + 20.0 + d) / 15.0
            ev.append(Event(kind="axle", time_ns=round(t * 1e9), data={"detector": int(det.id)}))
    out = _feed(tr, ev) + tr.flush()
    (veh,) = [e.data for e in out if e.kind == "vehicle"]
    assert veh["speed"] == pytest.approx(15.0, rel=1e-9)
    assert veh["entry_time_ns"] == pytest.approx((2.0 + 20.0 / 15.0) * 1e9, abs=2)


def test_axle_tracker_rejects_mismatch_and_unknown_detector():
    tr = AxleTracker([Detector("A", -10.0), Detector("B", 0.0)])
    ev = _hits(1.0, 20.0, [0.0, 4.0])
    ev = [e for e in ev if not (e.data["detector"] == "B" and e.time_ns > 1.6e9)]  # missed hit
    ev.append(Event(kind="axle", time_ns=round(1.2e9), data={"detector": "Z"}))
    out = _feed(tr, ev) + tr.tick(round(30e9))
    reasons = [e.data["reason"] for e in out if e.kind == "rejected"]
    assert reasons == ["unknown_detector", "axle_count_mismatch"]
    assert not [e for e in out if e.kind == "vehicle"]


def test_position_channel_passthrough_and_entry():
    tr = AxleTracker([Detector("A", -10.0), Detector("B", 0.0)])
    rate = 100.0
    t = np.arange(100) / rate
    x = -5.0 + 15.0 * t  # crosses x=0 at t = 1/3 s
    b1 = SampleBlock("x:T1", start_ns=0, rate_hz=rate, values=x[:30], seq=0, units="m")
    b2 = SampleBlock("x:T1", start_ns=b1.end_ns, rate_hz=rate, values=x[30:], seq=1, units="m")
    out = tr.update(b1) + tr.update(b2)
    assert out[0] is b1 and out[1] is b2
    (veh,) = [e for e in out if isinstance(e, Event)]
    assert veh.data["vehicle"] == "T1" and veh.data["n_axles"] is None
    assert veh.data["speed"] == pytest.approx(15.0, rel=1e-9)
    assert veh.data["entry_time_ns"] == pytest.approx(1e9 / 3, abs=2)
