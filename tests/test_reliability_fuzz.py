"""Property-based fuzzing of every parser: ≥ 10 000 inputs each.

Parsers fuzzed: the serial line protocols (``keyence``, ``plain``, ``plain_ts``), the binary
framed protocol, the CAN frame decode path (frames on a python-can virtual bus into the real
:class:`~acquire.can.adapter.CanAdapter`), ``wire.decode_block`` / ``decode_event`` /
``decode_json``, the site TOML parser with the validators of its ``[[devices]]``, ``[zenoh]`` and
``[logging]`` tables, and the CSV reader.

Every run is deterministic (``derandomize=True``, no example database). One hypothesis example
carries a batch of inputs, so 10 000 inputs cost far fewer hypothesis examples; the number of
inputs actually parsed is counted and asserted. A parser must never raise anything but the
project's errors, and what it accepts must satisfy its invariants; the rejects are counted by
reason. Figures (inputs, rejects, inputs/s) are printed: run with ``-s`` to see them.
"""

from __future__ import annotations

import time
import uuid
from collections import Counter
from importlib import resources

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from acquire.can.adapter import CanAdapter
from acquire.serial.protocols import FRAME_LEN, Conversion, encode_frame, make_parser
from pipeline.core import wire
from pipeline.core.block import Event, SampleBlock
from pipeline.core.csvdata import read_csv
from pipeline.core.errors import ConfigError, DataError
from pipeline.core.site.config import parse_site
from pipeline.core.site.devices import ChannelSpec, DeviceSpec

MIN_INPUTS = 10_000
FUZZ = settings(max_examples=1_000, derandomize=True, database=None, deadline=None,
                suppress_health_check=list(HealthCheck))
FIGURES: dict[str, dict] = {}

LINE_REASONS = {"malformed", "overlong", "truncated", "saturated", "alarm", "nonfinite",
                "unknown_head"}
BINARY_REASONS = {"sync", "checksum", "truncated", "saturated", "nonfinite", "unknown_head"}


def _report(name: str, inputs: int, rejects: Counter, seconds: float) -> None:
    FIGURES[name] = {"inputs": inputs, "rejected": dict(rejects), "s": seconds}
    print(f"\nFUZZ {name}: {inputs} inputs in {seconds:.2f} s ({inputs / seconds:,.0f} inputs/s);"
          f" rejected {sum(rejects.values())}: {dict(sorted(rejects.items()))}")
    assert inputs >= MIN_INPUTS, (name, inputs)


# ---- serial line protocols --------------------------------------------------------------

_PREFIX = {
    "keyence": [b"M0,", b"M1,", b"M7,", b"M999,", b"M,", b"M00,", b"M-1,"],
    "plain": [b"D", b"D ", b"d"],
    "plain_ts": [b"T0,D", b"T4294967295,D", b"T12345678,D", b"T99999999999,D", b"T,D",
                 b"T1;D"],
}
_TOKENS = [b"+FFFFFFF", b"-FFFFFFFF", b"XXXXXXXX", b"nan", b"-inf", b"+Infinity", b"1e999",
           b"-1e-999", b"+", b"", b".", b"1.", b".5", b"1e5e5", b"0x10", b"\x00", b"\xff\xfe"]


def _number() -> st.SearchStrategy[bytes]:
    return st.one_of(
        st.floats(allow_nan=True, allow_infinity=True, width=64).map(lambda v: repr(v).encode()),
        st.integers(-10**12, 10**12).map(lambda v: f"{v:+d}".encode()),
        st.decimals(places=6, allow_nan=False, allow_infinity=False).map(
            lambda d: f"{d:+f}".encode()),
        st.sampled_from(_TOKENS),
        st.binary(max_size=12),
    )


def _line(protocol: str) -> st.SearchStrategy[bytes]:
    prefix = st.one_of(st.sampled_from(_PREFIX[protocol]), st.binary(max_size=6))
    body = st.builds(lambda p, v: p + v, prefix, _number())
    term = st.sampled_from([b"\r", b"\n", b"\r\n", b"", b"\n\n", b"\r\r\n"])
    return st.builds(lambda b, t: b + t, st.one_of(body, st.binary(max_size=80)), term)


def _stream(protocol: str) -> st.SearchStrategy[list[bytes]]:
    # one input = one stream (a list of lines, fed in chunks the lines fall into)
    return st.lists(st.lists(_line(protocol), max_size=14), min_size=10, max_size=10)


def _nonempty_lines(data: bytes) -> int:
    return sum(1 for ln in data.replace(b"\r", b"\n").split(b"\n") if ln)


