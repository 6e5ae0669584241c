"""Numbered streams, their history caches, and catch-up for a late or restarted subscriber.

Why not ``zenoh.ext``. Its advanced publisher/subscriber (zenoh 1.10) answer a new subscriber's
history query with whatever the cache holds *when the query reaches the publisher*: live puts made
between the subscriber's declaration and that moment push the oldest entries out of a full cache
(measured: a 21-deep cache answered 19..39 instead of 9..29 + live 30..39 in 36 of 40 rounds
of ``tests/repro_zenoh_ext_history.py``), and the subscriber is never told when its history is
complete, so a consumer that must merge history and live data in time order can only wait a
fixed time and hope. Both gave flaky catch-up. This module builds catch-up on what Zenoh does guarantee: a reliable, ordered link per
key with ``CongestionControl.BLOCK``, and queries that end when every matching queryable has
answered (or the timeout passes).

The protocol:

* **Numbering.** Every message a :class:`Publisher` of :mod:`pipeline.core.transport` sends (previews
  excepted) carries a 16-byte Zenoh attachment: the publisher's stream id (a random u64 chosen
  when the Publisher is created, so a restarted publisher is a new stream) and the message's
  sequence number on its key (u64, from 0). See :func:`header` / :func:`parse_header`.
* **Cache.** With ``history_s`` > 0 the publisher keeps the last ``cache_depth`` messages of
  each key, within :data:`HISTORY_MAX_BYTES` in all, and answers queries on
  ``bridgeid/<site>/history/**`` (:class:`HistoryCache`). A
  reply carries the message's bytes on ``bridgeid/<site>/history/<kind>[/<sensor>]`` with the
  same header. Parameters ``stream=<16 hex>`` and ``from=<seq>``/``to=<seq>`` (inclusive, ``to``
  exclusive) restrict it.
* **Catch-up** (:class:`StreamTracker`, used by a Subscriber with ``history=True``). The live
  subscription is declared first and its messages are held; then one query asks every remote
  cache for everything. When it completes, each stream is stitched: its history in sequence
  order, then the held live messages after it, once each. A stream whose first live message
  leaves a gap after its history (published after the cache answered, before the subscription
  reached the publisher) gets a second query for exactly that range; so does a stream first
  seen later with a sequence number above 0 (a publisher that was not reachable when the
  subscriber started). Only then is the catch-up complete (:attr:`StreamTracker.complete`).
* **Gaps.** A gap in a live stream (a link that dropped and came back) is filled the same way:
  the stream is held, its cache is asked for exactly the missing range, and the stream goes on
  in order. What no cache can fill is counted as missed.
"""

from __future__ import annotations

import logging
import secrets
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import zenoh

log = logging.getLogger(__name__)

__all__ = ["HEADER_SIZE", "HistoryCache", "StreamTracker", "header", "history_prefix",
           "new_stream_id", "parse_header"]

_HEADER = struct.Struct("<QQ")
HEADER_SIZE = _HEADER.size
QUERY_TIMEOUT_S = 30.0  # a cache of 60 s of 1024 channels is ~600 k replies; loopback: ~3 s


def new_stream_id() -> int:
    """A random 64-bit stream id (one per Publisher: a restarted publisher is a new stream)."""
    return secrets.randbits(64)


def header(stream: int, seq: int) -> bytes:
    """The 16-byte attachment ``<stream u64><seq u64>`` (little-endian)."""
    return _HEADER.pack(stream, seq)


def parse_header(attachment: Any) -> tuple[int, int] | None:
    """(stream, seq) from a sample's attachment, or None when it carries none of ours."""
    if attachment is None:
        return None
    raw = attachment.to_bytes()
    if len(raw) != HEADER_SIZE:
        return None
    return _HEADER.unpack(raw)


def history_prefix(site_prefix: str) -> str:
    """``bridgeid/<site>/history``: where the caches answer."""
    return f"{site_prefix}/history"


