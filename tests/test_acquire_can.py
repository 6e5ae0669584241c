"""CAN adapter: DBC decoding on python-can's virtual bus and across processes over slcan/pty."""

from __future__ import annotations

import itertools
import struct
import subprocess
import sys
import time
import uuid

import can
import numpy as np
import pytest

from acquire.can.adapter import CanAdapter, can_frame_bytes
from acquire.can.simulated import DEMO_CHANNELS, SimulatedCanNode, encode_frames, slcan_line
from pipeline.core.dbc import BRIDGEID_DBC, load_dbc
from pipeline.core.site.devices import ChannelSpec, DeviceSpec
from tests.support.adapters import collect, no_leaks
from tests.support.slcan_device import demo_signals


@pytest.fixture(autouse=True)
def _leak_check():
    with no_leaks():
        yield


CHANNELS = (
    ChannelSpec("w:s1", scale=1e-3, message="DISP_A", signal="Disp1"),
    ChannelSpec("w:s2", scale=1e-3, message="DISP_A", signal="Disp2", range=(-0.01, 0.01)),
    ChannelSpec("F:T1a1", scale=1e3, message="LOAD_T1A", signal="Axle1"),
    ChannelSpec("axle:det", message="AXLE_HIT", signal="Detector"),
)


def _spec(channel, channels=CHANNELS, block=50, interface="virtual", options=None):
    return DeviceSpec(id="can0", kind="can", rate_hz=1000.0, channels=tuple(channels),
                      block_size=block, interface=interface, can_channel=channel,
                      bus_options=options or {})


def _signals(n, seed=5):
    rng = np.random.default_rng(seed)
    det = np.full(n, -1.0)
    det[[50, 80, 250]] = [1, 2, 1]
    return {"w:s1": 0.005 * np.sin(np.arange(n) / 30.0),
            "w:s2": rng.uniform(-0.008, 0.008, n),
            "F:T1a1": 50e3 + rng.uniform(-5e3, 5e3, n),
            "axle:det": det}


def test_shipped_dbc_describes_sensors_truck_and_detector():
    db = load_dbc(BRIDGEID_DBC)
    assert {m.name for m in db.messages} == {"DISP_A", "DISP_B", "LOAD_T1A", "LOAD_T1B",
                                            "AXLE_HIT"}
    disp = db.get_message_by_name("DISP_A")
    assert {s.name: s.unit for s in disp.signals} == {"Counter": None, "Disp1": "mm",
                                                      "Disp2": "mm"}
    assert db.get_message_by_name("LOAD_T1A").get_signal_by_name("Axle1").unit == "kN"


def test_virtual_bus_values_blocks_and_axle_events():
    n = 700
    sig = _signals(n)
    bus_ch = f"t-{uuid.uuid4().hex}"
    ad = CanAdapter(_spec(bus_ch))
    ad.open()  # the receiver first: a virtual bus keeps no history
    node = SimulatedCanNode(sig, 1000.0, CHANNELS,
                            bus_kwargs={"interface": "virtual", "channel": bus_ch},
                            start_counter=65536 - 300).start()  # counter wraps mid-stream
    try:
        got = collect(ad, 3 * n)
    finally:
        node.close()
    for name, res in (("w:s1", 1e-7), ("w:s2", 1e-7), ("F:T1a1", 1.0)):
        blocks = got.channel(name)
        assert [b.seq for b in blocks] == list(range(len(blocks)))
        np.testing.assert_allclose(got.values(name), sig[name], rtol=0, atol=0.5 * res * 1.001)
        for a, b in itertools.pairwise(blocks):
            assert abs(b.start_ns - a.end_ns) <= 1
    assert got.channel("F:T1a1")[0].units == "N" and got.channel("w:s1")[0].units == "m"
    axles = got.kind("axle")
    assert [e.data["detector"] for e in axles] == [1, 2, 1]
    assert not got.kind("gap") and ad.stats.rejected_total == 0
    assert ad.stats.samples_ok == 3 * n


