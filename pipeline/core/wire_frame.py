"""The multi-channel block on the wire: protobuf ``bridgeid.FrameBlock``, one device's frame.

Schema (built at run time, stored in every MCAP file as a ``FileDescriptorSet`` like
``bridgeid.SampleBlock``)::

    message FrameBlock {
      string source = 1;        // device id (the key's last chunk, MCAP topic /frame/<source>)
      int64  start_ns = 2;      // time of every channel's first sample, ns since the epoch
      double rate_hz = 3;       // Hz, shared
      uint64 seq = 4;           // frame number of this source, +1 per frame
      uint32 n = 5;             // samples per channel, shared
      string time_source = 6;   // "device" | "host"
      message Channel {
        string name = 1;        // "w:s4", ...
        string units = 2;       // SI unit string
        repeated double values = 3 [packed = true];  // n samples, SI units
      }
      repeated Channel channels = 7;
    }

Why a nested repeated message rather than one ``bytes`` matrix: ``mcap cat --json``, Foxglove
and ``mcap-protobuf-support`` then show each channel's name and numeric array (plottable as
``channels[3].values``) without this package.

Cost. Encoding is *spliced*: protobuf serialises the header (fields 1–6, in field order as it
always does) and the channels are written by numpy, not by protobuf: every channel's bytes are a
prefix (tag ``0x3A``, length, name, units, tag ``0x1A``, payload length), which depends only on
the channel's name, unit and ``n``, followed by its little-endian float64 samples. Consecutive
channels whose prefixes have one length (``w:s10`` … ``w:s99``) lie at one stride, so a run of
them is one strided copy: the work per frame is a few numpy copies, not one Python step per
channel. Decoding reads the header with protobuf, then checks every channel prefix against the
layout it cached for that source (one vectorised comparison per run) and takes the samples out
as one (channels, n) array; a frame whose layout is new (or that another encoder wrote in another
valid form, e.g. unpacked) is parsed by protobuf once and the layout cached for the next ones.
``tests/test_wire_frame.py`` checks byte equality with protobuf's reference encoder.
"""

from __future__ import annotations

import sys
import threading
from dataclasses import dataclass

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError

from pipeline.core.block import FrameBlock
from pipeline.core.errors import DataError
from pipeline.core.protobuf_bytes import file_descriptor_set, varint

__all__ = ["FRAME_SCHEMA_NAME", "FrameMessage", "decode_frame", "encode_frame",
           "frame_schema_data"]

FRAME_SCHEMA_NAME = "bridgeid.FrameBlock"
_PROTO_FILE_NAME = "bridgeid/frame_block.proto"
_F = descriptor_pb2.FieldDescriptorProto
_HEADER_FIELDS: tuple[tuple[str, int, int], ...] = (
    ("source", 1, _F.TYPE_STRING),
    ("start_ns", 2, _F.TYPE_INT64),
    ("rate_hz", 3, _F.TYPE_DOUBLE),
    ("seq", 4, _F.TYPE_UINT64),
    ("n", 5, _F.TYPE_UINT32),
    ("time_source", 6, _F.TYPE_STRING),
)
_CHANNELS_TAG = (7 << 3) | 2  # field 7, length-delimited
_NAME_TAG, _UNITS_TAG, _VALUES_TAG = 0x0A, 0x12, 0x1A  # Channel fields 1, 2, 3 (wire type 2)
_LITTLE = sys.byteorder == "little"
_LAYOUTS_KEPT = 64  # layouts cached (one per source and frame length, normally)


def _json_name(name: str) -> str:
    head, *rest = name.split("_")
    return head + "".join(p.title() for p in rest)


def _build_file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name=_PROTO_FILE_NAME, package="bridgeid",
                                             syntax="proto3")
    msg = fdp.message_type.add(name="FrameBlock")
    for name, number, ftype in _HEADER_FIELDS:
        msg.field.add(name=name, number=number, type=ftype, label=_F.LABEL_OPTIONAL,
                      json_name=_json_name(name))
    ch = msg.nested_type.add(name="Channel")
    ch.field.add(name="name", number=1, type=_F.TYPE_STRING, label=_F.LABEL_OPTIONAL,
                 json_name="name")
    ch.field.add(name="units", number=2, type=_F.TYPE_STRING, label=_F.LABEL_OPTIONAL,
                 json_name="units")
    values = ch.field.add(name="values", number=3, type=_F.TYPE_DOUBLE,
                          label=_F.LABEL_REPEATED, json_name="values")
    values.options.packed = True
    msg.field.add(name="channels", number=7, type=_F.TYPE_MESSAGE, label=_F.LABEL_REPEATED,
                  type_name=".bridgeid.FrameBlock.Channel", json_name="channels")
    return fdp


