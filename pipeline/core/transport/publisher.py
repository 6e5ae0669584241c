"""The Publisher: numbered messages, per-key history caches, congestion control per kind."""

from __future__ import annotations

import math
import threading
from typing import Any

import zenoh

from pipeline.core import history as hist
from pipeline.core import topics, wire, wire_frame
from pipeline.core.block import Event, FrameBlock, SampleBlock
from pipeline.core.errors import DataError
from pipeline.core.site.transport import DEFAULT_HISTORY_S, ZenohSettings
from pipeline.core.transport.keys import key_for, site_prefix
from pipeline.core.transport.session import _SessionUser, _wait_matching


def cache_depth(kind: str, history_s: float, block_s: float | None = None) -> int:
    """Messages a Publisher caches per key of ``kind`` to cover ``history_s`` seconds.

    raw, frame: one block (frame) every ``block_s`` seconds (the first block's duration; 100 blocks/s assumed
    when unknown), plus one; events: up to 20 per second (axle hits of a convoy); results: one per
    second at most; status: only the last.
    """
    if kind in ("raw", "frame"):
        per_s = 100.0 if not block_s or block_s <= 0 else 1.0 / block_s
        return max(2, math.ceil(history_s * per_s) + 1)
    if kind == "event":
        return max(64, math.ceil(20.0 * history_s))
    if kind == "result":
        return max(16, math.ceil(history_s))
    return 1


class _Outlet:
    """One key of a Publisher: its Zenoh publisher and, for numbered kinds, the next sequence
    number and the lock that keeps numbering, caching and sending in one order."""

    __slots__ = ("key", "lock", "numbered", "seq", "zpub")

    def __init__(self, key: str, zpub: Any, numbered: bool) -> None:
        self.key = key
        self.zpub = zpub
        self.numbered = numbered
        self.seq = 0
        self.lock = threading.Lock()


class Publisher(_SessionUser):
    """Publishes bridgeid messages of one site; a context manager.

    ``target`` is ZenohSettings (the Publisher opens and closes its own session) or an open
    zenoh.Session (shared; not closed here). Zenoh publishers are declared lazily, one per key.
    Raw data, events, results and status use ``CongestionControl.BLOCK`` (the default DROP
    loses samples silently under load); previews use DROP, a viewer may skip frames.

    Every message but previews is numbered: a 16-byte attachment holds this publisher's stream
    id and the message's sequence number on its key (:mod:`pipeline.core.history`), so a subscriber
    puts them in order, drops duplicates and counts what it missed.

    ``publish_*`` return the bytes they sent, so a recorder in the same process can log exactly
    those bytes. Counts per kind are in :attr:`counts`. Thread-safe.

    history_s: seconds of messages kept per key for a late subscriber (default: the settings'
    ``history_s``, or 60 s with a shared session; 0: none). The last :func:`cache_depth`
    messages of each numbered key are then kept and served to history queries
    (:class:`pipeline.core.history.HistoryCache`).
    """

    def __init__(self, target: ZenohSettings | zenoh.Session, site: str, *,
                 history_s: float | None = None) -> None:
        if history_s is None:
            history_s = (target.history_s if isinstance(target, ZenohSettings)
                         else DEFAULT_HISTORY_S)
        self.history_s = float(history_s)
        self._take_session(target)
        self.site = site
        self._prefix = site_prefix(site)  # validates the site name early
        self.stream_id = hist.new_stream_id()
        self._cache = (hist.HistoryCache(self._session, self._prefix, self.stream_id)
                       if self.history_s > 0 else None)
        self._outlets: dict[tuple[str, str], _Outlet] = {}  # (kind, channel) →
        self._lock = threading.Lock()
        self._closed = False
        self.counts: dict[str, int] = {k: 0 for k in topics.TOPICS}

    def _outlet(self, kind: str, channel: str, block_s: float | None = None) -> _Outlet:
        out = self._outlets.get((kind, channel))
        if out is None:
            with self._lock:
                if self._closed:
                    raise DataError(f"publisher of site {self.site!r} is closed")
                out = self._outlets.get((kind, channel))
                if out is None:
                    key = key_for(self.site, kind, channel)
                    out = self._outlets[(kind, channel)] = self._declare(key, kind, block_s)
        return out

    def _declare(self, key: str, kind: str, block_s: float | None) -> _Outlet:
        encoding = zenoh.Encoding(topics.topic_spec(kind).zenoh_encoding)
        if kind == "preview":  # a viewer may skip frames: DROP, not numbered, no history
            return _Outlet(key, self._session.declare_publisher(
                key, encoding=encoding, congestion_control=zenoh.CongestionControl.DROP), False)
        if self._cache is not None:
            self._cache.add_key(key, encoding, cache_depth(kind, self.history_s, block_s))
        return _Outlet(key, self._session.declare_publisher(
            key, encoding=encoding, congestion_control=zenoh.CongestionControl.BLOCK), True)

    def publish_bytes(self, kind: str, data: bytes, channel: str = "",
                      block_s: float | None = None) -> None:
        """Publish already-encoded bytes of a kind (replay uses this to send what it read).

        block_s: for raw data, the duration of a block (sizes the history cache of a new key).
        """
        if self._closed:
            raise DataError(f"publisher of site {self.site!r} is closed")
        out = self._outlet(kind, channel, block_s)
        if not out.numbered:
            out.zpub.put(data)
        else:
            with out.lock:  # one order for the number, the cache and the wire
                seq = out.seq
                out.seq += 1
                if self._cache is not None:
                    self._cache.append(out.key, seq, data)  # before the put: overlap, no hole
                out.zpub.put(data, attachment=hist.header(self.stream_id, seq))
        self.counts[kind] += 1

    def publish_block(self, b: SampleBlock) -> bytes:
        data = wire.encode_block(b)
        self.publish_bytes("raw", data, b.channel, b.n / b.rate_hz if b.rate_hz > 0 else None)
        return data

    def publish_frame(self, f: FrameBlock) -> bytes:
        """Publish a device's frame as one ``bridgeid.FrameBlock`` on ``…/frame/<source>``."""
        data = wire_frame.encode_frame(f)
        self.publish_bytes("frame", data, f.source, f.n / f.rate_hz if f.n else None)
        return data

    def publish_preview(self, b: SampleBlock, factor: int) -> bytes:
        data = wire.encode_preview(b, factor)
        self.publish_bytes("preview", data, b.channel)
        return data

    def publish_event(self, e: Event) -> bytes:
        data = wire.encode_event(e)
        self.publish_bytes("event", data)
        return data

    def publish_result(self, result: dict) -> bytes:
        data = wire.encode_json(result, "bridgeid.Result")
        self.publish_bytes("result", data)
        return data

    def publish_status(self, status: dict) -> bytes:
        data = wire.encode_json(status, "bridgeid.Status")
        self.publish_bytes("status", data)
        return data

    def wait_for_subscribers(self, kind: str, channel: str = "", timeout: float = 10.0) -> bool:
        """Wait until a subscriber matches the key of (kind, channel); True when one does.

        A sender that must not lose the first messages to a subscriber without history (replay,
        tests) waits here first. Zenoh reports matching once the subscriber's declaration has
        reached this session, after which a BLOCK put reaches it.
        """
        return _wait_matching(self._outlet(kind, channel).zpub, timeout)

    def close(self) -> None:
        """Undeclare the publishers and close the session if this object opened it. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            pubs = [out.zpub for out in self._outlets.values()]
            self._outlets = {}
        if self._cache is not None:
            self._cache.close()
        self._release(pubs)


# --------------------------------------------------------------------------------------------
# Subscriber