def test_unknown_id_error_frame_truncated_drop_and_saturation_counted():
    n = 300
    sig = _signals(n)
    sig["w:s2"][150] = 0.02  # outside the channel's range (-0.01, 0.01) m
    bus_ch = f"t-{uuid.uuid4().hex}"
    faults = {10: "unknown_id", 20: "error_frame", 30: "truncated", 40: "drop"}
    ad = CanAdapter(_spec(bus_ch))
    ad.open()
    node = SimulatedCanNode(sig, 1000.0, CHANNELS, faults=faults,
                            bus_kwargs={"interface": "virtual", "channel": bus_ch}).start()
    try:
        got = collect(ad, 3 * n - 6 + 4)  # samples kept + rejects
    finally:
        node.close()
    assert ad.stats.lines_or_frames_rejected == {"unknown_id": 1, "error_frame": 1,
                                                 "truncated": 1, "saturated": 1}
    rej = {e.data["reason"]: e for e in got.kind("rejected")}
    can_id, dlc, data = struct.unpack("<IB3x8s", rej["unknown_id"].raw)
    assert (can_id, dlc, data[:2]) == (0x7FF, 2, b"\x01\x02")
    assert rej["saturated"].channel == "w:s2"
    # DISP_A of sample 30 was truncated, sample 40 dropped: w:s1 misses both, with gaps
    np.testing.assert_allclose(got.values("w:s1"), np.delete(sig["w:s1"], [30, 40]),
                               atol=0.5e-7 * 1.001)
    gaps = [g for g in got.kind("gap") if g.channel == "w:s1"]
    assert [g.data["missing"] for g in gaps] == [1, 1]
    # the load cell lost only sample 40 (its frame of sample 30 was intact)
    assert got.values("F:T1a1").size == n - 1


def test_can_frame_bytes_layout():
    raw = can_frame_bytes(can.Message(arbitration_id=0x1ABCDE, is_extended_id=True,
                                      data=b"\x01"))
    assert raw == struct.pack("<IB3x8s", 0x1ABCDE | 0x80000000, 1, b"\x01")
    assert slcan_line(can.Message(arbitration_id=0x100, is_extended_id=False,
                                  data=b"\x0a\xff")) == b"t10020AFF\r"


def test_slcan_across_processes():
    n, rate, seed = 400, 1000.0, 11
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.support.slcan_device", "--n", str(n), "--rate", str(rate),
         "--seed", str(seed), "--faults", "100:unknown_id"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/pts/")
        ad = CanAdapter(_spec(path, DEMO_CHANNELS, interface="slcan",
                              options={"sleep_after_open": 0.0}))
        ad.open()
        got = collect(ad, 2 * n + 1, timeout=20.0)
    finally:
        proc.stdin.close()
        proc.wait(timeout=10)
        proc.stdout.close()
    assert proc.returncode == 0
    sig = demo_signals(n, rate, seed)
    for name in ("w:s1", "w:s2"):
        blocks = got.channel(name)
        assert [b.seq for b in blocks] == list(range(len(blocks)))
        np.testing.assert_allclose(got.values(name), sig[name], rtol=0, atol=0.5e-7 * 1.001)
    assert ad.stats.lines_or_frames_rejected == {"unknown_id": 1}


def test_host_stamped_slcan_is_anchored_on_the_least_latency_not_its_first_read():
    """python-can stamps an slcan frame when the host reads it. A host that comes round late
    at the start reads the first frames in one burst, all stamped late: anchored on the first
    frame, every time stamp of the run would carry that delay; the least-latency anchor
    (acquire/arrival_anchor.py) rests on the frames that came on time."""
    from dataclasses import replace

    from acquire.can.simulated import SlcanPtyNode

    n, rate, period = 100, 100.0, 10_000_000
    sig = demo_signals(n, rate, 3)
    node = SlcanPtyNode(encode_frames(sig, DEMO_CHANNELS[:1], rate_hz=rate), rate, pace=1.0)
    try:
        spec = replace(_spec(node.port_path, DEMO_CHANNELS[:1], block=10, interface="slcan",
                             options={"sleep_after_open": 0.0}), rate_hz=rate)
        ad = CanAdapter(spec)
        before_open = time.time_ns()
        ad.open()  # the node starts sending on the host's "O"
        # the host is busy elsewhere while the first 20 frames (200 ms) wait in the pty
        deadline = time.monotonic() + 10.0
        while node.sent < 20 and time.monotonic() < deadline:
            node.done.wait(0.01)  # polling the sender's count, not standing in for it
        first_poll = time.time_ns()  # every frame of the burst is stamped after this
        got = collect(ad, n, timeout=20.0)
    finally:
        node.close()
    assert ad.stats.rejected_total == 0 and got.values("w:s1").size == n
    np.testing.assert_allclose(got.values("w:s1"), sig["w:s1"], rtol=0, atol=0.5e-7 * 1.001)
    (cmap,) = [e.data for e in got.kind("clock_map")]
    T = cmap["host_ns"]
    assert cmap["anchor"]["device_ns"] >= 20 * period  # a frame after the burst holds it
    assert first_poll - before_open >= 19 * period
    # never before the node could send sample 0 (it paces one period ahead), and not on the
    # burst's late stamps: anchored on the first read, T would be >= first_poll
    assert before_open - 2 * period <= T < first_poll - 10 * period
    assert got.channel("w:s1")[0].start_ns == T
    assert [b.seq for b in got.channel("w:s1")] == list(range(n // 10))
