"""The pipeline process: Zenoh → log everything → identify each passage → publish the result.

Every message received on ``bridgeid/<site>/**`` is written to MCAP as the very bytes received
(raw blocks, device frames, events, previews), by a writer thread
(:mod:`pipeline.service.log_writer`: the thread draining Zenoh only queues them); raw blocks,
frames and events also feed the :class:`PassagePipeline`, a frame whole (``feed_frame``).
Each result is published on ``…/result`` and logged; a status message (channels, rates, last
values, event state, last result, current log file) goes on ``…/status`` every ``status_every``
seconds and to the terminal through ``on_status``.

Catch-up after a (re)start (``[zenoh] history_s`` > 0): the subscriber is declared once the
session has its first connection (a restarted pipeline waits for the acquisition to reconnect,
at most ``CONNECT_WAIT_S``), so its history query reaches the acquisition's caches
(:mod:`pipeline.core.history`). Until the subscriber says the catch-up is complete and every message
it delivered by then has been taken, messages are logged as they arrive but held back from the
passage pipeline; then they are fed merged in time order: each key's history comes whole and in
order, but the keys come one after another, and an axle event must reach the detector before the
data after its time. Results of passages whose data began in what came from the publishers'
caches say ``"catch_up": true``: a passage a previous pipeline reported already is then reported
again from the same data (de-duplicate by ``window_ns``).
"""

from __future__ import annotations

import heapq
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Self

from pipeline.core import wire
from pipeline.core.block import Event
from pipeline.core.errors import LogError
from pipeline.core.site.config import SiteConfig
from pipeline.core.transport import (
    Publisher,
    Received,
    Subscriber,
    ZenohSettings,
    connected,
    open_session,
)
from pipeline.core.version import __version__
from pipeline.service.live_view import LiveView
from pipeline.service.log_writer import LogWriter
from pipeline.service.recorder import LoggingSettings, McapRecorder
from pipeline.stream.identifier import PassagePipeline

log = logging.getLogger(__name__)

KEEP_RESULTS = 1000
KEEP_LATENCIES = 100_000
CONNECT_WAIT_S = 5.0  # longest wait for a first connection before subscribing anyway


