"""Lost CAN frames: a counter named in the site file, or the message's period (DBC cycle time or
``period_ms``); gaps are events and counted, never bridged; bad timing keys are config errors."""

from __future__ import annotations

import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from acquire.can.adapter import CanAdapter
from acquire.can.simulated import SimCanAdapter, SimulatedCanNode
from pipeline.core.dbc import load_dbc
from pipeline.core.errors import ConfigError
from pipeline.core.site.devices import parse_devices
from tests.support.adapters import Collected, collect, no_leaks

RATE = 1000.0
PERIOD_NS = 1e9 / RATE

#: a user DBC: SENS counts its frames in ``seq`` (8 bits, wraps every 256 frames); CYC has no
#: counter but a cycle time of 1 ms; BARE has neither.
USER_DBC = """VERSION ""

NS_ :
BS_:
BU_: NODE DAQ

BO_ 300 SENS: 4 NODE
 SG_ seq : 0|8@1+ (1,0) [0|255] "" DAQ
 SG_ Disp : 8|24@1- (0.0001,0) [-838.8608|838.8607] "mm" DAQ

BO_ 301 CYC: 3 NODE
 SG_ Disp : 0|24@1- (0.0001,0) [-838.8608|838.8607] "mm" DAQ

BO_ 302 BARE: 3 NODE
 SG_ Disp : 0|24@1- (0.0001,0) [-838.8608|838.8607] "mm" DAQ

BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;
BA_DEF_DEF_ "GenMsgCycleTime" 0;
BA_ "GenMsgCycleTime" BO_ 301 1;
"""


@pytest.fixture(autouse=True)
def _leak_check():
    with no_leaks():
        yield


@pytest.fixture()
def dbc(tmp_path: Path) -> str:
    p = tmp_path / "user.dbc"
    p.write_text(USER_DBC)
    return str(p)


def _device(dbc: str, message: str, bus: str, **keys) -> dict:
    ch = {"name": "w:s1", "message": message, "signal": "Disp", "scale": 1e-3, **keys}
    return {"id": "can0", "kind": "can", "interface": "virtual", "channel": bus,
            "rate_hz": RATE, "block_size": 50, "dbc": dbc, "channels": [ch]}


def _spec(dbc: str, message: str, bus: str, **keys):
    return parse_devices([_device(dbc, message, bus, **keys)], "site.toml")[0]


def _run(spec, n: int, drops: list[int], jitter_s: float = 0.0):
    """Send n samples through a simulated node on a virtual bus, minus the dropped ones."""
    sig = {"w:s1": 0.004 * np.sin(np.arange(n) / 25.0)}
    ad = CanAdapter(spec)
    ad.open()  # the receiver first: a virtual bus keeps no history
    node = SimulatedCanNode(sig, RATE, spec.channels, spec.dbc,
                            {"interface": "virtual", "channel": spec.can_channel},
                            faults={i: "drop" for i in drops}, jitter_s=jitter_s, seed=3).start()
    try:
        got = collect(ad, n - len(drops))
    finally:
        node.close()
    return ad, got, sig["w:s1"]


def _check_not_bridged(got, values: np.ndarray, drops: list[int]) -> None:
    """Every sample sits at the time of its index: t0 + k / rate, k counted with the lost ones."""
    blocks = got.channel("w:s1")
    t0 = blocks[0].start_ns
    kept = np.delete(np.arange(values.size), drops)
    idx = np.concatenate([np.rint((b.start_ns - t0) / PERIOD_NS) + np.arange(b.n)
                          for b in blocks])
    np.testing.assert_array_equal(idx, kept)
    for b in blocks:  # block times are the grid's to within rounding
        assert abs((b.start_ns - t0) / PERIOD_NS - round((b.start_ns - t0) / PERIOD_NS)) < 1e-3
    np.testing.assert_allclose(got.values("w:s1"), values[kept], atol=0.5e-7 * 1.001)


