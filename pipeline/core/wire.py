"""The one wire format of bridgeid: the bytes published on Zenoh are the bytes written to MCAP.

Topic kinds and their encodings (the registry is :data:`pipeline.core.topics.TOPICS`):

``raw``      SampleBlock as protobuf ``bridgeid.SampleBlock`` (schema below, stored in every MCAP
             file as a ``FileDescriptorSet``, so ``mcap cat``, Foxglove and the
             ``mcap-protobuf-support`` decoder read it without this package).
``frame``    FrameBlock (a device's channels of one time) as protobuf ``bridgeid.FrameBlock``
             (:mod:`pipeline.core.wire_frame`).
``event``    Event as JSON (``bridgeid.Event``, JSON Schema stored in the file), raw bytes base64.
``result``   identification results as JSON (``bridgeid.Result``; free-form object).
``status``   pipeline / node status as JSON (``bridgeid.Status``; free-form object).
``preview``  decimated min/max/mean of a block as JSON (``bridgeid.Preview``) for a viewer.

Why protobuf ``repeated double`` (packed) for the samples rather than an opaque ``bytes`` field:
every protobuf tool (``mcap cat --json``, Foxglove, ``mcap-protobuf-support``) shows it as a
numeric array that can be plotted, and it is fast enough. Measured on this 2-core machine, one
thread (protobuf 7.37 upb, numpy 2.4; ``python -m benchmarks.bench_io`` prints current figures),
M samples/s:

=====================================  ============  =============
encoder / decoder                      100 samples   1000 samples
=====================================  ============  =============
encode ``msg.values.extend(ndarray)``      14            18
encode ``values=v.tolist()`` (protobuf)    19            35
encode spliced packed (used here)          41           467
encode alt. ``bytes values_le_f64``        88           623
decode ``np.array(msg.values)`` (used)     15           161
decode ``np.fromiter(msg.values)``         17            27
decode alt. ``bytes`` + ``frombuffer``     36           320
=====================================  ============  =============

(decode figures include building the SampleBlock.) At the 2 M samples/s end-to-end target with
100-sample blocks the chosen pair costs about 5 % (encode) + 13 % (decode) of one core; the
``bytes`` field would save a few percent but leave the samples opaque to every standard tool.

The *spliced* encoder: the header fields (1..7) are serialised by protobuf and the packed field 8
is appended by hand (tag ``0x42``, varint length, the little-endian float64 bytes). That is
exactly the bytes protobuf itself produces (fields are serialised in field-number order and a
packed double is its raw little-endian IEEE-754 bytes); ``tests/test_wire.py`` checks byte
equality against the protobuf reference encoder (``tests/support/oracles.py``) on random blocks. Same schema, 2-13x cheaper.

Times are integer nanoseconds. JSON numbers: ``time_ns`` exceeds 2**53, so JavaScript viewers lose
the last digits of it; MCAP's own log/publish times carry the exact value.
"""

from __future__ import annotations

import base64
import json
import math
import sys
from typing import Any

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError

from pipeline.core.block import Event, SampleBlock
from pipeline.core.errors import DataError
from pipeline.core.protobuf_bytes import file_descriptor_set, varint

__all__ = [
    "BLOCK_SCHEMA_NAME",
    "decode_block",
    "decode_event",
    "decode_json",
    "encode_block",
    "encode_event",
    "encode_json",
    "encode_preview",
    "preview_block",
]

BLOCK_SCHEMA_NAME = "bridgeid.SampleBlock"
_PROTO_FILE_NAME = "bridgeid/sample_block.proto"

# --------------------------------------------------------------------------------------------
# Protobuf schema, built at run time (no protoc).

_F = descriptor_pb2.FieldDescriptorProto
_BLOCK_FIELDS: tuple[tuple[str, int, int], ...] = (
    ("channel", 1, _F.TYPE_STRING),
    ("start_ns", 2, _F.TYPE_INT64),
    ("rate_hz", 3, _F.TYPE_DOUBLE),
    ("seq", 4, _F.TYPE_UINT64),
    ("units", 5, _F.TYPE_STRING),
    ("source", 6, _F.TYPE_STRING),
    ("time_source", 7, _F.TYPE_STRING),
)
_VALUES_FIELD_NUMBER = 8
# Tag of field 8 with wire type 2 (length-delimited, as used by packed repeated fields).
_VALUES_TAG = bytes([(_VALUES_FIELD_NUMBER << 3) | 2])


def _build_file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(
        name=_PROTO_FILE_NAME, package="bridgeid", syntax="proto3"
    )
    msg = fdp.message_type.add(name="SampleBlock")
    for name, number, ftype in _BLOCK_FIELDS:
        msg.field.add(name=name, number=number, type=ftype, label=_F.LABEL_OPTIONAL,
                      json_name=_json_name(name))
    values = msg.field.add(name="values", number=_VALUES_FIELD_NUMBER, type=_F.TYPE_DOUBLE,
                           label=_F.LABEL_REPEATED, json_name="values")
    values.options.packed = True
    return fdp


