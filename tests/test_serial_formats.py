"""Serial instruments described in the site file: the ascii protocol, fixed-length frames and the
optoNCDT preset (pure parsers), their validation, and channel units converted to SI."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from acquire.serial.ascii import AsciiParser
from acquire.serial.frames import FrameParser, checksum_of, encode_frames
from acquire.serial.protocols import Conversion, ParseResult
from pipeline.core.errors import ConfigError
from pipeline.core.site.devices import parse_devices
from pipeline.core.site.serial_formats import AsciiFormat, optoncdt, parse_ascii

UNIT_RX = r"([-+]?\d+(?:[.,]\d+)?)\s*mm"


def _ascii(pattern=UNIT_RX, n=1, **kw) -> AsciiFormat:
    return parse_ascii({"pattern": pattern, **kw}, "t.toml", "devices[0]", n, False)


def _run(parser, data: bytes, cuts=()) -> ParseResult:
    parts, prev = [], 0
    for c in sorted(cuts) + [len(data)]:
        parts.append(parser.feed(data[prev:c]))
        prev = c
    parts.append(parser.flush())
    return ParseResult.concat(parts)


def _same(a: ParseResult, b: ParseResult) -> None:
    np.testing.assert_array_equal(a.heads, b.heads)
    np.testing.assert_array_equal(a.values, b.values)
    if a.device_times is not None:
        np.testing.assert_array_equal(a.device_times, b.device_times)
    assert a.rejects == b.rejects


# ---- ascii ---------------------------------------------------------------------------------

def test_ascii_unit_suffix_values_and_rejects():
    p = AsciiParser(_ascii(), {0: Conversion(1e-3, lo=-0.1, hi=0.1)})
    data = b"  12.3456 mm\r\n-0.5mm\r\n  12.3#56 mm\r\n  nan mm\r\n 200 mm\r\n\r\n+7 mm"
    r = _run(p, data)
    np.testing.assert_allclose(r.values, [0.0123456, -0.0005], rtol=0, atol=1e-15)
    assert [(x.reason, x.raw, x.index) for x in r.rejects] == [
        ("malformed", b"  12.3#56 mm", 2), ("malformed", b"  nan mm", 2),
        ("saturated", b" 200 mm", 2), ("truncated", b"+7 mm", 2)]


def test_ascii_decimal_comma_semicolon_and_timestamp():
    fmt = _ascii(r"(\S+);?\s*t=(\S+)", 1, decimal=",", timestamp_group=2, terminator=";")
    assert fmt.value_groups == (1,)
    p = AsciiParser(_ascii(r"([-+]?\d+(?:,\d+)?)", decimal=",", terminator=";"), {0: Conversion()})
    r = _run(p, b"12,3456;-0,5;\r\n1.5;inf;x;")
    np.testing.assert_array_equal(r.values, [12.3456, -0.5])
    assert [(x.reason, x.raw) for x in r.rejects] == [("malformed", b"1.5"), ("malformed", b"inf"),
                                                      ("malformed", b"x")]
    # value group 1, device time (s) in group 2 -> integer µs
    fmt = _ascii(r"T(\S+)\s+([-+]?\d+,\d+)", 1, decimal=",", timestamp_group=1)
    p = AsciiParser(fmt, {0: Conversion()})
    r = _run(p, b"T12,5 1,25\nT12,500001 2,5\nTinf 1,0\n")
    np.testing.assert_array_equal(r.device_times, [12_500_000, 12_500_001])
    np.testing.assert_array_equal(r.values, [1.25, 2.5])
    assert [x.reason for x in r.rejects] == ["nonfinite"]


def test_ascii_two_heads_bad_group_rejects_its_head_only():
    p = AsciiParser(_ascii(r"(\S+)\s+(\S+)", 2), {0: Conversion(), 1: Conversion()})
    r = _run(p, b"1.0 2.0\nbad 3.0\n")
    np.testing.assert_array_equal(r.heads, [0, 1, 1])
    np.testing.assert_array_equal(r.values, [1.0, 2.0, 3.0])
    assert [(x.reason, x.head) for x in r.rejects] == [("malformed", 0)]


def test_ascii_overlong_records_are_cut_at_max_line():
    p = AsciiParser(_ascii(), {0: Conversion()}, max_line=16)
    long = b"1" * 40 + b" mm"
    r = _run(p, long + b"\n1 mm\n" + long)
    assert [(x.reason, x.raw) for x in r.rejects] == [("overlong", long[:16])] * 2
    np.testing.assert_array_equal(r.values, [1.0])


@pytest.mark.parametrize("kind", ["unit", "comma"])
def test_ascii_random_chunking_equals_one_shot(kind):
    rng = np.random.default_rng(11)
    v = rng.uniform(-50, 50, 300)
    if kind == "unit":
        fmt, lines = _ascii(), [f"  {x:.4f} mm\r\n".encode() for x in v]
    else:
        fmt = _ascii(r"([-+]?\d+(?:,\d+)?)", decimal=",", terminator=";")
        lines = [f"{x:.4f};".replace(".", ",").encode() for x in v]
    for i in rng.choice(300, 10, replace=False):
        lines[i] = lines[i][:3] + b"#" + lines[i][4:]
    data = b"".join(lines) + b"junk\n" + lines[0][:5]
    ref = _run(AsciiParser(fmt, {0: Conversion()}, 32), data)
    assert ref.values.size == 290 and len(ref.rejects) == 12
    for _ in range(20):
        cuts = rng.integers(0, len(data), int(rng.integers(1, 100))).tolist()
        _same(ref, _run(AsciiParser(fmt, {0: Conversion()}, 32), data, cuts))
    _same(ref, _run(AsciiParser(fmt, {0: Conversion()}, 32), data, range(1, len(data))))


# ---- frames and optoNCDT -------------------------------------------------------------------

def test_optoncdt_digital_value_to_mm_over_a_50mm_range():
    fmt = optoncdt(50.0)
    x = np.array([[0], [643], [32760], [64877], [65520]])
    frames = encode_frames(fmt, x)
    # L = 00 D5..D0, M = 01 D11..D6, H = 10 D17..D12 (ILD 1420 manual §8.2)
    assert frames[2].tolist() == [0x00 | (32760 & 63), 0x40 | (32760 >> 6 & 63), 0x80 | 32760 >> 12]
    r = _run(FrameParser(fmt, {0: Conversion()}), frames.tobytes())
    # d = (102/65520 · x − 1) · MR/100: x = 32760 is mid-range, 65520 is 1.01 MR
    expect = (102 / 65520 * x[:, 0] - 1) * 50.0 / 100
    np.testing.assert_allclose(r.values, expect, rtol=1e-15, atol=1e-14)
    assert r.values[2] == 25.0 and r.values[0] == -0.5 and r.values[4] == pytest.approx(50.5)
    assert abs(r.values[1]) < 1e-3 and abs(r.values[3] - 50.0) < 1e-3  # SMR / EMR


def test_optoncdt_error_codes_lost_byte_and_resync():
    fmt = optoncdt(50.0)
    rows = encode_frames(fmt, np.array([[100], [262076], [200], [300], [400], [500]]))
    data = [r.tobytes() for r in rows]
    data[2] = data[2][:1] + data[2][2:]  # the M byte of the third value is lost
    stream = b"".join(data[:4]) + b"\xff\x3f" + b"".join(data[4:])  # two junk bytes
    r = _run(FrameParser(fmt, {0: Conversion()}), stream)
    np.testing.assert_allclose(r.values, (102 / 65520 * np.array([100, 300, 400, 500]) - 1) / 2)
    assert [(x.reason, x.raw, x.index) for x in r.rejects] == [
        ("alarm", data[1], 1), ("sync", data[2], 1), ("sync", b"\xff\x3f", 2)]
    # a frame cut at the end is truncated; an impossible tail is junk
    r = _run(FrameParser(fmt, {0: Conversion()}), data[0] + data[3][:2])
    assert [x.reason for x in r.rejects] == ["truncated"]
    r = _run(FrameParser(fmt, {0: Conversion()}), data[0] + b"\x40\x00")
    assert [(x.reason, x.raw) for x in r.rejects] == [("sync", b"\x40"), ("truncated", b"\x00")]


CRC_FRAME = {"length": 8, "sync": [0xAA, 0x55], "checksum": "crc16_modbus",
             "fields": [{"offset": 2, "width": 2, "signed": True, "byte_order": "big"},
                        {"offset": 4, "width": 2}]}


def _frame_spec(frame: dict, channels: int = 2):
    from pipeline.core.site.serial_formats import parse_frame

    return parse_frame(frame, "t.toml", "devices[0].frame")


def test_checksums_known_values():
    row = np.frombuffer(b"123456789", dtype=np.uint8)[None, :]
    assert int(checksum_of("crc16_modbus", row)[0]) == 0x4B37  # CRC-16/MODBUS check value
    assert int(checksum_of("crc8", row)[0]) == 0xF4  # CRC-8/SMBUS
    assert int(checksum_of("xor", row)[0]) == 0x31 and int(checksum_of("sum8", row)[0]) == 0xDD


@pytest.mark.parametrize("checksum", ["none", "xor", "sum8", "crc8", "crc16_modbus"])
def test_frame_fields_signed_big_endian_and_checksum(checksum):
    fmt = _frame_spec({**CRC_FRAME, "checksum": checksum})
    raw = np.array([[-2, 65535], [32767, 0], [-32768, 7]])
    frames = encode_frames(fmt, raw)
    assert frames[0, 2:4].tolist() == [0xFF, 0xFE]  # big-endian two's complement
    data = frames.tobytes()
    p = FrameParser(fmt, {0: Conversion(), 1: Conversion(2.0)})
    r = _run(p, data)
    np.testing.assert_array_equal(r.heads, [0, 1] * 3)
    np.testing.assert_array_equal(r.values, [-2, 131070, 32767, 0, -32768, 14])
    if checksum != "none":
        bad = bytearray(data)
        bad[10] ^= 0x01  # a data bit of the second frame
        r = _run(FrameParser(fmt, {0: Conversion(), 1: Conversion()}), bytes(bad))
        assert [(x.reason, x.raw) for x in r.rejects] == [("checksum", bytes(bad[8:16]))]
        assert r.values.size == 4


def test_frame_random_chunking_equals_one_shot():
    rng = np.random.default_rng(5)
    for fmt in (optoncdt(50.0), _frame_spec(CRC_FRAME)):
        raw = rng.integers(0, 60000, size=(300, len(fmt.fields)))
        parts = [f.tobytes() for f in encode_frames(fmt, raw)]
        for i in rng.choice(300, 12, replace=False):
            j = int(rng.integers(0, len(parts[i])))
            parts[i] = parts[i][:j] + parts[i][j + 1:] if i % 2 else rng.bytes(3)
        data = b"".join(parts) + parts[0][:2]
        convs = {0: Conversion(), 1: Conversion()}
        ref = _run(FrameParser(fmt, convs), data)
        assert ref.values.size >= 280 * len(fmt.fields) and ref.rejects
        for _ in range(20):
            cuts = rng.integers(0, len(data), int(rng.integers(1, 100))).tolist()
            _same(ref, _run(FrameParser(fmt, convs), data, cuts))
        _same(ref, _run(FrameParser(fmt, convs), data, range(1, len(data))))


# ---- site file: validation and units ---------------------------------------------------------

DEV = """
[[devices]]
id = "d"
kind = "serial"
port = "/dev/ttyUSB0"
rate_hz = 1000.0
{dev}
[[devices.channels]]
name = "w:s1"
{ch}
"""


def _parse(dev: str, ch: str = ""):
    return parse_devices(tomllib.loads(DEV.format(dev=dev, ch=ch))["devices"], "site.toml")


ASCII = "protocol = \"ascii\"\npattern = '" + UNIT_RX + "'"


def test_unit_converts_to_si_and_units_mm_is_no_longer_1000x_wrong():
    (d,) = _parse(ASCII, 'unit = "mm"')
    assert (d.channels[0].scale, d.channels[0].unit, d.channels[0].units) == (1e-3, "mm", "m")
    (d,) = _parse(ASCII, 'units = "mm"')  # the old label key: now converted, not ignored
    assert d.channels[0].scale == 1e-3
    (d,) = _parse(ASCII, 'units = "m"\nscale = 0.001')  # the SI label of old: scale as before
    assert d.channels[0].scale == 1e-3
    (d,) = _parse(ASCII, 'unit = "µm"\nscale = 1e-6\noffset = 0.01')
    assert (d.channels[0].scale, d.channels[0].offset) == (1e-6, 0.01)
    (d,) = _parse('protocol = "optoncdt"\nmeasuring_range_mm = 50.0')  # the preset sends mm
    assert d.channels[0].scale == 1e-3 and d.serial_format.unit == "mm"


@pytest.mark.parametrize("dev, ch, key, why", [
    (ASCII, 'units = "mm"\nscale = 1', "channels[0].units", "scale = 1"),
    (ASCII, 'unit = "mm"\nscale = 1.0', "channels[0].unit", "says otherwise"),
    (ASCII, 'unit = "mm"\nunits = "m"', "channels[0].units", "give 'unit' only"),
    (ASCII, 'unit = "kN"', "channels[0].unit", "not a unit of length"),
    ('protocol = "optoncdt"\nmeasuring_range_mm = 50.0', "scale = 1.0", "channels[0].unit",
     "says otherwise"),
    ('protocol = "optoncdt"\nmeasuring_range_mm = 50.0', 'unit = "um"', "channels[0].unit",
     "contradicts the device: protocol 'optoncdt' sends mm"),
    ('protocol = "optoncdt"', "", "measuring_range_mm", "missing"),
    ('protocol = "optoncdt"\nmeasuring_range_mm = -5.0', "", "measuring_range_mm", "> 0"),
    ('protocol = "lasr"', "", "protocol", "unknown protocol"),
    ("protocol = \"ascii\"\npattern = '([0-9]+'", "", "pattern", "not a valid regular"),
    ("protocol = \"ascii\"\npattern = '(\\d+) (\\d+)'", "", "pattern", "2 value group"),
    ("protocol = \"ascii\"\npattern = '\\d+'", "", "pattern", "0 value group"),
    (ASCII + "\ntimestamp_group = 2", "", "timestamp_group", "1..1"),
    (ASCII + '\ndecimal = ";"', "", "decimal", "must be"),
    (ASCII + '\nterminator = "ab"', "", "terminator", "one punctuation"),
    (ASCII + '\nsim_format = "{0}"', "", "sim_format", "not one record"),
    ('protocol = "keyence"\npattern = "x"', "", "pattern", "only for protocol 'ascii'"),
    (ASCII, "head = 1", "channels[0].head", "must be 0..0"),
    ('protocol = "frame"', "", "frame", "missing"),
    (('protocol = "frame"\n[devices.frame]\nlength = 4\n[[devices.frame.fields]]\noffset = 0\n'
     'width = 2'), "", "frame", "find its start"),
    (('protocol = "frame"\n[devices.frame]\nlength = 4\nsync = [170]\nchecksum = "md5"\n'
     '[[devices.frame.fields]]\noffset = 1\nwidth = 2'), "", "frame.checksum", "unknown checksum"),
    (('protocol = "frame"\n[devices.frame]\nlength = 4\nsync = [170]\nchecksum = "xor"\n'
     '[[devices.frame.fields]]\noffset = 2\nwidth = 2'), "", "frame.fields[0].offset", "outside"),
    (('protocol = "frame"\n[devices.frame]\nlength = 4\nsync = [300]\n'
     '[[devices.frame.fields]]\noffset = 1\nwidth = 2'), "", "frame.sync[0]", "byte"),
    (('protocol = "frame"\n[devices.frame]\nlength = 3\nflag_mask = 0x0C\nflags = [0, 4, 8]\n'
     '[[devices.frame.fields]]\noffset = 0\nwidth = 3'), "", "frame.flag_mask", "high bits"),
    (('protocol = "frame"\n[devices.frame]\nlength = 4\nsync = [170]\nparity = 1\n'
     '[[devices.frame.fields]]\noffset = 1\nwidth = 2'), "", "frame.parity", "unknown key"),
    (('protocol = "frame"\n[devices.frame]\nlength = 6\nsync = [170]\n[[devices.frame.fields]]\n'
     'offset = 1\nwidth = 2\n[[devices.frame.fields]]\noffset = 3\nwidth = 2'), "",
     "frame.fields", "2 field(s) for 1 channel"),
])
def test_config_errors_name_file_key_and_reason(dev, ch, key, why):
    with pytest.raises(ConfigError) as err:
        _parse(dev, ch)
    msg = str(err.value)
    assert msg.startswith(f"site.toml: devices[0].{key}"), msg
    assert why in msg, msg


def test_sim_format_must_print_what_the_pattern_reads():
    text = DEV.replace('kind = "serial"\nport = "/dev/ttyUSB0"', 'kind = "sim_serial"')
    ok = text.format(dev=ASCII + '\nsim_format = "  {0} mm\\r\\n"', ch='unit = "mm"')
    (d,) = parse_devices(tomllib.loads(ok)["devices"], "site.toml")
    assert d.serial_format.sim_format == "  {0} mm\r\n"
    for bad, why in (('"{0} cm\\r\\n"', "not one record"), ('"{1}"', "cannot format"),
                     ('"{0}\\n{0}\\n"', "not one record")):
        with pytest.raises(ConfigError, match=f"devices\\[0\\].sim_format: .*{why}"):
            parse_devices(tomllib.loads(text.format(dev=ASCII + f"\nsim_format = {bad}",
                                                    ch=""))["devices"], "site.toml")
    with pytest.raises(ConfigError, match="devices\\[0\\].sim_format: missing"):
        parse_devices(tomllib.loads(text.format(dev=ASCII, ch=""))["devices"], "site.toml")


def test_can_channel_unit_from_the_dbc_signal():
    base = ('[[devices]]\nid = "c"\nkind = "can"\ninterface = "virtual"\nchannel = "x"\n'
            'rate_hz = 100.0\n[[devices.channels]]\nmessage = "DISP_A"\nsignal = "Disp1"\n'
            'name = "w:s1"\n')
    (d,) = parse_devices(tomllib.loads(base)["devices"], "site.toml")  # DBC says mm
    assert d.channels[0].scale == 1e-3 and d.channels[0].unit == "mm"
    (d,) = parse_devices(tomllib.loads(base + 'unit = "mm"\nscale = 1e-3')["devices"], "s.toml")
    assert d.channels[0].scale == 1e-3
    with pytest.raises(ConfigError, match=r"site.toml: devices\[0\].channels\[0\].unit: 'um' "
                                          r"contradicts the device: DBC signal 'Disp1' is in 'mm'"):
        parse_devices(tomllib.loads(base + 'unit = "um"')["devices"], "site.toml")
    with pytest.raises(ConfigError, match=r"site.toml: devices\[0\].channels\[0\].unit \(DBC "
                                          r"signal 'Disp1' is in 'mm'\).*says otherwise"):
        parse_devices(tomllib.loads(base + "scale = 1.0")["devices"], "site.toml")


def test_pty_ascii_with_device_time_is_device_timed():
    """An ascii device with a timestamp group runs on its own clock (s → µs), like plain_ts."""
    from acquire.serial.adapter import SerialAdapter
    from acquire.serial.simulated import SimulatedSerialSensor
    from pipeline.core.site.devices import ChannelSpec, DeviceSpec
    from tests.support.adapters import collect, no_leaks

    fmt = parse_ascii({"pattern": r"(\S+)\s+t=(\S+)", "timestamp_group": 2,
                       "sim_format": "{0} t={t}\n"}, "t.toml", "devices[0]", 1, True)
    vals = np.linspace(-0.01, 0.01, 400)
    with no_leaks():
        sim = SimulatedSerialSensor(vals, 200.0, "ascii", scale=1e-3, fmt=fmt, decimals=9,
                                    faults={100: "malformed"})
        spec = DeviceSpec(id="d", kind="serial", rate_hz=200.0, block_size=50, port=sim.port_path,
                          protocol="ascii", serial_format=fmt,
                          channels=(ChannelSpec("w:s1", scale=1e-3),))
        try:
            ad = SerialAdapter(spec)
            ad.open()
            sim.start()
            got = collect(ad, 400)
        finally:
            sim.close()
    blocks = got.channel("w:s1")
    assert {b.time_source for b in blocks} == {"device"}
    assert ad.stats.lines_or_frames_rejected == {"malformed": 1}
    np.testing.assert_allclose(got.values("w:s1"), np.delete(vals, 100), atol=1e-12)
    # the device clock puts the lost sample's gap exactly at 100 / 200 Hz after sample 0
    gaps = got.kind("gap")
    assert [g.data["missing"] for g in gaps] == [1]
    assert round((gaps[0].data["end_ns"] - blocks[0].start_ns) / 1e6) == 505