def test_counter_named_in_the_site_file_sees_drops_across_wraps(dbc):
    n, drops = 700, [100, 101, 300, 555]  # seq wraps at 256: drops on both sides of wraps
    ad, got, values = _run(_spec(dbc, "SENS", f"t-{uuid.uuid4().hex}", counter="seq"), n, drops)
    gaps = got.kind("gap")
    assert [g.data["missing"] for g in gaps] == [2, 1, 1] and ad.stats.gaps == 3
    assert all(g.data["reason"] == "discontinuity" for g in gaps)
    _check_not_bridged(got, values, drops)
    assert ad.stats.samples_ok == n - len(drops) and ad.stats.rejected_total == 0


def test_message_without_counter_checked_against_its_dbc_cycle_time(dbc):
    """Stamps jitter by ±0.2 periods (neighbours up to 0.4 P apart): no false gap, drops seen."""
    n, drops = 700, [100, 101, 102, 400]
    ad, got, values = _run(_spec(dbc, "CYC", f"t-{uuid.uuid4().hex}"), n, drops,
                           jitter_s=0.2 / RATE)
    assert [g.data["missing"] for g in got.kind("gap")] == [3, 1] and ad.stats.gaps == 2
    _check_not_bridged(got, values, drops)


def test_period_ms_key_for_a_message_with_neither(dbc):
    n, drops = 400, [250]
    ad, got, values = _run(_spec(dbc, "BARE", f"t-{uuid.uuid4().hex}", period_ms=1.0), n, drops)
    assert [g.data["missing"] for g in got.kind("gap")] == [1] and ad.stats.gaps == 1
    _check_not_bridged(got, values, drops)


def test_sim_can_kind_drops_through_the_registry_path(dbc):
    """The registry's sim_can kind (node + real adapter) with a counterless message."""
    item = _device(dbc, "CYC", f"t-{uuid.uuid4().hex}")
    item["kind"] = "sim_can"
    spec = parse_devices([item], "site.toml")[0]
    n = 300
    values = np.linspace(-0.002, 0.002, n)
    ad = SimCanAdapter(spec, {"w:s1": values}, faults={120: "drop", 121: "drop"})
    ad.open()
    got = collect(ad, n - 2)
    assert [g.data["missing"] for g in got.kind("gap")] == [2]
    _check_not_bridged(got, values, [120, 121])


@pytest.mark.parametrize(("message", "keys", "where", "why"), [
    ("SENS", {"counter": "Seq"}, "channels[0].counter", "no signal 'Seq' in message 'SENS'"),
    ("BARE", {}, "channels[0].message", "no counter signal"),
    ("CYC", {"period_ms": 2.0}, "channels[0].period_ms", "contradicts rate_hz = 1000"),
    ("NOPE", {}, "channels[0].message", "no message 'NOPE'"),
])
def test_timing_keys_validated_against_the_dbc(dbc, message, keys, where, why):
    with pytest.raises(ConfigError) as exc:
        _spec(dbc, message, "x", **keys)
    assert str(exc.value).startswith(f"site.toml: devices[0].{where}: ")
    assert why in str(exc.value)


def test_timing_keys_one_per_message_and_not_on_events(dbc):
    item = _device(dbc, "SENS", "x", counter="seq")
    item["channels"].append({"name": "w:s2", "message": "SENS", "signal": "Disp",
                             "counter": "Disp"})
    with pytest.raises(ConfigError, match=r"devices\[0\]\.channels\[1\]\.counter: message "
                                          r"'SENS' has counter 'seq' \(channels\[0\]\)"):
        parse_devices([item], "site.toml")
    item = _device(dbc, "SENS", "x")
    item["channels"].append({"name": "axle:d", "message": "CYC", "signal": "Disp",
                             "period_ms": 1.0})
    with pytest.raises(ConfigError, match=r"channels\[1\]\.period_ms: event messages"):
        parse_devices([item], "site.toml")


def test_unchecked_site_file_fails_at_adapter_construction(dbc):
    spec = parse_devices([_device(dbc, "BARE", "x")], "site.toml", check_files=False)[0]
    with pytest.raises(ConfigError, match="device 'can0': .*no counter signal"):
        CanAdapter(spec)


