"""The topic registry: what each message kind looks like on Zenoh and in MCAP (schema, encodings,
decoder), and the MCAP topic names ``/raw/<channel>``, ``/event``, ... (wire format: :mod:`pipeline.core.wire`)."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pipeline.core.errors import DataError
from pipeline.core.wire import (
    BLOCK_SCHEMA_NAME,
    JSON_SCHEMAS,
    _block_schema_data,
    decode_block,
    decode_event,
    decode_json,
)
from pipeline.core.wire_frame import FRAME_SCHEMA_NAME, decode_frame, frame_schema_data


@dataclass(frozen=True)
class TopicSpec:
    """How one topic kind is encoded.

    kind: ``raw`` | ``frame`` | ``event`` | ``result`` | ``status`` | ``preview``.
    per_channel: True when the topic is named after one channel (``/raw/<channel>``) or, for
        ``frame``, one device (``/frame/<source>``).
    schema_name / schema_encoding / schema_data: the MCAP Schema record.
    message_encoding: MCAP channel message encoding (``protobuf`` | ``json``).
    zenoh_encoding: the Zenoh encoding string set on publication.
    decoder: bytes -> decoded object (SampleBlock, FrameBlock, Event or dict).
    """

    kind: str
    per_channel: bool
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str
    zenoh_encoding: str
    decoder: Callable[[bytes], Any]


def _json_spec(kind: str, schema_name: str, per_channel: bool,
               decoder: Callable[[bytes], Any]) -> TopicSpec:
    return TopicSpec(
        kind=kind, per_channel=per_channel, schema_name=schema_name,
        schema_encoding="jsonschema",
        schema_data=json.dumps(JSON_SCHEMAS[schema_name], sort_keys=True).encode("utf-8"),
        message_encoding="json", zenoh_encoding=f"application/json;{schema_name}",
        decoder=decoder,
    )


TOPICS: dict[str, TopicSpec] = {
    "raw": TopicSpec(
        kind="raw", per_channel=True, schema_name=BLOCK_SCHEMA_NAME, schema_encoding="protobuf",
        schema_data=_block_schema_data(), message_encoding="protobuf",
        zenoh_encoding=f"application/protobuf;{BLOCK_SCHEMA_NAME}", decoder=decode_block,
    ),
    # One device's frame of channels sharing a clock (pipeline.core.wire_frame).
    "frame": TopicSpec(
        kind="frame", per_channel=True, schema_name=FRAME_SCHEMA_NAME,
        schema_encoding="protobuf", schema_data=frame_schema_data(),
        message_encoding="protobuf", zenoh_encoding=f"application/protobuf;{FRAME_SCHEMA_NAME}",
        decoder=decode_frame,
    ),
    "event": _json_spec("event", "bridgeid.Event", False, decode_event),
    "result": _json_spec("result", "bridgeid.Result", False, decode_json),
    "status": _json_spec("status", "bridgeid.Status", False, decode_json),
    "preview": _json_spec("preview", "bridgeid.Preview", True, decode_json),
}


def topic_spec(kind: str) -> TopicSpec:
    """The TopicSpec of a kind; DataError naming the kind when it is unknown."""
    try:
        return TOPICS[kind]
    except KeyError:
        raise DataError(f"unknown topic kind {kind!r}; expected one of {sorted(TOPICS)}") from None


def decode(kind: str, data: bytes) -> Any:
    """Decode message bytes of a topic kind (SampleBlock, Event or dict)."""
    return topic_spec(kind).decoder(data)


def mcap_topic(kind: str, channel: str = "") -> str:
    """MCAP topic of a kind: ``/raw/w:s4``, ``/frame/<source>``, ``/preview/w:s4``, ``/event``, ``/result``, ``/status``.

    Channel names are kept as they are (MCAP topics are free strings).
    """
    spec = topic_spec(kind)
    if spec.per_channel:
        if not channel:
            raise DataError(f"topic kind {kind!r} needs a channel name")
        return f"/{kind}/{channel}"
    return f"/{kind}"


def parse_mcap_topic(topic: str) -> tuple[str, str]:
    """Inverse of :func:`mcap_topic`: ``"/raw/w:s4"`` -> ``("raw", "w:s4")``."""
    if not topic.startswith("/"):
        raise DataError(f"MCAP topic {topic!r}: expected '/<kind>[/<channel>]'")
    kind, _, channel = topic[1:].partition("/")
    spec = topic_spec(kind)
    if spec.per_channel != bool(channel):
        raise DataError(f"MCAP topic {topic!r}: kind {kind!r} "
                        f"{'needs' if spec.per_channel else 'takes no'} channel")
    return kind, channel
