"""Wire format: protobuf sample blocks (fast encoder == protobuf), JSON events/results, previews."""

from __future__ import annotations

import json

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.core import topics, wire
from pipeline.core.block import Event, SampleBlock
from pipeline.core.errors import DataError
from tests.support.oracles import encode_block_reference


def _block(rng: np.random.Generator, n: int, **kw) -> SampleBlock:
    args = {"channel": "w:s4", "start_ns": 1_700_000_000_123_456_789, "rate_hz": 1000.0,
            "values": rng.standard_normal(n), "seq": 7, "units": "m", "source": "sim0",
            "time_source": "device"}
    args.update(kw)
    return SampleBlock(**args)


@pytest.mark.parametrize("n", [0, 1, 2, 100, 1000, 5000])
def test_fast_encoder_is_byte_identical_to_protobuf(n: int) -> None:
    rng = np.random.default_rng(n)
    b = _block(rng, n)
    assert wire.encode_block(b) == encode_block_reference(b)


@settings(max_examples=200, deadline=None)
@given(
    values=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), max_size=300),
    start_ns=st.integers(min_value=-(2**63), max_value=2**63 - 1),
    seq=st.integers(min_value=0, max_value=2**64 - 1),
    rate=st.floats(min_value=1e-3, max_value=1e7),
    channel=st.text(max_size=20),
    units=st.sampled_from(["", "m", "N", "1"]),
)
def test_encode_matches_reference_and_round_trips(values, start_ns, seq, rate, channel, units):
    b = SampleBlock(channel=channel, start_ns=start_ns, rate_hz=rate,
                    values=np.array(values, dtype=np.float64), seq=seq, units=units)
    data = wire.encode_block(b)
    assert data == encode_block_reference(b)
    d = wire.decode_block(data)
    assert (d.channel, d.start_ns, d.rate_hz, d.seq, d.units) == (channel, start_ns, rate, seq,
                                                                  units)
    assert d.values.dtype == np.float64
    # Bit-exact, NaN payloads included.
    assert d.values.view(np.uint64).tolist() == b.values.view(np.uint64).tolist()


def test_decode_block_keeps_every_field() -> None:
    b = _block(np.random.default_rng(1), 100)
    d = wire.decode_block(wire.encode_block(b))
    assert d.source == "sim0" and d.time_source == "device" and d.end_ns == b.end_ns
    np.testing.assert_array_equal(d.values, b.values)


def test_schema_in_registry_decodes_with_a_fresh_protobuf_pool() -> None:
    """What a standard tool does: build the type from the stored FileDescriptorSet alone."""
    spec = topics.topic_spec("raw")
    assert (spec.schema_name, spec.schema_encoding, spec.message_encoding) == (
        "bridgeid.SampleBlock", "protobuf", "protobuf")
    fds = descriptor_pb2.FileDescriptorSet.FromString(spec.schema_data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(spec.schema_name))
    b = _block(np.random.default_rng(2), 50)
    msg = cls.FromString(wire.encode_block(b))
    assert msg.channel == "w:s4" and msg.seq == 7 and msg.start_ns == b.start_ns
    np.testing.assert_array_equal(np.array(msg.values), b.values)
    field = pool.FindMessageTypeByName(spec.schema_name).fields_by_name["values"]
    assert field.is_packed


def test_decode_garbage_raises_data_error() -> None:
    with pytest.raises(DataError, match="bridgeid.SampleBlock"):
        wire.decode_block(b"\x42\xff\xff\xff\x0f\x01")
    # rate_hz absent (0) is not a valid block
    with pytest.raises(DataError, match="rate_hz"):
        wire.decode_block(b"")


def test_negative_seq_is_refused_with_the_channel_named() -> None:
    b = _block(np.random.default_rng(3), 3, seq=-1)
    with pytest.raises(DataError, match="w:s4"):
        wire.encode_block(b)


def test_event_round_trip_with_raw_bytes() -> None:
    e = Event(kind="rejected", time_ns=1_700_000_000_000_000_001, source="serial0",
              channel="w:s4", data={"line": 12, "why": "bad checksum"}, raw=bytes(range(256)))
    data = wire.encode_event(e)
    obj = json.loads(data)
    assert set(obj) == set(wire.JSON_SCHEMAS["bridgeid.Event"]["required"])
    assert wire.decode_event(data) == e