@pytest.mark.parametrize("protocol", ["keyence", "plain", "plain_ts"])
def test_fuzz_line_protocols(protocol: str) -> None:
    convs = {0: Conversion(1e-3, 0.0, -0.5, 0.5), 1: Conversion(1.0), 7: Conversion(-2.0, 1.0)}
    rejects: Counter = Counter()
    n = [0]

    @FUZZ
    @given(streams=_stream(protocol), max_line=st.sampled_from([16, 64, 256]))
    def run(streams: list[list[bytes]], max_line: int) -> None:
        for lines in streams:
            p = make_parser(protocol, convs, max_line)
            res = [p.feed(ln) for ln in lines] + [p.flush()]
            data = b"".join(lines)
            values = np.concatenate([r.values for r in res])
            rej = [j for r in res for j in r.rejects]
            # every non-empty line is exactly one accepted value or one reject
            assert values.size + len(rej) == _nonempty_lines(data)
            assert np.isfinite(values).all()
            heads = np.concatenate([r.heads for r in res])
            for h, c in convs.items():
                v = values[heads == h]
                assert ((v >= c.lo) & (v <= c.hi)).all()
            assert set(heads.tolist()) <= set(convs)
            for j in rej:
                assert j.reason in LINE_REASONS and j.raw and len(j.raw) <= max_line
                rejects[j.reason] += 1
            n[0] += 1

    t0 = time.perf_counter()
    run()
    _report(protocol, n[0], rejects, time.perf_counter() - t0)


# ---- binary framed protocol -------------------------------------------------------------

def _frame() -> st.SearchStrategy[bytes]:
    good = st.builds(encode_frame, st.integers(0, 3), st.integers(0, 2**32 - 1),
                     st.one_of(st.integers(-2**31, 2**31 - 1),
                               st.sampled_from([2**31 - 1, -2**31, 0])))

    def corrupt(f: bytes, i: int, x: int) -> bytes:
        b = bytearray(f)
        b[i % len(b)] ^= x or 1
        return bytes(b)

    bad = st.builds(corrupt, good, st.integers(0, FRAME_LEN - 1), st.integers(0, 255))
    cut = st.builds(lambda f, k: f[:k], good, st.integers(0, FRAME_LEN - 1))
    return st.one_of(good, good, bad, cut, st.binary(max_size=30),
                     st.sampled_from([b"\xaa", b"\xaa\x09", b"\xaa\xaa\x09"]))


def test_fuzz_binary_protocol() -> None:
    convs = {0: Conversion(1e-7, 0.0, -0.1, 0.1), 1: Conversion(1e-3), 2: Conversion(1.0)}
    rejects: Counter = Counter()
    n = [0]

    @FUZZ
    @given(streams=st.lists(st.lists(_frame(), max_size=16), min_size=10, max_size=10))
    def run(streams: list[list[bytes]]) -> None:
        for frames in streams:
            p = make_parser("binary", convs)
            res = [p.feed(f) for f in frames] + [p.flush()]
            data = b"".join(frames)
            values = np.concatenate([r.values for r in res])
            rej = [j for r in res for j in r.rejects]
            # every byte is accounted for: 12 per accepted frame, the rest in the rejects
            assert FRAME_LEN * values.size + sum(len(j.raw) for j in rej) == len(data)
            assert np.isfinite(values).all()
            for j in rej:
                assert j.reason in BINARY_REASONS and j.raw
                rejects[j.reason] += 1
            n[0] += 1

    t0 = time.perf_counter()
    run()
    _report("binary", n[0], rejects, time.perf_counter() - t0)


# ---- CAN frame decode path --------------------------------------------------------------

CAN_CHANNELS = (
    ChannelSpec("w:s1", scale=1e-3, range=(-0.5, 0.5), message="DISP_A", signal="Disp1"),
    ChannelSpec("w:s2", scale=1e-3, message="DISP_A", signal="Disp2"),
    ChannelSpec("F:T1a1", scale=1e3, message="LOAD_T1A", signal="Axle1"),
    ChannelSpec("axle:det", message="AXLE_HIT", signal="Detector"),
)
CAN_REASONS = {"unknown_id", "error_frame", "remote_frame", "truncated", "malformed",
               "nonfinite", "saturated"}


def _can_frame() -> st.SearchStrategy[can.Message]:
    ids = st.one_of(st.sampled_from([256, 512, 768, 257, 0x7FF]), st.integers(0, 0x7FF),
                    st.integers(0, 0x1FFFFFFF))
    return st.builds(
        lambda i, ext, data, kind: can.Message(
            arbitration_id=i if ext or i <= 0x7FF else i & 0x7FF, is_extended_id=ext,
            data=b"" if kind == "error" else data, is_error_frame=kind == "error",
            is_remote_frame=kind == "remote", dlc=len(data) if kind != "error" else 0),
        ids, st.booleans(),
        st.binary(max_size=8), st.sampled_from(["data"] * 8 + ["error", "remote"]))


