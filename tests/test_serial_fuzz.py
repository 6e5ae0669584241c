"""Fuzzing the described serial parsers (ascii, frame, optoNCDT): 10 000 inputs each -- random
bytes and mutated valid streams -- never raise, give the same result however the stream is
split (every other input is also fed in random pieces), and account for every byte (frames) or every record (ascii)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from acquire.serial.ascii import AsciiParser
from acquire.serial.frames import FrameParser, encode_frames
from acquire.serial.protocols import Conversion, ParseResult
from pipeline.core.site.serial_formats import optoncdt, parse_ascii, parse_frame, record_end

N_INPUTS = 10_000
CONVS = {0: Conversion(1e-3, lo=-1.0, hi=1.0), 1: Conversion()}


def _run(parser, data: bytes, cuts: list[int]) -> ParseResult:
    parts, prev = [], 0
    for c in sorted(cuts) + [len(data)]:
        parts.append(parser.feed(data[prev:c]))
        prev = c
    parts.append(parser.flush())
    return ParseResult.concat(parts)


def _mutate(rng: np.random.Generator, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 6))):
        op = int(rng.integers(0, 3))
        i = int(rng.integers(0, len(b) + 1))
        if op == 0 and b:  # flip a byte
            b[min(i, len(b) - 1)] ^= int(rng.integers(1, 256))
        elif op == 1:  # insert junk
            b[i:i] = rng.bytes(int(rng.integers(1, 4)))
        elif b:  # lose bytes
            del b[i:i + int(rng.integers(1, 3))]
    return bytes(b)


def _inputs(rng: np.random.Generator, valid: list[bytes]):
    """N_INPUTS inputs: a third random bytes, the rest mutated valid streams."""
    for k in range(N_INPUTS):
        if k % 3 == 0:
            yield rng.bytes(int(rng.integers(0, 120)))
        else:
            yield _mutate(rng, valid[k % len(valid)])


def _check(make, data: bytes, rng: np.random.Generator, split: bool = True) -> ParseResult:
    ref = _run(make(), data, [])
    if not split:
        return ref
    cuts = rng.integers(0, len(data) + 1, size=int(rng.integers(1, 4))).tolist()
    got = _run(make(), data, cuts)
    np.testing.assert_array_equal(ref.values, got.values)
    np.testing.assert_array_equal(ref.heads, got.heads)
    assert ref.rejects == got.rejects
    assert all(r.raw for r in ref.rejects)
    return ref


ASCII_FORMATS = {
    "unit": (r"([-+]?\d+(?:[.,]\d+)?)\s*mm", {}, "  {:.4f} mm\r\n"),
    "comma": (r"([-+]?\d+(?:,\d+)?)", {"decimal": ",", "terminator": ";"}, "{:.4f};"),
    "time": (r"T(\S+) ([-+]?\d+\.\d+)", {"timestamp_group": 1}, "T{t:.6f} {:.4f}\n"),
}


def test_fuzz_ascii():
    """10 000 inputs over the three formats (a unit suffix; decimal comma and ';'; a time)."""
    rng = np.random.default_rng(2026)
    cases = []
    for pattern, kw, line in ASCII_FORMATS.values():
        fmt = parse_ascii({"pattern": pattern, **kw}, "f.toml", "devices[0]", 1, False)
        valid = []
        for _ in range(50):
            vals = rng.uniform(-900, 900, int(rng.integers(1, 12)))
            text = "".join(line.format(v, t=i * 1e-3) for i, v in enumerate(vals))
            valid.append((text.replace(".", ",") if fmt.decimal == "," else text).encode())
        cases.append((fmt, valid))
    t0 = time.process_time()
    n_values = n_rejects = 0
    for k, data in enumerate(_inputs(rng, cases[0][1] + cases[1][1] + cases[2][1])):
        fmt = cases[k % 3][0]
        r = _check(lambda: AsciiParser(fmt, CONVS, 24), data, rng, k % 2 == 0)  # noqa: B023 - called here
        # every record that is not blank is a value or a reject, one each
        records = [x for x in record_end(fmt.terminator).split(data) if x.strip(b" \t")]
        assert r.values.size + len(r.rejects) == len(records), (data, r)
        n_values += r.values.size
        n_rejects += len(r.rejects)
    elapsed = time.process_time() - t0  # CPU time: other jobs on the machine do not count
    assert n_values > 5_000 and n_rejects > 5_000  # both paths were exercised
    assert elapsed < 20.0, elapsed


FRAMES = {
    "optoncdt": [lambda: optoncdt(50.0)],
    "frame": [lambda: parse_frame({"length": 7, "sync": [0xAA], "checksum": "crc16_modbus",
                                   "fields": [{"offset": 1, "width": 2, "signed": True},
                                              {"offset": 3, "width": 2, "byte_order": "big"}]},
                                  "f.toml", "devices[0].frame"),
              lambda: parse_frame({"length": 4, "flag_mask": 0x80, "flags": [0x80, 0, 0, 0],
                                   "checksum": "xor",
                                   "fields": [{"offset": 0, "width": 3, "error_above": 2**20}]},
                                  "f.toml", "devices[0].frame")],
}


@pytest.mark.parametrize("name", list(FRAMES))
def test_fuzz_frames(name):
    """optoNCDT: 10 000 inputs; frame: 10 000 over two descriptions (sync + CRC-16/MODBUS,
    two fields; flag bits + xor + an error code)."""
    rng = np.random.default_rng(9)
    fmts = [make() for make in FRAMES[name]]
    valid = [encode_frames(fmt, rng.integers(0, 70000, size=(int(rng.integers(1, 20)),
                                                             len(fmt.fields)))).tobytes()
             for fmt in fmts for _ in range(50)]
    t0 = time.process_time()
    kinds: set[str] = set()
    for k, data in enumerate(_inputs(rng, valid)):
        fmt = fmts[(k % len(valid)) // 50]
        r = _check(lambda: FrameParser(fmt, CONVS), data, rng, k % 2 == 0)  # noqa: B023 - called here
        # every byte is in an accepted frame or in a reject's raw bytes; the value rejects of
        # one frame (range, error code) share its bytes: each frame counts once
        nf = len(fmt.fields)
        heads = r.values.size + sum(1 for x in r.rejects if x.head is not None)
        assert heads % nf == 0
        junk = sum(len(x.raw) for x in r.rejects if x.head is None)
        assert junk + heads // nf * fmt.length == len(data), (data, r)
        kinds.update(x.reason for x in r.rejects)
    assert time.process_time() - t0 < 20.0
    assert {"sync", "truncated"} <= kinds
    assert {"checksum", "saturated"} <= kinds if name == "frame" else "alarm" in kinds