def _json_name(name: str) -> str:
    head, *rest = name.split("_")
    return head + "".join(p.title() for p in rest)


_FILE_PROTO = _build_file_descriptor()
_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(_FILE_PROTO)
BlockMessage = message_factory.GetMessageClass(_POOL.FindMessageTypeByName(BLOCK_SCHEMA_NAME))
"""The generated protobuf message class ``bridgeid.SampleBlock``."""


def _block_schema_data() -> bytes:
    return file_descriptor_set(_FILE_PROTO)


def _header(b: SampleBlock) -> bytes:
    try:
        return BlockMessage(
            channel=b.channel, start_ns=b.start_ns, rate_hz=b.rate_hz, seq=b.seq,
            units=b.units, source=b.source, time_source=b.time_source,
        ).SerializeToString()
    except (ValueError, TypeError) as exc:
        raise DataError(f"cannot encode block of channel {b.channel!r} seq {b.seq}: {exc}") from exc


_LITTLE = sys.byteorder == "little"


def encode_block(b: SampleBlock) -> bytes:
    """Encode a block as protobuf ``bridgeid.SampleBlock`` bytes (fast path, see module doc).

    Byte-identical to protobuf's own serialisation (tests/support/oracles.py).
    """
    head = _header(b)
    if b.values.shape[0] == 0:
        return head  # proto3 omits an empty packed field
    values = b.values if _LITTLE else b.values.astype("<f8")
    payload = values.tobytes()
    return b"".join((head, _VALUES_TAG, varint(len(payload)), payload))


def decode_block(data: bytes) -> SampleBlock:
    """Decode ``bridgeid.SampleBlock`` bytes into a SampleBlock (values as float64 numpy)."""
    msg = BlockMessage()
    try:
        msg.ParseFromString(bytes(data))
    except DecodeError as exc:
        raise DataError(f"cannot decode {BLOCK_SCHEMA_NAME} ({len(data)} bytes): {exc}") from exc
    try:
        return SampleBlock(
            channel=msg.channel, start_ns=msg.start_ns, rate_hz=msg.rate_hz,
            values=np.array(msg.values, dtype=np.float64), seq=msg.seq, units=msg.units,
            source=msg.source, time_source=msg.time_source,
        )
    except ValueError as exc:
        raise DataError(f"invalid {BLOCK_SCHEMA_NAME}: {exc}") from exc


# --------------------------------------------------------------------------------------------
# JSON messages (events, results, status, preview).

_EVENT_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "bridgeid.Event",
    "description": "Something that happened at one instant (axle hit, fault, rejected sample).",
    "type": "object",
    "properties": {
        "kind": {"type": "string"},
        "time_ns": {"type": "integer", "description": "ns since the Unix epoch"},
        "source": {"type": "string"},
        "channel": {"type": "string"},
        "data": {"type": "object"},
        "raw_b64": {"type": "string", "contentEncoding": "base64",
                    "description": "raw bytes that caused the event, base64"},
    },
    "required": ["kind", "time_ns", "source", "channel", "data", "raw_b64"],
    "additionalProperties": False,
}

_FREE_SCHEMA = {"$schema": "https://json-schema.org/draft/2020-12/schema", "type": "object"}

_RESULT_SCHEMA: dict[str, Any] = {
    **_FREE_SCHEMA,
    "title": "bridgeid.Result",
    "description": "An identification result (EI, uncertainty, residuals); fields set by the "
                   "identification stage. Non-finite numbers are not allowed.",
}

_STATUS_SCHEMA: dict[str, Any] = {
    **_FREE_SCHEMA,
    "title": "bridgeid.Status",
    "description": "Status of a node or the pipeline (state, counters, current log file).",
}

_PREVIEW_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "bridgeid.Preview",
    "description": "Decimated preview of one SampleBlock: per bin of `factor` samples the min, "
                   "max and mean; the last bin may hold fewer samples.",
    "type": "object",
    "properties": {
        "channel": {"type": "string"},
        "start_ns": {"type": "integer"},
        "rate_hz": {"type": "number", "description": "rate of the preview bins, Hz"},
        "seq": {"type": "integer"},
        "units": {"type": "string"},
        "factor": {"type": "integer"},
        "min": {"type": "array", "items": {"type": "number"}},
        "max": {"type": "array", "items": {"type": "number"}},
        "mean": {"type": "array", "items": {"type": "number"}},
    },
    "required": ["channel", "start_ns", "rate_hz", "seq", "units", "factor", "min", "max",
                 "mean"],
}

JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    "bridgeid.Event": _EVENT_SCHEMA,
    "bridgeid.Result": _RESULT_SCHEMA,
    "bridgeid.Status": _STATUS_SCHEMA,
    "bridgeid.Preview": _PREVIEW_SCHEMA,
}