def test_fuzz_can_decode_path() -> None:
    bus_ch = f"fuzz-{uuid.uuid4().hex}"
    spec = DeviceSpec(id="can", kind="can", rate_hz=1000.0, channels=CAN_CHANNELS,
                      block_size=64, interface="virtual", can_channel=bus_ch)
    ad = CanAdapter(spec)
    ad.open()
    tx = can.Bus(interface="virtual", channel=bus_ch)
    n = [0]
    try:
        @FUZZ
        @given(frames=st.lists(_can_frame(), min_size=10, max_size=10))
        def run(frames: list[can.Message]) -> None:
            for f in frames:
                tx.send(f)
            items = ad.poll(0.5)  # the virtual bus queued every frame at send()
            for it in items:
                if isinstance(it, SampleBlock):
                    assert np.isfinite(it.values).all()
                    if it.channel == "w:s1":
                        assert (np.abs(it.values) <= 0.5).all()
                elif it.kind == "rejected":
                    assert it.data["reason"] in CAN_REASONS and len(it.raw) == 16
            n[0] += len(frames)

        t0 = time.perf_counter()
        run()
        seconds = time.perf_counter() - t0
    finally:
        tx.shutdown()
        ad.close()
    ad.drain()
    rejects = Counter(ad.stats.lines_or_frames_rejected)
    assert set(rejects) <= CAN_REASONS
    _report("can", n[0], rejects, seconds)


# ---- wire decoders ----------------------------------------------------------------------

def _block_bytes() -> st.SearchStrategy[bytes]:
    block = st.builds(
        lambda v, s, r, q: wire.encode_block(SampleBlock("w:s1", s, r, np.asarray(v), q)),
        st.lists(st.floats(width=64), max_size=20), st.integers(-2**62, 2**62),
        st.floats(1e-3, 1e6), st.integers(0, 2**40))

    def mutate(b: bytes, i: int, x: int, cut: int) -> bytes:
        if not b:
            return bytes([x])
        m = bytearray(b)
        m[i % len(m)] = x
        return bytes(m[: max(cut, 0) or len(m)])

    return st.one_of(block, st.builds(mutate, block, st.integers(0, 400), st.integers(0, 255),
                                      st.integers(0, 400)), st.binary(max_size=120))


def _json_bytes() -> st.SearchStrategy[bytes]:
    event = st.builds(lambda k, t, raw: wire.encode_event(Event(k, t, raw=raw)),
                      st.text(max_size=8), st.integers(0, 2**63 - 1), st.binary(max_size=16))
    texts = st.sampled_from([(b'{"kind":1,"time_ns":true,"source":"","channel":"","data":{},'
                             b'"raw_b64":"!!"}'), b"[]", b"null", b"1e999", b"NaN", b'{"a":NaN}',
                             b'{"__class__":"os.system"}', b"\x80abc", b'"\\ud800"',
                             (b'{"kind":"x","time_ns":1,"source":"","channel":"","data":[],'
                             b'"raw_b64":""}'), b"{" * 50 + b"}" * 50])

    def mutate(b: bytes, i: int, x: int) -> bytes:
        m = bytearray(b)
        if m:
            m[i % len(m)] = x
        return bytes(m)

    return st.one_of(event, texts, st.builds(mutate, event, st.integers(0, 300),
                                             st.integers(0, 255)), st.binary(max_size=80),
                     st.text(max_size=40).map(str.encode))


@pytest.mark.parametrize("which", ["decode_block", "decode_event", "decode_json"])
def test_fuzz_wire_decoders(which: str) -> None:
    decode = getattr(wire, which)
    gen = _block_bytes() if which == "decode_block" else _json_bytes()
    rejects: Counter = Counter()
    n = [0]

    @FUZZ
    @given(inputs=st.lists(gen, min_size=10, max_size=10))
    def run(inputs: list[bytes]) -> None:
        for data in inputs:
            try:
                out = decode(data)
            except DataError:
                rejects["DataError"] += 1
            else:
                if which == "decode_block":
                    assert isinstance(out, SampleBlock) and out.values.dtype == np.float64
                    assert out.rate_hz > 0
                elif which == "decode_event":
                    assert isinstance(out, Event) and isinstance(out.time_ns, int)
                    assert isinstance(out.raw, bytes) and isinstance(out.data, dict)
                else:
                    assert isinstance(out, dict)
            n[0] += 1

    t0 = time.perf_counter()
    run()
    _report(which, n[0], rejects, time.perf_counter() - t0)


# ---- site TOML (and the [[devices]], [zenoh], [logging] validators) --------------------

