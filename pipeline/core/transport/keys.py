"""Key names: ``bridgeid/<site>/<kind>[/<sensor>]``, names percent-encoded into one key chunk."""

from __future__ import annotations

import re

from pipeline.core import topics
from pipeline.core.errors import DataError

KEY_ROOT = "bridgeid"
_SAFE = frozenset(b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_.-")
_PCT_RE = re.compile(r"%([0-9A-F]{2})")


def name_to_chunk(name: str) -> str:
    """Map a channel or site name to one legal key chunk (percent-encoding, see module doc)."""
    if not name:
        raise DataError("empty name cannot be a Zenoh key chunk")
    return "".join(chr(c) if c in _SAFE else f"%{c:02X}" for c in name.encode("utf-8"))


def chunk_to_name(chunk: str) -> str:
    """Inverse of :func:`name_to_chunk`."""
    raw = bytearray()
    i = 0
    while i < len(chunk):
        if chunk[i] == "%":
            m = _PCT_RE.match(chunk, i)
            if m is None:
                raise DataError(f"key chunk {chunk!r}: bad escape at position {i}")
            raw.append(int(m[1], 16))
            i += 3
        else:
            raw += chunk[i].encode("utf-8")
            i += 1
    return raw.decode("utf-8")


def site_prefix(site: str) -> str:
    """``bridgeid/<site>``."""
    return f"{KEY_ROOT}/{name_to_chunk(site)}"


def key_for(site: str, kind: str, channel: str = "") -> str:
    """The key of a topic kind (``raw``, ``preview`` need a channel)."""
    spec = topics.topic_spec(kind)
    if spec.per_channel:
        if not channel:
            raise DataError(f"topic kind {kind!r} needs a channel name")
        return f"{site_prefix(site)}/{kind}/{name_to_chunk(channel)}"
    return f"{site_prefix(site)}/{kind}"


def parse_key(key: str) -> tuple[str, str, str]:
    """``"bridgeid/a9/raw/w%3As4"`` -> ``("a9", "raw", "w:s4")``; channel ``""`` for global kinds."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != KEY_ROOT:
        raise DataError(f"key {key!r}: expected '{KEY_ROOT}/<site>/<kind>[/<sensor>]'")
    site, kind = chunk_to_name(parts[1]), parts[2]
    spec = topics.topic_spec(kind)
    rest = parts[3:]
    if spec.per_channel:
        if len(rest) != 1:
            raise DataError(f"key {key!r}: kind {kind!r} needs exactly one sensor chunk")
        return site, kind, chunk_to_name(rest[0])
    if rest:
        raise DataError(f"key {key!r}: kind {kind!r} takes no sensor chunk")
    return site, kind, ""
