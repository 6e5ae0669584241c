"""The Subscriber: live messages in order, history catch-up and gap filling, counted misses."""

from __future__ import annotations

import queue
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import zenoh

from pipeline.core import history as hist
from pipeline.core import topics
from pipeline.core.byte_queue import ByteBoundedQueue
from pipeline.core.errors import DataError
from pipeline.core.site.transport import ZenohSettings
from pipeline.core.transport.keys import parse_key, site_prefix
from pipeline.core.transport.session import _SessionUser, _wait_matching


class Received(NamedTuple):
    """One message received: kind, Zenoh key, channel (``""`` for global kinds), the payload bytes
    exactly as published, the decoded object (SampleBlock, Event or dict), and whether it came
    from a publisher's history cache rather than live."""

    kind: str
    key: str
    channel: str
    payload: bytes
    decoded: Any
    from_history: bool = False


@dataclass
class SubscriberStats:
    """Counters of a Subscriber: messages delivered per kind, rejected (undecodable or foreign
    keys) with the last reason, messages the publishers' sequence numbers show were missed for
    good (a lower bound: a loss after the last message that came cannot be seen), duplicates
    dropped, messages delivered from the publishers' caches, and of those the ones that filled
    gaps in live streams (``recovered``)."""

    delivered: dict[str, int] = field(default_factory=lambda: {k: 0 for k in topics.TOPICS})
    rejected: int = 0
    last_error: str = ""
    #: the latest rejected messages, for the log: (key, first REJECTED_BYTES bytes, reason)
    rejected_recent: deque = field(default_factory=lambda: deque(maxlen=REJECTED_KEPT))
    missed: int = 0
    duplicates: int = 0
    from_history: int = 0
    recovered: int = 0


REJECTED_KEPT = 256  # rejected messages held for the log between two reads of the owner
REJECTED_BYTES = 4096  # of each rejected message's payload kept (a hostile one may be huge)
HISTORY_WAIT_S = 2.0  # longest wait for a remote history cache to be known before asking
RANGE_WAIT_S = 2.0  # the same for one stream's missing range (a live message proved it exists)
MAX_QUEUED_BYTES = 256 << 20  # payload bytes held in the queue at most (besides the item bound)
RANGE_TIMEOUT_S = 5.0  # a range query holds its stream: a cache that never answers is given up