def finite_json(obj):
    """The object with every non-finite float replaced by None (JSON has no NaN/inf)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    return obj


class PipelineService:
    """Subscribe, log, identify, publish. Run :meth:`run` in the calling thread.

    log_dir: where MCAP files go (None: no log). on_result/on_status: callbacks (terminal output).
    catch_up_s: the longest the messages are held for the catch-up (see the module docstring)
    when the subscriber's catch-up does not complete sooner.
    """

    def __init__(self, site: SiteConfig, zenoh: ZenohSettings, *, log_dir: str | Path | None,
                 logging: LoggingSettings | None = None,
                 on_result: Callable[[dict], None] | None = None,
                 on_status: Callable[[dict], None] | None = None,
                 status_every: float = 1.0, diagnose: bool = True,
                 catch_up_s: float = 60.0, view: LiveView | None = None) -> None:
        self.site = site
        # The live view (Foxglove) is fed references through its bounded queue: never waits.
        self.view = view
        self._view_active = False  # the passage state the view last showed
        self._view_next_ns = 0  # data time of the next running-integral sample for the view
        self._view_clock_ns = 0  # end of the latest block shown: the view's data clock
        self.session = open_session(zenoh)
        self.publisher = Publisher(self.session, site.name, history_s=zenoh.history_s)
        # Outgoing messages go through a queue to a publishing thread: the loop that drains the
        # subscriber must never block on Zenoh itself, or a full inbound queue (whose Zenoh
        # delivery thread waits on us) and a BLOCK publish (which waits on Zenoh) deadlock.
        self._outbox: queue.Queue = queue.Queue()
        self._sender = threading.Thread(target=self._send_loop, name="pipeline-publish",
                                        daemon=True)
        self._sender.start()
        self.stop_event = threading.Event()
        self.recorder = None
        self._log: LogWriter | None = None
        self.log_error: LogError | None = None  # why the log stopped (the run stops with it)
        if log_dir is not None:
            settings = logging or site.logging
            try:
                self.recorder = McapRecorder(log_dir, site.name, site.text, __version__,
                                             settings, on_new_file=self._announce_file)
            except BaseException:
                # an open session keeps the process from exiting: close what is open
                self._outbox.put(None)
                self._sender.join(timeout=10.0)
                self.publisher.close()
                self.session.close()
                raise
            self._log = LogWriter(self.recorder)
        self._on_result = on_result or (lambda r: None)
        self._on_status = on_status
        self.status_every = status_every
        self.pipeline = PassagePipeline(site, on_result=self._result, diagnose=diagnose,
                                        diagnose_async=True, keep_results=KEEP_RESULTS)
        self.history = zenoh.history_s > 0
        self.catch_up_s = catch_up_s
        self._subscribe_by = time.monotonic() + CONNECT_WAIT_S
        self._catch_up: list[Received] | None = None  # messages held during the catch-up
        self._catch_up_until = 0.0  # monotonic time the hold ends at the latest
        self.catch_up_until_ns: int | None = None  # end of the data held in the catch-up
        self.subscriber: Subscriber | None = None
        if not self.history:
            self._subscribe()
        # The last KEEP_RESULTS result messages (both stages; all were published and logged)
        # and passage latencies: bounded, the service runs for days.
        self.results: deque[dict] = deque(maxlen=KEEP_RESULTS)
        self.n_results = 0
        self.latencies_ms: deque[float] = deque(maxlen=KEEP_LATENCIES)
        self.received = {"raw": 0, "frame": 0, "event": 0, "preview": 0}
        self._last_block_rx = 0.0
        self.last_message_at = 0.0  # monotonic time a message was last taken from the queue
        self._started = time.monotonic()
        self._rates: dict[str, tuple[float, int]] = {}
        self.errors = 0  # messages the pipeline failed on (each logged and reported, see run)
        self._closed = False

    def _subscribe(self) -> None:
        self.subscriber = Subscriber(self.session, self.site.name,
                                     kinds={"raw", "frame", "event", "preview"}, maxsize=8192,
                                     history=self.history)
        if self.history:
            self._catch_up = []
            self._catch_up_until = time.monotonic() + self.catch_up_s

    def _ready_to_subscribe(self) -> bool:
        return connected(self.session) or time.monotonic() >= self._subscribe_by

    def _send_loop(self) -> None:
        while True:
            item = self._outbox.get()
            if item is None:
                return
            kind, data = item
            try:
                self.publisher.publish_bytes(kind, data)
            except Exception as exc:  # noqa: BLE001 - the log holds it; keep publishing others
                log.warning("could not publish a %s message: %s", kind, exc)

    def _announce_file(self, path: Path) -> None:
        # Called by the recorder under its lock when a file starts: publish, do not log here.
        self._outbox.put(("status", wire.encode_json(
            {"state": "logging", "current_file": str(path)}, "bridgeid.Status")))

    def _result(self, result: dict) -> None:
        result = finite_json({**result, "software_version": __version__})
        window = result.get("window_ns") or {}
        start = window.get("start", result.get("start_ns"))
        if self.catch_up_until_ns is not None and start is not None and \
                start < self.catch_up_until_ns:
            result["catch_up"] = True
        if self._last_block_rx and result.get("stage") != "diagnosis":
            # Latency from the arrival of the block that completed the passage to the result.
            result["latency_ms"] = (time.monotonic() - self._last_block_rx) * 1e3
            self.latencies_ms.append(result["latency_ms"])
        data = wire.encode_json(result, "bridgeid.Result")
        self._outbox.put(("result", data))
        self._write("result", data)
        self.results.append(result)
        self.n_results += 1
        if self.view is not None:
            self.view.offer_result(window.get("end") or self._view_clock_ns, result)
        self._on_result(result)

    def status(self) -> dict:
        """The status message: per channel blocks, samples, rate, last value; passages."""
        c = self.pipeline.counters
        now = time.monotonic()
        channels = {}
        for ch, n in c.samples.items():
            t_prev, n_prev = self._rates.get(ch, (self._started, 0))
            rate = (n - n_prev) / max(now - t_prev, 1e-9)
            self._rates[ch] = (now, n)
            channels[ch] = {"blocks": c.blocks.get(ch, 0), "samples": n, "rate_hz": rate,
                            "live_integral": self.pipeline.live_integrals.get(ch)}
        last = self.results[-1] if self.results else None
        return finite_json({
            "state": "passage" if self.pipeline.active else "idle",
            "channels": channels, "passages": c.passages, "aborted": c.aborted,
            "failed": c.failed, "events": c.events, "rejected_events": c.rejected_events,
            "axle_events": self.pipeline.axle_event_timing,
            "received": dict(self.received),
            "errors": self.errors,
            "rejected_messages": self.subscriber.stats.rejected if self.subscriber else 0,
            "missed_messages": self.subscriber.stats.missed if self.subscriber else 0,
            "recovered_messages": self.subscriber.stats.recovered if self.subscriber else 0,
            "last_result": None if last is None else {
                k: last.get(k) for k in ("passage", "stage", "status", "EI", "EI_std")},
            "current_file": str(self.recorder.current_path) if self.recorder else None,
            "view": None if self.view is None else {
                "url": self.view.url, "served": self.view.served, "dropped": self.view.dropped},
        })

    def run(self, *, until_passages: int | None = None, timeout: float | None = None) -> None:
        """Process messages until stop_event, ``until_passages`` results or ``timeout`` s."""
        deadline = None if timeout is None else time.monotonic() + timeout
        next_status = time.monotonic() + self.status_every
        while not self.stop_event.is_set():
            if deadline is not None and time.monotonic() > deadline:
                break
            if until_passages is not None and self.n_results >= until_passages:
                break
            if self.subscriber is None:
                if not self._ready_to_subscribe():
                    self.stop_event.wait(0.01)  # waiting for the first connection
                    continue
                self._subscribe()
            try:
                msg = self.subscriber.get(timeout=0.1)
            except queue.Empty:
                msg = None
            self._log_rejected()
            if msg is not None:
                self.last_message_at = time.monotonic()
                self.received[msg.kind] += 1
                self._write_received(msg)
                if self._catch_up is not None:
                    self._catch_up.append(msg)
                else:
                    self._feed(msg)
                # After the work too: a diagnosis may take a second, the queue filled meanwhile.
                self.last_message_at = time.monotonic()
            if self._catch_up is not None and self._catch_up_over():
                self._end_catch_up()
            if time.monotonic() >= next_status:
                next_status += self.status_every
                st = self.status()
                data = wire.encode_json(st, "bridgeid.Status")
                self._outbox.put(("status", data))
                self._write("status", data)
                if self._on_status is not None:
                    self._on_status(st)
                if self.view is not None:
                    self.view.offer_status(self._view_clock_ns, st)

    def _write(self, kind: str, data: bytes) -> None:
        if self._log is not None:
            self._put(kind, data, log_time_ns=time.time_ns())

    def _put(self, kind: str, data: bytes, **kw) -> None:
        """Queue a message for the log. Once the log has stopped (disk full) it keeps the
        error in :attr:`log_error` and sets ``stop_event`` instead of raising: it is called
        from the pipeline's threads (results come from the diagnosis thread too), and the
        process must stop whole, from its main loop."""
        if self.log_error is not None:
            return
        try:
            self._log.put(kind, data, **kw)
        except LogError as exc:
            self.log_error = exc
            self.stop_event.set()

    def _write_received(self, msg: Received) -> None:
        """Queue a received message for the log, the bytes as received, stamped now; a block's
        or frame's start and seq come from the subscriber's decoding (not decoded again)."""
        if self._log is None:
            return
        d = msg.decoded
        if msg.kind in ("raw", "frame") and d is not None:
            self._put(msg.kind, msg.payload, channel=msg.channel, publish_time_ns=d.start_ns,
                      log_time_ns=time.time_ns(), sequence=d.seq)
        else:
            self._put(msg.kind, msg.payload, channel=msg.channel, log_time_ns=time.time_ns())

    def _log_rejected(self) -> None:
        """Log each message the subscriber rejected (not decodable, a foreign key) as a
        ``rejected`` event with its first bytes, as the adapters log a bad sample."""
        recent = self.subscriber.stats.rejected_recent
        while recent:
            key, raw, reason = recent.popleft()
            log.warning("message on %s rejected: %s", key, reason)
            if self._log is not None:
                event = Event("rejected", time.time_ns(), "pipeline", key,
                              {"reason": reason[:500]}, raw)
                self._write("event", wire.encode_event(event))

    def _feed(self, msg: Received) -> None:
        try:
            if msg.kind == "raw":
                self._last_block_rx = time.monotonic()
                self.pipeline.feed_block(msg.decoded)
            elif msg.kind == "frame":
                self._last_block_rx = time.monotonic()
                self.pipeline.feed_frame(msg.decoded)
            elif msg.kind == "event":
                self.pipeline.feed_event(msg.decoded)
            if self.view is not None:
                self._show(msg)
        except Exception as exc:
            # one message: it is logged already; say what went wrong and go on.
            self.errors += 1
            log.exception("pipeline failed on a %s message", msg.kind)
            self._result({"passage": None, "site": self.site.name, "stage": "pipeline",
                          "status": "failed",
                          "reason": f"{msg.kind} message on {msg.key}: "
                                    f"{type(exc).__name__}: {exc}"})

    def _show(self, msg: Received) -> None:
        """Hand the message to the live view: the block or event, the passage state when it
        changed, the running integrals at most at the view's rate (data time)."""
        view = self.view
        if msg.kind == "event":
            view.offer_event(msg.decoded)
            return
        if msg.kind == "raw":
            view.offer_block(msg.decoded)
        elif msg.kind == "frame":
            view.offer_frame(msg.decoded)
        else:
            return
        block = msg.decoded
        self._view_clock_ns = max(self._view_clock_ns, block.end_ns)
        active = self.pipeline.active
        if active != self._view_active:
            self._view_active = active
            view.offer_passage_state(block.end_ns, active)
        if active and block.end_ns >= self._view_next_ns:
            self._view_next_ns = block.end_ns + int(1e9 / view.request.max_rate_hz)
            view.offer_integrals(block.end_ns, self.pipeline.live_integrals)

    def _catch_up_over(self) -> bool:
        """The subscriber's catch-up is complete and all it delivered is held here (it counts
        what it delivered; nothing is lost between, the queue is FIFO), or the hold timed out."""
        sub = self.subscriber
        if sub is not None and sub.history_complete.is_set():
            numbered = sum(1 for m in self._catch_up or () if m.kind != "preview")
            if numbered >= sub.catch_up_count:  # previews are not numbered nor counted
                return True
        return time.monotonic() >= self._catch_up_until

    def _end_catch_up(self) -> None:
        """Feed the messages held since subscribing, merged in time order (each key's own order
        kept: a device clock that jumped back stays as it came)."""
        held, self._catch_up = self._catch_up or [], None
        streams: dict[str, list[tuple[int, int, Received]]] = {}
        for msg in held:
            if msg.kind in ("raw", "frame"):
                t = msg.decoded.start_ns
            elif msg.kind == "event":
                t = msg.decoded.time_ns
            else:
                continue
            # events before blocks of the same time: an axle hit opens the passage
            streams.setdefault(msg.key, []).append((t, 0 if msg.kind == "event" else 1, msg))
        ends = [m.decoded.end_ns for m in held if m.kind in ("raw", "frame") and m.from_history]
        self.catch_up_until_ns = max(ends) if ends else None
        log.info("catch-up: %d messages (%d from the caches) from %d keys merged in time order",
                 len(held), sum(m.from_history for m in held), len(streams))
        for _, _, msg in heapq.merge(*streams.values(), key=lambda e: (e[0], e[1])):
            self._feed(msg)

    def drain(self, quiet_s: float = 0.3) -> int:
        """Log the messages still queued (a stop must not lose what already arrived), until none
        has come for ``quiet_s``; they are not identified. Returns how many were logged, once
        everything queued for the log is written."""
        n = 0
        while self.subscriber is not None:
            try:
                msg = self.subscriber.get(timeout=quiet_s)
            except queue.Empty:
                break
            self.received[msg.kind] += 1
            n += 1
            self._write_received(msg)
        if self._log is not None and self.log_error is None:
            try:
                self._log.wait()
            except LogError as exc:
                self.log_error = exc
        return n

    def close(self) -> None:
        """Stop subscribing, close the log (footer written), then the session. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.stop_event.set()
        try:
            if self.subscriber is not None:
                self.subscriber.close()
            self.pipeline.close()  # the diagnosis in progress gets a few seconds, then skipped
            self._outbox.put(None)
            self._sender.join(timeout=10.0)
            if self._log is not None:
                self._log.close()  # what is queued is written first
            if self.recorder is not None:
                self.recorder.close()
                self.recorder = None
        finally:
            # whatever failed above: an open session keeps the process from exiting
            self.publisher.close()
            self.session.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