def test_late_frame_and_catch_up_burst_is_not_a_gap_a_real_loss_is(dbc):
    """Host-stamped frames: frame 100 read 3.2 periods late with 101..103 in the same burst
    (a stalled reader), frames 300..301 lost. One gap, of 2; every sample at its index."""
    spec = _spec(dbc, "CYC", f"t-{uuid.uuid4().hex}")
    msg = load_dbc(dbc).get_message_by_name("CYC")
    n, lost = 500, [300, 301]
    stamps = 1000.0 + np.arange(n) / RATE
    stamps[100:104] = stamps[100] + 3.2 / RATE  # late, and the next three in one burst
    values = np.round(np.linspace(-0.001, 0.001, n) / 1e-7) * 1e-7
    ad = CanAdapter(spec)
    ad.open()
    tx = can.Bus(interface="virtual", channel=spec.can_channel, preserve_timestamps=True)
    try:
        for i in np.delete(np.arange(n), lost):  # all queued before the first poll
            tx.send(can.Message(arbitration_id=msg.frame_id, is_extended_id=False,
                                timestamp=float(stamps[i]),
                                data=msg.encode({"Disp": values[i] * 1e3})))
        got = collect(ad, n - len(lost))
    finally:
        tx.shutdown()
    assert [g.data["missing"] for g in got.kind("gap")] == [2]
    _check_not_bridged(got, values, lost)


def test_late_frame_alone_in_its_poll_waits_for_the_burst_of_the_next(dbc):
    """The stalled frame 100 is the whole of one poll, its burst (101..103) comes in the next:
    the frame is judged with the next poll's frames -- no gap, nothing lost, nothing shifted."""
    spec = _spec(dbc, "CYC", f"t-{uuid.uuid4().hex}")
    msg = load_dbc(dbc).get_message_by_name("CYC")
    n = 300
    stamps = 1000.0 + np.arange(n) / RATE
    stamps[100:104] = stamps[100] + 3.2 / RATE
    values = np.round(np.linspace(-0.001, 0.001, n) / 1e-7) * 1e-7
    ad = CanAdapter(spec)
    ad.open()
    tx = can.Bus(interface="virtual", channel=spec.can_channel, preserve_timestamps=True)
    got = Collected()
    try:
        for part, taken in ((range(100), 100), (range(100, 101), 100), (range(101, n), n)):
            for i in part:
                tx.send(can.Message(arbitration_id=msg.frame_id, is_extended_id=False,
                                    timestamp=float(stamps[i]),
                                    data=msg.encode({"Disp": values[i] * 1e3})))
            got.add(ad.poll(1.0))  # one poll per part: all of it is queued already
            assert ad.stats.samples_ok == taken  # frame 100 is held for the next poll ...
        collect(ad, n, out=got)
    finally:
        tx.shutdown()
    assert got.kind("gap") == [] and ad.stats.samples_ok == n  # ... and judged a delay
    _check_not_bridged(got, values, [])


def test_held_frame_is_not_lost_on_close(dbc):
    spec = _spec(dbc, "CYC", f"t-{uuid.uuid4().hex}")
    msg = load_dbc(dbc).get_message_by_name("CYC")
    ad = CanAdapter(spec)
    ad.open()
    tx = can.Bus(interface="virtual", channel=spec.can_channel, preserve_timestamps=True)
    try:
        for i, t in enumerate([0.0, 0.001, 0.002, 0.0052]):  # the last one late: held
            tx.send(can.Message(arbitration_id=msg.frame_id, is_extended_id=False,
                                timestamp=1000.0 + t, data=msg.encode({"Disp": float(i)})))
        got = Collected()
        got.add(ad.poll(1.0))
        assert ad.stats.samples_ok == 3
        ad.close()
        got.add(ad.drain())
    finally:
        tx.shutdown()
    np.testing.assert_allclose(got.values("w:s1"), [0.0, 1e-3, 2e-3, 3e-3])
    assert [g.data["missing"] for g in got.kind("gap")] == [2]  # 3.2 periods: 2 lost