def _json_default(obj: Any) -> Any:
    # numpy scalars and arrays come out of the numerical code; make them plain JSON.
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (bytes, bytearray)):
        return base64.b64encode(bytes(obj)).decode("ascii")
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def encode_json(obj: dict, schema_name: str) -> bytes:
    """Encode a dict as compact UTF-8 JSON for a schema of :data:`JSON_SCHEMAS`.

    Checks the schema's required top-level keys. NaN/inf are refused (JSON has none; viewers
    reject them): the producer must say what a missing number means.
    """
    schema = JSON_SCHEMAS.get(schema_name)
    if schema is None:
        raise DataError(f"unknown JSON schema {schema_name!r}; expected one of "
                        f"{sorted(JSON_SCHEMAS)}")
    if not isinstance(obj, dict):
        raise DataError(f"{schema_name}: expected a dict, got {type(obj).__name__}")
    missing = [k for k in schema.get("required", ()) if k not in obj]
    if missing:
        raise DataError(f"{schema_name}: missing required key(s) {missing}")
    try:
        text = json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_json_default)
    except ValueError as exc:
        raise DataError(f"{schema_name}: non-finite number in message ({exc})") from exc
    except TypeError as exc:
        raise DataError(f"{schema_name}: {exc}") from exc
    return text.encode("utf-8")


def decode_json(data: bytes) -> dict:
    """Decode JSON message bytes into a dict (never evaluates anything but JSON)."""
    try:
        obj = json.loads(bytes(data).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"cannot decode JSON message ({len(data)} bytes): {exc}") from exc
    if not isinstance(obj, dict):
        raise DataError(f"JSON message: expected an object, got {type(obj).__name__}")
    return obj


def encode_event(e: Event) -> bytes:
    """Encode an Event as ``bridgeid.Event`` JSON (raw bytes as base64)."""
    return encode_json(
        {"kind": e.kind, "time_ns": int(e.time_ns), "source": e.source, "channel": e.channel,
         "data": dict(e.data), "raw_b64": base64.b64encode(bytes(e.raw)).decode("ascii")},
        "bridgeid.Event",
    )


def decode_event(data: bytes) -> Event:
    """Decode ``bridgeid.Event`` JSON into an Event."""
    obj = decode_json(data)
    missing = [k for k in _EVENT_SCHEMA["required"] if k not in obj]
    if missing:
        raise DataError(f"bridgeid.Event: missing key(s) {missing}")
    if not isinstance(obj["time_ns"], int) or isinstance(obj["time_ns"], bool):
        raise DataError(f"bridgeid.Event: time_ns must be an integer, got {obj['time_ns']!r}")
    if not isinstance(obj["data"], dict):
        raise DataError("bridgeid.Event: data must be an object")
    try:
        raw = base64.b64decode(obj["raw_b64"], validate=True)
    except (ValueError, TypeError) as exc:
        raise DataError(f"bridgeid.Event: raw_b64 is not base64: {exc}") from exc
    return Event(kind=str(obj["kind"]), time_ns=obj["time_ns"], source=str(obj["source"]),
                 channel=str(obj["channel"]), data=obj["data"], raw=raw)


def preview_block(b: SampleBlock, factor: int) -> dict:
    """Decimated preview of a block: min, max and mean of each bin of ``factor`` samples.

    The last bin holds the remaining ``n % factor`` samples when n is not a multiple. NaN samples
    are ignored inside a bin; an all-NaN bin gives ``None`` (JSON null).
    ``rate_hz`` of the preview is ``b.rate_hz / factor`` (Hz); ``start_ns`` is the block's.
    """
    factor = int(factor)
    if factor < 1:
        raise DataError(f"preview of channel {b.channel!r}: factor must be >= 1, got {factor}")
    v = b.values
    n = v.shape[0]
    nbins = -(-n // factor)
    padded = np.full(nbins * factor, np.nan)
    padded[:n] = v
    bins = padded.reshape(nbins, factor)
    finite = np.isfinite(bins)
    counts = finite.sum(axis=1)
    ok = counts > 0
    safe = np.where(finite, bins, 0.0)
    mean = np.where(ok, safe.sum(axis=1) / np.maximum(counts, 1), np.nan)
    mn = np.where(ok, np.where(finite, bins, np.inf).min(axis=1), np.nan)
    mx = np.where(ok, np.where(finite, bins, -np.inf).max(axis=1), np.nan)

    def listed(a: np.ndarray) -> list:
        return [None if math.isnan(x) else x for x in a.tolist()]

    return {"channel": b.channel, "start_ns": b.start_ns, "rate_hz": b.rate_hz / factor,
            "seq": b.seq, "units": b.units, "factor": factor,
            "min": listed(mn), "max": listed(mx), "mean": listed(mean)}


def encode_preview(b: SampleBlock, factor: int) -> bytes:
    """``encode_json(preview_block(b, factor), "bridgeid.Preview")``."""
    return encode_json(preview_block(b, factor), "bridgeid.Preview")