_FILE_PROTO = _build_file_descriptor()
_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(_FILE_PROTO)
FrameMessage = message_factory.GetMessageClass(_POOL.FindMessageTypeByName(FRAME_SCHEMA_NAME))
"""The generated protobuf message class ``bridgeid.FrameBlock``."""


def frame_schema_data() -> bytes:
    """The ``FileDescriptorSet`` of ``bridgeid.FrameBlock`` (the MCAP Schema record's data)."""
    return file_descriptor_set(_FILE_PROTO)


def _field(tag: int, payload: bytes) -> bytes:
    return bytes([tag]) + varint(len(payload)) + payload if payload else b""


@dataclass(frozen=True)
class _Run:
    """Channels ``r0 … r1-1`` whose chunks have one length: at ``offset`` (bytes after the
    header) ``r1 - r0`` chunks of ``stride`` bytes, each a ``plen``-byte prefix then samples."""

    r0: int
    r1: int
    offset: int
    stride: int
    plen: int
    prefixes: np.ndarray  # uint8 (r1 - r0, plen)


@dataclass(frozen=True)
class _Layout:
    """Where every channel's prefix and samples lie in the body of a frame (after its header):
    a function of the channel names, units and n only."""

    channels: tuple[str, ...]
    units: tuple[str, ...]
    n: int
    size: int  # bytes of the body
    runs: tuple[_Run, ...]


def _layout(channels: tuple[str, ...], units: tuple[str, ...], n: int) -> _Layout:
    payload = 8 * n
    runs: list[_Run] = []
    offset = 0
    group: list[bytes] = []
    start = 0

    def close(r1: int) -> None:
        nonlocal offset
        if group:
            plen = len(group[0])
            stride = plen + payload
            runs.append(_Run(start, r1, offset, stride, plen,
                             np.frombuffer(b"".join(group), np.uint8).reshape(len(group), plen)))
            offset += stride * len(group)

    for k, (name, unit) in enumerate(zip(channels, units)):
        inner = _field(_NAME_TAG, name.encode("utf-8")) + _field(_UNITS_TAG, unit.encode("utf-8"))
        if payload:
            inner += bytes([_VALUES_TAG]) + varint(payload)
        prefix = bytes([_CHANNELS_TAG]) + varint(len(inner) + payload) + inner
        if group and len(prefix) != len(group[0]):
            close(k)
            group, start = [], k
        group.append(prefix)
    close(len(channels))
    return _Layout(channels, units, n, offset, tuple(runs))


_ENC_LAYOUTS: dict[tuple, _Layout] = {}
_CACHE_LOCK = threading.Lock()
_DEC_LAYOUTS: dict[tuple, list[_Layout]] = {}


def _cached_layout(channels: tuple[str, ...], units: tuple[str, ...], n: int) -> _Layout:
    key = (channels, units, n)
    lay = _ENC_LAYOUTS.get(key)
    if lay is None:
        lay = _layout(channels, units, n)
        with _CACHE_LOCK:
            if len(_ENC_LAYOUTS) >= _LAYOUTS_KEPT:
                _ENC_LAYOUTS.pop(next(iter(_ENC_LAYOUTS)))
            _ENC_LAYOUTS[key] = lay
    return lay


def _header(f: FrameBlock) -> bytes:
    try:
        return FrameMessage(source=f.source, start_ns=f.start_ns, rate_hz=f.rate_hz, seq=f.seq,
                            n=f.n, time_source=f.time_source).SerializeToString()
    except (ValueError, TypeError) as exc:
        raise DataError(f"cannot encode frame of {f.source!r} seq {f.seq}: {exc}") from exc


def encode_frame(f: FrameBlock) -> bytes:
    """Encode a frame as protobuf ``bridgeid.FrameBlock`` bytes (spliced, see the module doc).

    Byte-identical to protobuf's own serialisation of the same message.
    """
    head = _header(f)
    lay = _cached_layout(f.channels, f.units, f.n)
    out = np.empty(len(head) + lay.size, np.uint8)
    out[:len(head)] = np.frombuffer(head, np.uint8)
    values = f.values if _LITTLE else f.values.astype("<f8")
    samples = np.ascontiguousarray(values).view(np.uint8)  # (channels, 8n)
    base = len(head)
    for run in lay.runs:  # a few runs, not one step per channel
        view = out[base + run.offset: base + run.offset + run.stride * (run.r1 - run.r0)]
        view = view.reshape(run.r1 - run.r0, run.stride)
        view[:, :run.plen] = run.prefixes
        view[:, run.plen:] = samples[run.r0:run.r1]
    return out.tobytes()