# --------------------------------------------------------------------------------------------
# Publisher side


#: Bytes one publisher's caches may hold in all (oldest messages dropped first, each key keeping
#: its newest). Why: the depth is set in seconds, and at 10 M samples/s the default 60 s of raw
#: data is 4.8 GB, more than a field laptop has to spare. A late subscriber then gets less
#: history; the log is not affected (the pipeline writes what it receives).
HISTORY_MAX_BYTES = 256 * 2**20


class _Cached:
    """The last ``depth`` messages of one key: (seq, payload bytes), oldest first."""

    __slots__ = ("encoding", "entries", "history_key")

    def __init__(self, history_key: str, encoding: zenoh.Encoding | None, depth: int) -> None:
        self.history_key = history_key
        self.encoding = encoding
        self.entries: deque[tuple[int, bytes]] = deque(maxlen=depth)


class BoundedCaches:
    """The per-key caches of one publisher within ``max_bytes`` in all (not thread-safe: the
    :class:`HistoryCache` holds its lock). ``dropped``: messages dropped for the byte bound
    (beyond the depth a cache drops its oldest by design, not counted)."""

    def __init__(self, max_bytes: int = HISTORY_MAX_BYTES) -> None:
        self.max_bytes = max_bytes
        self.keys: dict[str, _Cached] = {}
        self.bytes = 0
        self.dropped = 0

    def add_key(self, key: str, cached: _Cached) -> None:
        old = self.keys.get(key)
        if old is not None:
            self.bytes -= sum(len(d) for _, d in old.entries)
        self.keys[key] = cached

    def append(self, key: str, seq: int, data: bytes) -> None:
        q = self.keys[key].entries
        if q.maxlen is not None and len(q) == q.maxlen and q:
            self.bytes -= len(q[0][1])  # the deque drops it on append
        q.append((seq, data))
        self.bytes += len(data)
        # Over the bound: this key's oldest go first (a key that sends much pays for it), then
        # the other keys' oldest, each keeping its newest message.
        while self.bytes > self.max_bytes and len(q) > 1:
            self.bytes -= len(q.popleft()[1])
            self.dropped += 1
        if self.bytes > self.max_bytes:
            for other in self.keys.values():
                while self.bytes > self.max_bytes and len(other.entries) > 1:
                    self.bytes -= len(other.entries.popleft()[1])
                    self.dropped += 1


class HistoryCache:
    """The caches of one publisher (one stream id) and the queryable that serves them.

    :meth:`add_key` registers a key with its depth; :meth:`append` stores a message (call it under
    the key's publishing lock, before the put, so a reply and the live stream overlap rather than
    leave a hole). Thread-safe.
    """

    def __init__(self, session: zenoh.Session, site_prefix: str, stream: int) -> None:
        self.stream = stream
        self._prefix = site_prefix
        self._caches = BoundedCaches()
        self._keys = self._caches.keys
        self._lock = threading.Lock()
        self._queryable = session.declare_queryable(f"{history_prefix(site_prefix)}/**",
                                                    self._on_query)

    def add_key(self, key: str, encoding: zenoh.Encoding, depth: int) -> None:
        rest = key[len(self._prefix) + 1:]
        with self._lock:
            self._caches.add_key(key, _Cached(f"{history_prefix(self._prefix)}/{rest}",
                                              encoding, depth))

    def append(self, key: str, seq: int, data: bytes) -> None:
        with self._lock:
            self._caches.append(key, seq, data)

    @property
    def dropped(self) -> int:
        """Messages dropped from the caches for their byte bound (:data:`HISTORY_MAX_BYTES`)."""
        return self._caches.dropped

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            params = query.parameters
            wanted = params.get("stream")
            if wanted is not None and wanted != f"{self.stream:016x}":
                return
            lo = int(params.get("from") or 0)
            hi = int(params.get("to") or 2**64)
            selector = zenoh.KeyExpr(str(query.key_expr))
            with self._lock:
                snapshot = [(c, [e for e in c.entries if lo <= e[0] < hi])
                            for c in self._keys.values()
                            if selector.intersects(zenoh.KeyExpr(c.history_key))]
            for cached, entries in snapshot:
                for seq, data in entries:
                    query.reply(cached.history_key, data, encoding=cached.encoding,
                                attachment=header(self.stream, seq))
        except (ValueError, zenoh.ZError):
            pass  # a malformed query gets no reply; nothing of ours is at stake
        finally:
            query.drop()  # the querier learns that this cache has answered

    def close(self) -> None:
        try:
            self._queryable.undeclare()
        except zenoh.ZError:
            pass


