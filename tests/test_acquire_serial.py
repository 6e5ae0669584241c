"""Serial protocols (pure parsers) and the serial adapter on a real pty."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from acquire.serial.adapter import SerialAdapter
from acquire.serial.protocols import (
    Conversion,
    ParseResult,
    crc8,
    encode_frame,
    make_parser,
)
from acquire.serial.simulated import SimulatedSerialSensor, encode_samples
from pipeline.core.site.devices import ChannelSpec, DeviceSpec
from tests.support.adapters import collect, no_leaks


@pytest.fixture(autouse=True)
def _leak_check():
    with no_leaks():
        yield


def _one_shot(protocol, convs, data, max_line=256):
    p = make_parser(protocol, convs, max_line)
    return ParseResult.concat([p.feed(data), p.flush()])


def _chunked(protocol, convs, data, cuts, max_line=256):
    p = make_parser(protocol, convs, max_line)
    parts, prev = [], 0
    for c in sorted(cuts) + [len(data)]:
        parts.append(p.feed(data[prev:c]))
        prev = c
    parts.append(p.flush())
    return ParseResult.concat(parts)


def _assert_same(a: ParseResult, b: ParseResult) -> None:
    np.testing.assert_array_equal(a.heads, b.heads)
    np.testing.assert_array_equal(a.values, b.values)
    if a.device_times is None:
        assert b.device_times is None
    else:
        np.testing.assert_array_equal(a.device_times, b.device_times)
    assert a.rejects == b.rejects


MM = {0: Conversion(scale=1e-3, lo=-0.5, hi=0.5), 1: Conversion(scale=1e-3, offset=0.01)}


# ---- parsers: each format -------------------------------------------------------------------

def test_keyence_values_heads_and_scale():
    r = _one_shot("keyence", MM, b"M0,+01.3450\rM1,-00.5000\r\nM0,-123.4\n")
    np.testing.assert_array_equal(r.heads, [0, 1, 0])
    np.testing.assert_allclose(r.values, [1.345e-3, 0.01 - 0.5e-3, -0.1234], rtol=0, atol=1e-15)
    assert r.device_times is None and r.rejects == []


def test_plain_and_plain_ts():
    r = _one_shot("plain", {0: Conversion(1e-3)}, b"D+012.3456\r\nD-000.0010\r\n")
    np.testing.assert_allclose(r.values, [0.0123456, -1e-6], atol=1e-15)
    r = _one_shot("plain_ts", {0: Conversion(1.0)}, b"T4294967295,D+1.5\r\nT7,D-2\r\n")
    np.testing.assert_array_equal(r.device_times, [4294967295, 7])
    np.testing.assert_array_equal(r.values, [1.5, -2.0])


def test_binary_frames_and_crc():
    assert crc8(b"123456789") == 0xF4  # CRC-8/SMBUS check value
    data = encode_frame(3, 123456, -250) + encode_frame(3, 2**32 - 1, 7)
    r = _one_shot("binary", {3: Conversion(1e-6)}, data)
    np.testing.assert_array_equal(r.heads, [3, 3])
    np.testing.assert_array_equal(r.device_times, [123456, 2**32 - 1])
    np.testing.assert_allclose(r.values, [-250e-6, 7e-6], atol=1e-18)


# ---- parsers: each bad-input kind is counted with its raw bytes -----------------------------

@pytest.mark.parametrize("line, reason", [
    (b"M0,+01.34#0", "malformed"),
    (b"garbage", "malformed"),
    (b"M0,+FFFFFFF", "saturated"),
    (b"M0,-FFFFFFF", "saturated"),
    (b"M0,+0600.000", "saturated"),  # 0.6 m > range hi 0.5 m
    (b"M0,XXXXXXXX", "alarm"),
    (b"M0,nan", "nonfinite"),
    (b"M0,+inf", "nonfinite"),
    (b"M0,1e999", "nonfinite"),
    (b"M7,+1.0", "unknown_head"),
])
def test_keyence_rejects(line, reason):
    r = _one_shot("keyence", MM, b"M0,+1.0\r" + line + b"\rM1,+2.0\r")
    assert [(x.reason, x.raw) for x in r.rejects] == [(reason, line)]
    assert r.rejects[0].index == 1  # one accepted value precedes it
    assert r.values.size == 2


def test_line_truncated_and_overlong():
    r = _one_shot("plain", {0: Conversion()}, b"D+1.0\r\nD+2.")
    assert [(x.reason, x.raw) for x in r.rejects] == [("truncated", b"D+2.")]
    long_line = b"D+" + b"1" * 100
    r = _one_shot("plain", {0: Conversion()}, long_line + b"\r\nD+3\r\n", max_line=32)
    assert [(x.reason, x.raw) for x in r.rejects] == [("overlong", long_line[:32])]
    np.testing.assert_array_equal(r.values, [3.0])


def test_binary_rejects():
    conv = {1: Conversion(1.0)}
    good = encode_frame(1, 10, 5)
    bad_crc = bytearray(encode_frame(1, 20, 6))
    bad_crc[-1] ^= 0xFF
    sat = encode_frame(1, 30, 2**31 - 1)
    unknown = encode_frame(9, 40, 1)
    data = b"\x01\x02" + good + bytes(bad_crc) + sat + unknown + good + b"\xaa\x09\x01"
    r = _one_shot("binary", conv, data)
    assert [(x.reason, x.raw) for x in r.rejects] == [
        ("sync", b"\x01\x02"), ("checksum", bytes(bad_crc)), ("saturated", sat),
        ("unknown_head", unknown), ("truncated", b"\xaa\x09\x01")]
    assert [x.index for x in r.rejects] == [0, 1, 1, 1, 2]
    np.testing.assert_array_equal(r.values, [5.0, 5.0])


# ---- parsers: random chunking == one shot ---------------------------------------------------

def _mixed_stream(protocol: str, rng: np.random.Generator) -> bytes:
    vals = rng.uniform(-0.4, 0.4, size=(400, 2 if protocol == "keyence" else 1))
    heads = [0, 1] if protocol == "keyence" else [0]
    faults = {int(i): "malformed" for i in rng.choice(400, 5, replace=False)}
    if protocol == "binary":
        faults.update({int(i): "checksum" for i in rng.choice(400, 5, replace=False)})
    data, _ = encode_samples(vals, 1000.0, protocol, heads, [1e-3] * len(heads),
                             [0.0] * len(heads), 4, 2**32 - 50_000, faults)
    return data + b"M0,+FFFFFFF\rD+nan\r\n\xaa\x09\x00junk" + data[:7]


@pytest.mark.parametrize("protocol", ["keyence", "plain", "plain_ts", "binary"])
def test_random_chunking_equals_one_shot(protocol):
    rng = np.random.default_rng(20240601)
    data = _mixed_stream(protocol, rng)
    convs = {0: Conversion(1e-3 if protocol == "binary" else 1.0),
             1: Conversion(1e-3 if protocol == "binary" else 1.0)}
    ref = _one_shot(protocol, convs, data)
    assert ref.values.size > 300 and ref.rejects
    for _ in range(20):
        cuts = rng.integers(0, len(data), size=int(rng.integers(1, 200))).tolist()
        _assert_same(ref, _chunked(protocol, convs, data, cuts))
    _assert_same(ref, _chunked(protocol, convs, data, list(range(1, len(data)))))  # byte by byte


@settings(max_examples=300, deadline=None)
@given(protocol=st.sampled_from(["keyence", "plain", "plain_ts", "binary"]),
       data=st.binary(max_size=300), cuts=st.lists(st.integers(0, 300), max_size=12),
       max_line=st.integers(8, 40))
def test_property_chunking_arbitrary_bytes(protocol, data, cuts, max_line):
    # any bytes, split anywhere: same result; every byte is accounted for
    convs = {0: Conversion(), 1: Conversion(lo=-1.0, hi=1.0)}
    ref = _one_shot(protocol, convs, data, max_line)
    got = _chunked(protocol, convs, data, [c for c in cuts if c <= len(data)], max_line)
    _assert_same(ref, got)
    assert all(r.raw for r in ref.rejects)


@settings(max_examples=300, deadline=None)
@given(protocol=st.sampled_from(["keyence", "plain", "plain_ts", "binary"]),
       counts=st.lists(st.integers(-10**7, 10**7), min_size=1, max_size=50),
       start=st.integers(0, 2**32 - 1), seed=st.integers(0, 2**16))
def test_property_roundtrip(protocol, counts, start, seed):
    # what the simulator encodes the parser decodes, to the protocol's resolution
    si = np.asarray(counts, dtype=np.float64) * 1e-7  # counts of 0.1 µm
    scale = 1e-7 if protocol == "binary" else 1e-3  # binary: one count = 0.1 µm; text: mm
    data, _ = encode_samples(si[:, None], 1000.0, protocol, [0], [scale], [0.0], 4, start)
    conv = {0: Conversion(scale)}
    rng = np.random.default_rng(seed)
    cuts = rng.integers(0, len(data) + 1, size=5).tolist()
    r = _chunked(protocol, conv, data, cuts)
    assert r.rejects == []
    np.testing.assert_allclose(r.values, si, rtol=0, atol=0.5e-7 * (1 + 1e-9))
    if protocol in ("plain_ts", "binary"):
        expect = (start + np.round(np.arange(si.size) * 1000.0)).astype(np.int64) % 2**32
        np.testing.assert_array_equal(r.device_times, expect)


# ---- adapter through a real pty -------------------------------------------------------------

def _spec(path, protocol, channels, rate=1000.0, block=100):
    return DeviceSpec(id="dev", kind="serial", rate_hz=rate, channels=tuple(channels),
                      block_size=block, port=path, protocol=protocol)


@pytest.mark.parametrize("protocol, scale, resolution", [
    ("keyence", 1e-3, 1e-7), ("plain", 1e-3, 1e-7), ("plain_ts", 1e-3, 1e-7),
    ("binary", 1e-7, 1e-7)])
def test_pty_adapter_delivers_exact_values(protocol, scale, resolution):
    rng = np.random.default_rng(7)
    n = 3000
    vals = 0.01 * np.sin(np.linspace(0, 20, n)) + 1e-4 * rng.standard_normal(n)
    sim = SimulatedSerialSensor(vals, 500.0, protocol, scale=scale, start_us=2**32 - 100_000)
    try:
        ad = SerialAdapter(_spec(sim.port_path, protocol, [ChannelSpec("w:s4", scale=scale)],
                                 rate=500.0, block=64))
        ad.open()
        sim.start()  # after open: pyserial flushes the input buffer when it opens a port
        got = collect(ad, n)
    finally:
        sim.close()
    blocks = got.channel("w:s4")
    assert [b.seq for b in blocks] == list(range(len(blocks)))
    assert all(b.n == 64 for b in blocks[:-1]) and blocks[-1].n == n - 64 * (len(blocks) - 1)
    np.testing.assert_allclose(got.values("w:s4"), vals, rtol=0, atol=0.5 * resolution * 1.0001)
    # uniform and contiguous: each block starts where the previous ended (±1 ns rounding)
    for a, b in itertools.pairwise(blocks):
        assert abs(b.start_ns - a.end_ns) <= 1
    expect_ts = "device" if protocol in ("plain_ts", "binary") else "host"
    assert {b.time_source for b in blocks} == {expect_ts}
    assert len(got.kind("clock_map")) == 1 and not got.kind("gap")  # device µs wrap is unwrapped
    assert ad.stats.samples_ok == n and ad.stats.rejected_total == 0
    assert ad.stats.blocks_emitted == len(blocks)


def test_pty_keyence_two_heads_and_faults_counted():
    rng = np.random.default_rng(3)
    n = 1000
    vals = rng.uniform(-0.2, 0.2, size=(n, 2))
    faults = {100: "malformed", 500: "malformed"}
    sim = SimulatedSerialSensor(vals, 1000.0, "keyence", heads=[0, 1], faults=faults)
    chans = [ChannelSpec("w:s1", scale=1e-3, head=0), ChannelSpec("w:s2", scale=1e-3, head=1)]
    try:
        ad = SerialAdapter(_spec(sim.port_path, "keyence", chans))
        ad.open()
        sim.start()
        got = collect(ad, 2 * n)
    finally:
        sim.close()
    rej = got.kind("rejected")
    assert [e.data["reason"] for e in rej] == ["malformed", "malformed"]
    assert all(e.raw.startswith(b"M0#") for e in rej)
    assert ad.stats.lines_or_frames_rejected == {"malformed": 2}
    np.testing.assert_allclose(got.values("w:s2"), vals[:, 1], atol=0.5e-7 * 1.0001)
    np.testing.assert_allclose(got.values("w:s1"), np.delete(vals[:, 0], [100, 500]),
                               atol=0.5e-7 * 1.0001)
    s1 = got.channel("w:s1")
    assert [b.seq for b in s1] == list(range(len(s1)))


def test_pty_binary_checksum_and_saturation_make_gaps():
    n = 600
    vals = np.linspace(-0.1, 0.1, n)
    vals[300] = np.inf  # over-range reading
    sim = SimulatedSerialSensor(vals, 1000.0, "binary", scale=1e-6, faults={200: "checksum"})
    try:
        ad = SerialAdapter(_spec(sim.port_path, "binary", [ChannelSpec("w:s1", scale=1e-6)]))
        ad.open()
        sim.start()
        got = collect(ad, n)
    finally:
        sim.close()
    assert ad.stats.lines_or_frames_rejected == {"checksum": 1, "saturated": 1}
    assert [len(e.raw) for e in got.kind("rejected")] == [12, 12]
    gaps = got.kind("gap")
    assert [g.data["missing"] for g in gaps] == [1, 1]
    # the device clock says exactly where the gaps are
    t0 = got.channel("w:s1")[0].start_ns
    assert [round((g.data["end_ns"] - t0) / 1e6) for g in gaps] == [201, 301]
    np.testing.assert_allclose(got.values("w:s1"), np.delete(vals, [200, 300]), atol=0.5e-6)


def test_adapter_close_twice_and_poll_closed():
    sim = SimulatedSerialSensor(np.zeros(10), 100.0, "plain")
    try:
        ad = SerialAdapter(_spec(sim.port_path, "plain", [ChannelSpec("w:s1")]))
        with ad:
            assert ad.is_open
        ad.close()
        assert ad.poll(0.01) == []
        assert "closed" in repr(ad)
    finally:
        sim.close()


@pytest.mark.parametrize("protocol", ["keyence", "plain_ts"])
def test_a_stop_reads_what_the_port_holds_before_closing(protocol):
    """Closing right after the device has written its last line: the adapter reads what the
    port already holds (it once cut the line it was in the middle of as 'truncated', the fault
    test's extra reject under load): every sample arrives, nothing is rejected."""
    n = 150  # a couple of kB: all of it fits in the pty's buffer with nobody reading
    vals = 0.01 * np.sin(np.linspace(0, 20, n))
    sim = SimulatedSerialSensor(vals, 500.0, protocol, scale=1e-3)
    ad = SerialAdapter(_spec(sim.port_path, protocol, [ChannelSpec("w:s4", scale=1e-3)],
                             rate=500.0, block=64))
    try:
        ad.open()
        sim.start()
        assert sim.wait_done(10.0)  # every byte is in the pty; the adapter has read none yet
        ad.close()
        got = collect(ad, 0)
    finally:
        ad.close()
        sim.close()
    assert ad.stats.samples_ok == n and ad.stats.rejected_total == 0
    assert got.values("w:s4").size == n