def _body_offset(buf: bytes) -> int:
    """Offset of the first ``channels`` field (the end of the header), or len(buf)."""
    i, end = 0, len(buf)
    while i < end:
        tag = buf[i]
        if tag == _CHANNELS_TAG:
            return i
        i += 1
        wire_type = tag & 7
        if tag & 0x80:  # a field number above 15: not one of ours; let protobuf judge it
            return -1
        if wire_type == 0:
            while i < end and buf[i] & 0x80:
                i += 1
            i += 1
        elif wire_type == 1:
            i += 8
        elif wire_type == 5:
            i += 4
        elif wire_type == 2:
            length, shift = 0, 0
            while i < end:
                b = buf[i]
                i += 1
                length |= (b & 0x7F) << shift
                shift += 7
                if not b & 0x80:
                    break
            i += length
        else:
            return -1
    return end


def _matches(lay: _Layout, body: np.ndarray) -> bool:
    if body.shape[0] != lay.size:
        return False
    for run in lay.runs:
        view = body[run.offset: run.offset + run.stride * (run.r1 - run.r0)]
        if not np.array_equal(view.reshape(run.r1 - run.r0, run.stride)[:, :run.plen],
                              run.prefixes):
            return False
    return True


def _samples(lay: _Layout, body: np.ndarray) -> np.ndarray:
    out = np.empty((len(lay.channels), lay.n), "<f8")  # the wire's byte order
    if lay.n == 0:
        return out.astype(np.float64)
    dest = out.view(np.uint8)
    for run in lay.runs:
        view = body[run.offset: run.offset + run.stride * (run.r1 - run.r0)]
        dest[run.r0:run.r1] = view.reshape(run.r1 - run.r0, run.stride)[:, run.plen:]
    return out if _LITTLE else out.astype(np.float64)  # native order on a big-endian host


def _parse(data: bytes) -> FrameMessage:
    msg = FrameMessage()
    try:
        msg.ParseFromString(data)
    except DecodeError as exc:
        raise DataError(f"cannot decode {FRAME_SCHEMA_NAME} ({len(data)} bytes): {exc}") from exc
    return msg


def _frame(head: FrameMessage, lay: _Layout, values: np.ndarray) -> FrameBlock:
    try:
        return FrameBlock(head.source, head.start_ns, head.rate_hz, lay.channels, lay.units,
                          values, head.seq, head.time_source)
    except ValueError as exc:
        raise DataError(f"invalid {FRAME_SCHEMA_NAME}: {exc}") from exc


def decode_frame(data: bytes) -> FrameBlock:
    """Decode ``bridgeid.FrameBlock`` bytes into a FrameBlock (values (channels, n) float64)."""
    data = bytes(data)
    cut = _body_offset(data)
    if cut >= 0:
        head = _parse(data[:cut])
        body = np.frombuffer(data, np.uint8, offset=cut)
        for lay in _DEC_LAYOUTS.get((head.source, head.n, body.shape[0]), ()):
            if _matches(lay, body):
                return _frame(head, lay, _samples(lay, body))
    msg = _parse(data)  # a new layout, or another valid encoding: protobuf parses it all
    names = tuple(c.name for c in msg.channels)
    units = tuple(c.units for c in msg.channels)
    n = msg.n
    bad = [c.name for c in msg.channels if len(c.values) != n]
    if bad:
        raise DataError(f"invalid {FRAME_SCHEMA_NAME} from {msg.source!r} seq {msg.seq}: "
                        f"channel(s) {bad[:5]} do not hold n = {n} samples")
    try:
        lay = _layout(names, units, n)
    except UnicodeEncodeError as exc:
        raise DataError(f"invalid {FRAME_SCHEMA_NAME}: {exc}") from exc
    if cut >= 0:
        body = np.frombuffer(data, np.uint8, offset=cut)
        if _matches(lay, body):  # the canonical form: keep the layout for the next frames
            key = (msg.source, n, body.shape[0])
            with _CACHE_LOCK:  # decoders run on Zenoh's threads and on replay's
                if key not in _DEC_LAYOUTS and len(_DEC_LAYOUTS) >= _LAYOUTS_KEPT:
                    _DEC_LAYOUTS.pop(next(iter(_DEC_LAYOUTS)))
                _DEC_LAYOUTS[key] = [lay, *_DEC_LAYOUTS.get(key, [])[:3]]
            return _frame(msg, lay, _samples(lay, body))
    values = (np.array([np.array(c.values, dtype=np.float64) for c in msg.channels])
              if names else np.zeros((0, n)))
    return _frame(msg, lay, values.reshape(len(names), n))