# --------------------------------------------------------------------------------------------
# Subscriber side


@dataclass
class _Stream:
    """What a subscriber knows of one (stream id, key)."""

    next_seq: int | None = None  # the next sequence number to deliver; None: none delivered yet
    held: list[tuple[int, Any]] | None = field(default_factory=list)  # held while catching up


class StreamTracker:
    """Orders, de-duplicates and stitches numbered messages of many streams (see module doc).

    deliver(message, from_history): called in order for each stream, under the tracker's lock. A
    message given as ``None`` (one the subscriber rejected) takes its sequence number without
    being delivered, so it is not counted as missed.
    query(selector) -> iterable of (live key, stream, seq, message): runs a history query and
    yields its replies until it completes; ``None`` asks every cache for everything (the
    Subscriber's waits first for a remote cache to be known, and decodes like live samples).
    history: catch up (hold live messages until the caches have answered), and fill a gap in a
    live stream from its cache (the stream is held meanwhile); without it the tracker only
    orders and counts gaps. missed / on_miss: messages the numbering shows were lost for good.
    """

    def __init__(self, deliver: Callable[[Any, bool], None],
                 query: Callable[[str | None], Iterable[tuple[str, int, int, Any]]],
                 site_prefix: str, *, history: bool,
                 on_miss: Callable[[int, str], None] | None = None) -> None:
        self._deliver = deliver
        self._query = query
        self._prefix = site_prefix
        self._history = history
        self._on_miss = on_miss
        self._lock = threading.Lock()
        self._streams: dict[tuple[int, str], _Stream] = {}
        self._catching_up = history
        self._closed = False
        self.missed = 0
        self.duplicates = 0
        self.recovered = 0  # messages of live gaps the caches filled
        self.catch_up_delivered = 0  # messages delivered before `complete` was set
        self.complete = threading.Event()
        if not history:
            self.complete.set()

    # -- live side

    def live(self, key: str, stream: int, seq: int, message: Any) -> None:
        """A live message of (stream, key) numbered ``seq``."""
        query_range: tuple[int, int] | None = None
        with self._lock:
            st = self._streams.get((stream, key))
            if st is None:
                st = self._streams[(stream, key)] = _Stream()
                if not self._catching_up:
                    if self._history and seq > 0:
                        query_range = (0, seq)  # a publisher we had not reached: its cache
                    else:
                        st.held = None
            elif (self._history and st.held is None and st.next_seq is not None
                  and seq > st.next_seq):
                # A gap in the live stream (a link that dropped and came back): hold the
                # stream and ask the cache for exactly what is missing.
                st.held = []
                query_range = (st.next_seq, seq)
            if st.held is not None:
                st.held.append((seq, message))
            else:
                self._deliver_live(st, key, seq, message)
        if query_range is not None:
            self._spawn(self._fill, stream, key, *query_range)

    def _deliver_live(self, st: _Stream, key: str, seq: int, message: Any) -> None:
        if st.next_seq is not None:
            if seq < st.next_seq:
                self.duplicates += 1
                return
            if seq > st.next_seq:
                self._miss(seq - st.next_seq, key)
        st.next_seq = seq + 1
        self._hand_over(message, False)

    def _hand_over(self, message: Any, from_history: bool) -> None:
        if message is not None and not self._closed:
            if self._catching_up:
                self.catch_up_delivered += 1
            self._deliver(message, from_history)

    def _miss(self, n: int, key: str) -> None:
        self.missed += n
        if self._on_miss is not None:
            self._on_miss(n, key)

    # -- catch-up

    def start(self) -> None:
        """Begin the catch-up (history) on a thread of its own."""
        if self._history:
            self._spawn(self._catch_up)

    def _spawn(self, target: Callable[..., None], *args: Any) -> None:
        if not self._closed:
            threading.Thread(target=target, args=args, name="bridgeid-history",
                             daemon=True).start()

    def _replies(self, selector: str | None) -> dict[tuple[int, str], dict[int, Any]]:
        got: dict[tuple[int, str], dict[int, Any]] = {}
        for key, stream, seq, message in self._query(selector):
            got.setdefault((stream, key), {})[seq] = message
        return got

    def _catch_up(self) -> None:
        t0 = time.monotonic()
        replies = self._replies(None) if not self._closed else {}
        log.info("catch-up: %d stream(s) answered in %.3f s", len(replies), time.monotonic() - t0)
        gaps: list[tuple[int, str, int, int]] = []
        with self._lock:
            for sk, msgs in replies.items():
                st = self._streams.setdefault(sk, _Stream())
                first_live = st.held[0][0] if st.held else None
                if first_live is not None and first_live > max(msgs) + 1:
                    gaps.append((sk[0], sk[1], max(msgs) + 1, first_live))
            for sk, st in self._streams.items():
                if sk not in replies and st.held and st.held[0][0] > 0:
                    gaps.append((sk[0], sk[1], 0, st.held[0][0]))
        for stream, key, lo, hi in gaps:  # exactly the missing ranges, one query each
            more = self._replies(self._range_selector(key, stream, lo, hi))
            replies.setdefault((stream, key), {}).update(more.get((stream, key), {}))
        with self._lock:
            for sk, st in self._streams.items():
                self._stitch(sk[1], st, replies.get(sk, {}))
            self._catching_up = False
            self.complete.set()

    def _fill(self, stream: int, key: str, lo: int, hi: int) -> None:
        """Ask one stream's cache for ``lo <= seq < hi`` (a new stream's past when ``lo`` is 0,
        else a live gap), then deliver it and what was held meanwhile."""
        t0 = time.monotonic()
        msgs = self._replies(self._range_selector(key, stream, lo, hi)).get((stream, key), {})
        log.info("%s: asked the cache of stream %016x for %d..%d: %d in %.3f s", key, stream,
                 lo, hi - 1, len(msgs), time.monotonic() - t0)
        with self._lock:
            if lo > 0:
                self.recovered += len(msgs)
            self._stitch(key, self._streams[(stream, key)], msgs)

    def _stitch(self, key: str, st: _Stream, history: dict[int, Any]) -> None:
        """Deliver a stream's history in order, then what was held, then go live."""
        held, st.held = st.held or [], None
        first_live = held[0][0] if held else None
        seqs = sorted(s for s in history if first_live is None or s < first_live)
        for seq in seqs:
            if st.next_seq is not None:
                if seq < st.next_seq:
                    continue  # delivered already
                if seq > st.next_seq:
                    self._miss(seq - st.next_seq, key)
            st.next_seq = seq + 1
            self._hand_over(history[seq], True)
        for seq, message in held:  # a gap left before the first is counted missed there
            self._deliver_live(st, key, seq, message)

    def _range_selector(self, key: str, stream: int, lo: int, hi: int) -> str:
        """The query for messages ``lo <= seq < hi`` of one stream of ``key``."""
        hkey = f"{history_prefix(self._prefix)}/{key[len(self._prefix) + 1:]}"
        return f"{hkey}?stream={stream:016x};from={lo};to={hi}"

    def close(self) -> None:
        """Stop catching up: nothing more is delivered; a query in flight ends at its timeout or
        when the session closes (its thread is a daemon)."""
        with self._lock:
            self._closed = True
