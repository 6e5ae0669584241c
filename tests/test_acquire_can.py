"""CAN adapter: DBC decoding on python-can's virtual bus and across processes over slcan/pty."""

from __future__ import annotations

import itertools
import struct
import subprocess
import sys
import uuid

import can
import numpy as np
import pytest

from acquire.can.adapter import CanAdapter, can_frame_bytes
from acquire.can.simulated import DEMO_CHANNELS, SimulatedCanNode, slcan_line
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