DEMO = resources.files("pipeline.sites").joinpath("demo.toml").read_text("utf-8")
_DEMO_LINES = DEMO.splitlines()
_TOML_VALUES = ["-1.0", "0", "0.0", "1e400", "-1e400", "nan", "inf", "-inf", '"x"', '""',
                "true", "[]", "[1.0, -2.0]", "[0.0, 0.0]", "{}", "{a = 1}", "1e-300", "3",
                "9999999999999999999", '"/dev/null"', '"tcp/0.0.0.0:7447"', "[\"tcp/a:1\"]",
                '"peer"', '"router"', '"sim_serial"', '"binary"', '"zstd"', "109.2", "-6.0",
                "218.4", "39.0", "[39.0, 0.0]", '["w:s4"]']


def _mutated_site() -> st.SearchStrategy[str]:
    line = st.integers(0, len(_DEMO_LINES) - 1)
    op = st.one_of(
        st.tuples(st.just("value"), line, st.sampled_from(_TOML_VALUES)),
        st.tuples(st.just("value"), line, st.text(max_size=12)),
        st.tuples(st.just("delete"), line, st.just("")),
        st.tuples(st.just("dup"), line, st.just("")),
        st.tuples(st.just("insert"), line, st.sampled_from(
            ["bogus = 1", "[zenoh]", "mode = \"client\"", "listen = [\"tcp/127.0.0.1:1\"]",
             "[logging]", "flush_interval_s = -1", "[[sensors]]", "id = \"s4\"", "x = 500.0",
             "[[structure.supports]]", "x = 39.0", "kind = \"pin\"", "[[devices]]",
             "kind = \"serial\"", "[[devices.channels]]", "name = \"w:s4\"", "rate_hz = 0"])),
    )

    def apply(ops: list[tuple[str, int, str]]) -> str:
        lines = list(_DEMO_LINES)
        for kind, i, v in ops:
            i %= len(lines) or 1
            if not lines:
                break
            if kind == "value" and "=" in lines[i]:
                lines[i] = lines[i].split("=", 1)[0] + "= " + v
            elif kind == "delete":
                del lines[i]
            elif kind == "dup":
                lines.insert(i, lines[i])
            elif kind == "insert":
                lines.insert(i, v)
        return "\n".join(lines) + "\n"

    return st.lists(op, min_size=1, max_size=4).map(apply)


def _validate_site(text: str) -> None:
    parse_site(text, "fuzz.toml")  # every section, devices, zenoh and logging included


def test_fuzz_site_toml() -> None:
    rejects: Counter = Counter()
    n = [0]

    @FUZZ
    @given(texts=st.lists(_mutated_site(), min_size=10, max_size=10))
    def run(texts: list[str]) -> None:
        for text in texts:
            try:
                _validate_site(text)
            except ConfigError as exc:
                assert "fuzz.toml" in str(exc)  # every error names the file
                rejects["ConfigError"] += 1
            n[0] += 1

    t0 = time.perf_counter()
    run()
    assert rejects["ConfigError"] > 1000  # the mutations do reach the validators
    _report("site_toml", n[0], rejects, time.perf_counter() - t0)


# ---- CSV reader --------------------------------------------------------------------------

_CELLS = ["0", "0.01", "1e-3", "-2", "nan", "inf", "", " ", "x", "1,2", '"3"', "1e400",
          "0x1", "\ufeff1", "1_0", "+.5"]


def _csv_text() -> st.SearchStrategy[str]:
    header = st.lists(st.sampled_from(["t", "w:s1", "e:g1", "F:T1a1", "x:T1", "w:", "q:s",
                                       "w:s1", "t ", ""]), min_size=1, max_size=4)

    def build(h: list[str], rows: list[list[str]], good: bool) -> str:
        if good:  # a valid record, then a mutation in some rows
            h = ["t", "w:s1"]
            rows = [[repr(0.01 * i), *r[:1]] for i, r in enumerate(rows)]
        return "\n".join([",".join(h)] + [",".join(r) for r in rows]) + "\n"

    rows = st.lists(st.lists(st.one_of(st.sampled_from(_CELLS), st.floats().map(repr)),
                             max_size=4), max_size=6)
    return st.one_of(st.builds(build, header, rows, st.booleans()), st.text(max_size=60))


def test_fuzz_csv_reader(tmp_path) -> None:
    rejects: Counter = Counter()
    n = [0]
    path = tmp_path / "fuzz.csv"

    @FUZZ
    @given(texts=st.lists(_csv_text(), min_size=10, max_size=10))
    def run(texts: list[str]) -> None:
        for text in texts:
            path.write_bytes(text.encode("utf-8", "surrogatepass"))
            try:
                rec = read_csv(path)
            except DataError as exc:
                assert str(path) in str(exc)
                rejects["DataError"] += 1
            else:
                assert rec.t.size >= 2 and np.all(np.diff(rec.t) > 0)
                assert all(np.isfinite(v).all() for v in rec.channels.values())
            n[0] += 1

    t0 = time.perf_counter()
    run()
    _report("csv", n[0], rejects, time.perf_counter() - t0)
