"""The pipeline process: Zenoh → log everything → identify each passage → publish the result.

Every message received on ``bridgeid/<site>/**`` is written to MCAP as the very bytes received
(raw blocks, events, previews); raw blocks and events also feed the :class:`PassagePipeline`.
Each result is published on ``…/result`` and logged; a status message (channels, rates, last
values, event state, last result, current log file) goes on ``…/status`` every ``status_every``
seconds and to the terminal through ``on_status``.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Self

from acquire import wire
from acquire.transport import Publisher, Subscriber, ZenohSettings, open_session
from pipeline import __version__
from pipeline.config import SiteConfig
from pipeline.passages import PassagePipeline
from pipeline.recorder import LoggingSettings, McapRecorder, parse_logging

log = logging.getLogger(__name__)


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
    """

    def __init__(self, site: SiteConfig, zenoh: ZenohSettings, *, log_dir: str | Path | None,
                 logging: LoggingSettings | None = None,
                 on_result: Callable[[dict], None] | None = None,
                 on_status: Callable[[dict], None] | None = None,
                 status_every: float = 1.0, diagnose: bool = True) -> None:
        self.site = site
        self.session = open_session(zenoh)
        self.publisher = Publisher(self.session, site.name)
        # Outgoing messages go through a queue to a publishing thread: the loop that drains the
        # subscriber must never block on Zenoh itself, or a full inbound queue (whose Zenoh
        # delivery thread waits on us) and a BLOCK publish (which waits on Zenoh) deadlock.
        self._outbox: queue.Queue = queue.Queue()
        self._sender = threading.Thread(target=self._send_loop, name="pipeline-publish",
                                        daemon=True)
        self._sender.start()
        self.recorder = None
        if log_dir is not None:
            settings = logging or parse_logging(dict(site.logging), site.path)
            self.recorder = McapRecorder(log_dir, site.name, site.text, __version__, settings,
                                         on_new_file=self._announce_file)
        self._on_result = on_result or (lambda r: None)
        self._on_status = on_status
        self.status_every = status_every
        self.pipeline = PassagePipeline(site, on_result=self._result, diagnose=diagnose,
                                        diagnose_async=True)
        self.subscriber = Subscriber(self.session, site.name, kinds={"raw", "event", "preview"},
                                     maxsize=8192)
        self.stop_event = threading.Event()
        self.results: list[dict] = []  # every result message, both stages
        self.latencies_ms: list[float] = []
        self.received = {"raw": 0, "event": 0, "preview": 0}
        self._last_block_rx = 0.0
        self.last_message_at = 0.0  # monotonic time a message was last taken from the queue
        self._started = time.monotonic()
        self._rates: dict[str, tuple[float, int]] = {}
        self.errors = 0  # messages the pipeline failed on (each logged and reported, see run)
        self._closed = False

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
        if self._last_block_rx and result.get("stage") != "diagnosis":
            # Latency from the arrival of the block that completed the passage to the result.
            result["latency_ms"] = (time.monotonic() - self._last_block_rx) * 1e3
            self.latencies_ms.append(result["latency_ms"])
        data = wire.encode_json(result, "bridgeid.Result")
        self._outbox.put(("result", data))
        if self.recorder is not None:
            self.recorder.write_bytes("result", data)
        self.results.append(result)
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
            "failed": c.failed, "events": c.events, "received": dict(self.received),
            "errors": self.errors,
            "rejected_messages": self.subscriber.stats.rejected,
            "last_result": None if last is None else {
                k: last.get(k) for k in ("passage", "stage", "status", "EI", "EI_std")},
            "current_file": str(self.recorder.current_path) if self.recorder else None,
        })

    def run(self, *, until_passages: int | None = None, timeout: float | None = None) -> None:
        """Process messages until stop_event, ``until_passages`` results or ``timeout`` s."""
        deadline = None if timeout is None else time.monotonic() + timeout
        next_status = time.monotonic() + self.status_every
        while not self.stop_event.is_set():
            if deadline is not None and time.monotonic() > deadline:
                break
            if until_passages is not None and len(self.results) >= until_passages:
                break
            try:
                msg = self.subscriber.get(timeout=0.1)
            except queue.Empty:
                msg = None
            if msg is not None:
                self.last_message_at = time.monotonic()
                self.received[msg.kind] += 1
                if self.recorder is not None:
                    self.recorder.write_bytes(msg.kind, msg.payload, channel=msg.channel)
                try:
                    if msg.kind == "raw":
                        self._last_block_rx = time.monotonic()
                        self.pipeline.feed_block(msg.decoded)
                    elif msg.kind == "event":
                        self.pipeline.feed_event(msg.decoded)
                except Exception as exc:
                    # one message: it is logged already; say what went wrong and go on.
                    self.errors += 1
                    log.exception("pipeline failed on a %s message", msg.kind)
                    self._result({"passage": None, "site": self.site.name, "stage": "pipeline",
                                  "status": "failed",
                                  "reason": f"{msg.kind} message on {msg.key}: "
                                            f"{type(exc).__name__}: {exc}"})
                # After the work too: a diagnosis may take a second, the queue filled meanwhile.
                self.last_message_at = time.monotonic()
            if time.monotonic() >= next_status:
                next_status += self.status_every
                st = self.status()
                data = wire.encode_json(st, "bridgeid.Status")
                self._outbox.put(("status", data))
                if self.recorder is not None:
                    self.recorder.write_bytes("status", data)
                if self._on_status is not None:
                    self._on_status(st)

    def drain(self, quiet_s: float = 0.3) -> int:
        """Log the messages still queued (a stop must not lose what already arrived), until none
        has come for ``quiet_s``; they are not identified. Returns how many were logged."""
        n = 0
        while True:
            try:
                msg = self.subscriber.get(timeout=quiet_s)
            except queue.Empty:
                return n
            self.received[msg.kind] += 1
            n += 1
            if self.recorder is not None:
                self.recorder.write_bytes(msg.kind, msg.payload, channel=msg.channel)

    def close(self) -> None:
        """Stop subscribing, close the log (footer written), then the session. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.stop_event.set()
        self.subscriber.close()
        self.pipeline.close()  # finishes the diagnoses in progress (their results are logged)
        self._outbox.put(None)
        self._sender.join(timeout=10.0)
        if self.recorder is not None:
            self.recorder.close()
            self.recorder = None
        self.publisher.close()
        self.session.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