class Subscriber(_SessionUser):
    """Subscribes to ``bridgeid/<site>/**`` and delivers :class:`Received` messages.

    Either ``callback`` (called on Zenoh's thread, must be quick) or a bounded FIFO queue of
    ``maxsize`` items and ``max_bytes`` of payload (:mod:`pipeline.core.byte_queue`; frames of
    many channels are megabytes each) read with :meth:`get` / iteration. When the queue is full, Zenoh's delivery
    thread waits: with BLOCK congestion control on the publisher that back-pressure reaches the
    sender, so nothing is dropped. Undecodable messages are counted in :attr:`stats`, not
    delivered. ``kinds`` restricts delivery (e.g. ``{"raw", "event"}``); ``decode=False`` gives
    ``decoded=None`` (the recorder needs only the bytes).

    Numbered messages (see :class:`Publisher`) come in order per publisher and key, once each;
    gaps in their numbers are counted in ``stats.missed``, unless (with history) the publisher's
    cache fills them: the stream is then held until it has answered (``stats.recovered``).

    history: first catch up from the remote publishers' caches (:mod:`pipeline.core.history`): live
    messages are held until the caches have answered, then each stream is delivered as its
    history followed by the live messages, once each and in order
    (``Received.from_history`` tells which is which). :attr:`history_complete` is set when the
    catch-up is over, and :attr:`catch_up_count` is then the number of messages it delivered.
    Declare it once the session is connected (:func:`wait_connected`); it waits up to
    ``history_wait_s`` for a remote cache to be known before it asks.
    """

    def __init__(self, target: ZenohSettings | zenoh.Session, site: str, *,
                 callback: Callable[[Received], None] | None = None, maxsize: int = 4096,
                 max_bytes: int = MAX_QUEUED_BYTES,
                 kinds: set[str] | frozenset[str] | None = None, decode: bool = True,
                 history: bool = False, history_wait_s: float = HISTORY_WAIT_S) -> None:
        self._take_session(target)
        self.site = site
        self.stats = SubscriberStats()
        self._callback = callback
        self._queue = ByteBoundedQueue(maxsize, max_bytes)
        self._kinds = frozenset(kinds) if kinds is not None else None
        self._decode = decode
        self._closed = False
        self.history = history
        self._history_wait_s = history_wait_s
        self._prefix = prefix = site_prefix(site)
        self._history_root = hist.history_prefix(prefix)
        self._tracker = hist.StreamTracker(self._deliver, self._history_query, prefix,
                                           history=history, on_miss=self._on_miss)
        self.history_complete = self._tracker.complete
        self._sub = self._session.declare_subscriber(f"{prefix}/**", self._on_sample)
        self._tracker.start()

    @property
    def catch_up_count(self) -> int:
        """Messages delivered by the catch-up (final once :attr:`history_complete` is set)."""
        return self._tracker.catch_up_delivered

    def _on_miss(self, n: int, key: str) -> None:
        self.stats.missed = self._tracker.missed  # (set here: the tracker counts under its lock)
        self.stats.last_error = f"{key}: {n} message(s) missed"

    def _accept(self, key: str, payload_bytes: Callable[[], bytes],
                from_history: bool) -> Received | None | bool:
        """The Received for a message on ``key``; None when it is rejected (counted); False when
        its kind is not wanted here."""
        try:
            _, kind, channel = parse_key(key)
            if self._kinds is not None and kind not in self._kinds:
                return False
            payload = payload_bytes()
            decoded = topics.decode(kind, payload) if self._decode else None
        except DataError as exc:
            self.stats.rejected += 1
            self.stats.last_error = f"{key}: {exc}"
            try:
                raw = payload_bytes()[:REJECTED_BYTES]
            except Exception:  # noqa: BLE001 - no payload to keep: the reason is logged alone
                raw = b""
            self.stats.rejected_recent.append((key, raw, str(exc)))
            return None
        return Received(kind, key, channel, payload, decoded, from_history)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        msg = self._accept(key, sample.payload.to_bytes, False)
        if msg is False:
            return
        numbered = hist.parse_header(sample.attachment)
        if numbered is None or (msg is not None and msg.kind == "preview"):
            if msg is not None:
                self._deliver(msg, False)
            return
        self._tracker.live(key, numbered[0], numbered[1], msg)

    def _history_query(self, selector: str | None) -> Iterator[tuple[str, int, int, Any]]:
        """Run one history query (None: everything, after waiting for a remote cache to be
        known) and yield (live key, stream, seq, Received or None) for each reply."""
        if self._closed:
            return
        querier = self._session.declare_querier(
            f"{self._history_root}/**" if selector is None else selector.split("?", 1)[0],
            consolidation=zenoh.ConsolidationMode.NONE, target=zenoh.QueryTarget.ALL,
            allowed_destination=zenoh.Locality.REMOTE,
            timeout=hist.QUERY_TIMEOUT_S if selector is None else RANGE_TIMEOUT_S,
            congestion_control=zenoh.CongestionControl.BLOCK)  # replies take the query's QoS
        try:
            _wait_matching(querier, self._history_wait_s if selector is None else RANGE_WAIT_S)
            params = selector.split("?", 1)[1] if selector is not None else None
            for reply in querier.get(parameters=params):
                sample = reply.ok
                numbered = hist.parse_header(sample.attachment) if sample is not None else None
                hkey = str(sample.key_expr) if sample is not None else ""
                if numbered is None or not hkey.startswith(self._history_root + "/"):
                    continue
                key = self._prefix + hkey[len(self._history_root):]  # the live key
                msg = self._accept(key, sample.payload.to_bytes, True)
                if msg is not False:
                    yield key, numbered[0], numbered[1], msg
        finally:
            try:
                querier.undeclare()
            except zenoh.ZError:
                pass  # the session closed meanwhile

    def _deliver(self, msg: Received, from_history: bool) -> None:
        self.stats.delivered[msg.kind] += 1
        if from_history:
            self.stats.from_history += 1
            self.stats.recovered = self._tracker.recovered
        if self._callback is not None:
            if not self._closed:
                self._callback(msg)
            return
        while not self._closed:
            try:
                self._queue.put(msg, len(msg.payload), timeout=0.5)
                return
            except queue.Full:
                continue  # back-pressure; re-check closed so close() never deadlocks

    def get(self, timeout: float | None = None) -> Received:
        """Next message (FIFO); raises ``queue.Empty`` after ``timeout`` seconds."""
        if self._callback is not None:
            raise DataError("this Subscriber delivers to a callback, not a queue")
        return self._queue.get(timeout=timeout)

    def __iter__(self) -> Iterator[Received]:
        while True:
            yield self.get()

    def close(self) -> None:
        """Undeclare the subscriber and close the session if this object opened it. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._tracker.close()
        self.stats.duplicates = self._tracker.duplicates
        self._release([self._sub])