def test_decode_event_rejects_bad_fields() -> None:
    good = json.loads(wire.encode_event(Event("axle", 5)))
    for key, bad in [("time_ns", 1.5), ("raw_b64", "@@@"), ("data", [1])]:
        obj = dict(good, **{key: bad})
        with pytest.raises(DataError, match=key):
            wire.decode_event(json.dumps(obj).encode())
    with pytest.raises(DataError, match="missing"):
        wire.decode_event(b'{"kind": "axle"}')
    with pytest.raises(DataError, match="JSON"):
        wire.decode_event(b"\x80not json")


def test_encode_json_numpy_values_and_refusals() -> None:
    data = wire.encode_json({"EI": np.float64(2.5e10), "n": np.int64(3),
                             "w0": np.array([1.0, 2.0]), "ok": np.bool_(True)},
                            "bridgeid.Result")
    assert wire.decode_json(data) == {"EI": 2.5e10, "n": 3, "w0": [1.0, 2.0], "ok": True}
    with pytest.raises(DataError, match="non-finite"):
        wire.encode_json({"EI": float("nan")}, "bridgeid.Result")
    with pytest.raises(DataError, match="unknown JSON schema"):
        wire.encode_json({}, "bridgeid.Nope")
    with pytest.raises(DataError, match="object"):
        wire.encode_json({"x": object()}, "bridgeid.Status")
    with pytest.raises(DataError, match="expected an object"):
        wire.decode_json(b"[1, 2]")


@pytest.mark.parametrize("n,factor", [(1000, 10), (1000, 7), (5, 1), (3, 10), (0, 4)])
def test_preview_against_numpy_oracle(n: int, factor: int) -> None:
    rng = np.random.default_rng(n + factor)
    b = _block(rng, n)
    p = wire.preview_block(b, factor)
    nb = -(-n // factor)
    assert len(p["min"]) == len(p["max"]) == len(p["mean"]) == nb
    for i in range(nb):
        seg = b.values[i * factor:(i + 1) * factor]
        assert p["min"][i] == seg.min() and p["max"][i] == seg.max()
        assert p["mean"][i] == pytest.approx(seg.mean(), rel=1e-12)
    assert p["rate_hz"] == b.rate_hz / factor and p["start_ns"] == b.start_ns
    assert wire.decode_json(wire.encode_preview(b, factor)) == p


def test_preview_ignores_nan_and_gives_null_for_empty_bins() -> None:
    b = SampleBlock("w:s4", 0, 10.0, np.array([1.0, np.nan, np.nan, np.nan, 3.0]), 0)
    p = wire.preview_block(b, 2)
    assert p["min"] == [1.0, None, 3.0] and p["mean"] == [1.0, None, 3.0]
    with pytest.raises(DataError, match="factor"):
        wire.preview_block(b, 0)


def test_topic_registry_and_mcap_topics() -> None:
    assert set(topics.TOPICS) == {"raw", "frame", "event", "result", "status", "preview"}
    assert topics.mcap_topic("raw", "w:s4") == "/raw/w:s4"
    assert topics.mcap_topic("event") == "/event"
    for kind, ch in [("raw", "w:s4"), ("frame", "dev1"), ("preview", "e:g1/x"), ("result", ""),
                     ("status", "")]:
        assert topics.parse_mcap_topic(topics.mcap_topic(kind, ch)) == (kind, ch)
    for spec in topics.TOPICS.values():
        if spec.message_encoding == "json":
            assert spec.schema_encoding == "jsonschema"
            assert json.loads(spec.schema_data)["title"] == spec.schema_name
    with pytest.raises(DataError, match="needs a channel"):
        topics.mcap_topic("raw")
    with pytest.raises(DataError, match="unknown topic kind"):
        topics.parse_mcap_topic("/bogus")
    with pytest.raises(DataError, match="takes no channel"):
        topics.parse_mcap_topic("/event/x")
