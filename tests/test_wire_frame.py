"""Wire format of a device's frame: protobuf ``bridgeid.FrameBlock``; the spliced encoder gives
protobuf's own bytes, the decoder (cached layouts) gives back every field bit for bit, and a
standard tool reads it from the schema stored in MCAP alone."""

from __future__ import annotations

import io

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from pipeline.core import topics
from pipeline.core.block import FrameBlock
from pipeline.core.errors import DataError
from pipeline.core.wire_frame import FrameMessage, decode_frame, encode_frame
from pipeline.service.recorder import LoggingSettings, McapRecorder
from tests.support.oracles import encode_frame_reference

T0 = 1_700_000_000_123_456_789


def _frame(n_ch: int, n: int, seed: int = 0, names=None, **kw) -> FrameBlock:
    rng = np.random.default_rng(seed)
    names = names or tuple(f"w:s{k}" for k in range(n_ch))
    args = {"source": "dev1", "start_ns": T0, "rate_hz": 1000.0, "channels": names,
            "units": tuple("m" if k % 3 else "" for k in range(n_ch)),
            "values": rng.standard_normal((n_ch, n)), "seq": 7, "time_source": "device"}
    args.update(kw)
    return FrameBlock(**args)


def _same(a: FrameBlock, b: FrameBlock) -> None:
    assert (a.source, a.start_ns, a.rate_hz, a.seq, a.time_source, a.channels, a.units) == (
        b.source, b.start_ns, b.rate_hz, b.seq, b.time_source, b.channels, b.units)
    assert a.values.shape == b.values.shape and a.values.dtype == np.float64
    assert a.values.view(np.uint64).tolist() == b.values.view(np.uint64).tolist()


@pytest.mark.parametrize("n_ch,n,one_unit", [(1, 0, False), (1, 1, False), (3, 100, False),
                                              (120, 10, False), (0, 5, False), (1100, 3, False),
                                              (1100, 3, True)])
def test_spliced_encoder_is_byte_identical_to_protobuf(n_ch: int, n: int, one_unit: bool) -> None:
    # mixed units: a run per channel; one unit and 1100 channels: names of 4 to 7 characters,
    # four runs of one stride each
    f = _frame(n_ch, n, seed=n_ch, **({"units": ("m",) * n_ch} if one_unit else {}))
    data = encode_frame(f)
    assert data == encode_frame_reference(f)
    _same(decode_frame(data), f)
    _same(decode_frame(data), f)  # again, from the cached layout


@settings(max_examples=150, deadline=None)
@given(
    names=st.lists(st.text(max_size=12), max_size=8, unique=True),
    n=st.integers(min_value=0, max_value=40),
    start_ns=st.integers(min_value=-(2**63), max_value=2**63 - 1),
    seq=st.integers(min_value=0, max_value=2**64 - 1),
    rate=st.floats(min_value=1e-3, max_value=1e7),
    unit=st.sampled_from(["", "m", "N", "µm"]),
    seed=st.integers(min_value=0, max_value=2**32 - 1),
)
def test_encode_matches_reference_and_round_trips(names, n, start_ns, seq, rate, unit, seed):
    rng = np.random.default_rng(seed)
    raw = rng.integers(0, 2**64, size=(len(names), n), dtype=np.uint64)  # NaN payloads too
    f = FrameBlock("src", start_ns, rate, tuple(names), (unit,) * len(names),
                   raw.view(np.float64), seq)
    data = encode_frame(f)
    assert data == encode_frame_reference(f)
    _same(decode_frame(data), f)


def test_a_cached_layout_is_not_taken_for_another_of_the_same_size() -> None:
    a = _frame(4, 10, names=("w:a1", "w:a2", "w:a3", "w:a4"))
    b = _frame(4, 10, names=("w:b1", "w:b2", "w:b3", "w:b4"), seed=1)
    c = _frame(4, 10, names=("w:a1", "w:a2", "w:a3", "w:a4"), seed=2,
               units=("m", "m", "N", "m"))
    for f in (a, b, c, a, b, c):
        _same(decode_frame(encode_frame(f)), f)


def test_other_valid_encodings_decode_too() -> None:
    """Another encoder may write the samples unpacked or the header after the channels."""
    f = _frame(3, 4, seed=3)
    chans = b""
    for name, unit, row in zip(f.channels, f.units, f.values):
        inner = bytes([0x0A, len(name)]) + name.encode() + (
            bytes([0x12, len(unit)]) + unit.encode() if unit else b"")
        inner += b"".join(b"\x19" + v.tobytes() for v in row)  # field 3, wire type 1, unpacked
        chans += bytes([0x3A, len(inner)]) + inner
    head = FrameMessage(source=f.source, start_ns=f.start_ns, rate_hz=f.rate_hz, seq=f.seq,
                        n=f.n, time_source=f.time_source).SerializeToString()
    for data in (head + chans, chans + head):
        _same(decode_frame(data), f)


def test_bad_frames_raise_data_error() -> None:
    with pytest.raises(DataError, match="bridgeid.FrameBlock"):
        decode_frame(b"\x3a\xff\xff\xff\x0f\x01")
    f = _frame(2, 5)
    msg = FrameMessage.FromString(encode_frame(f))
    msg.n = 6
    with pytest.raises(DataError, match="n = 6"):
        decode_frame(msg.SerializeToString())
    with pytest.raises(DataError, match="rate_hz"):
        decode_frame(b"")
    with pytest.raises(DataError, match="dev1"):
        encode_frame(_frame(1, 2, seq=-1))


def test_schema_in_registry_decodes_with_a_fresh_pool_as_a_tool_would() -> None:
    spec = topics.topic_spec("frame")
    assert (spec.schema_name, spec.schema_encoding, spec.message_encoding) == (
        "bridgeid.FrameBlock", "protobuf", "protobuf")
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(spec.schema_data).file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(spec.schema_name))
    f = _frame(3, 5, seed=4)
    as_json = json_format.MessageToDict(cls.FromString(encode_frame(f)))
    assert as_json["source"] == "dev1" and as_json["n"] == 5
    assert [c["name"] for c in as_json["channels"]] == list(f.channels)
    assert as_json["channels"][1]["values"] == f.values[1].tolist()  # a plottable array


def test_frames_in_mcap_read_by_mcap_protobuf_support(tmp_path) -> None:
    settings_ = LoggingSettings(flush_interval_s=0, fsync=False)
    frames = [_frame(3, 50, seed=s, seq=s, start_ns=T0 + s * 50_000_000) for s in range(4)]
    with McapRecorder(tmp_path, "a9", '[site]\nname = "a9"\n', "test", settings_) as rec:
        for f in frames:
            rec.write_frame(f)
        path = rec.current_path
    with open(path, "rb") as fh:
        got = [(c.topic, m.publish_time, m.sequence, list(p.channels[2].values))
               for _, c, m, p in make_reader(
                   io.BytesIO(fh.read()), decoder_factories=[DecoderFactory()]
               ).iter_decoded_messages()]
    assert got == [("/frame/dev1", f.start_ns, f.seq, f.values[2].tolist()) for f in frames]
