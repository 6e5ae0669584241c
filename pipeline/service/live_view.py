"""The live view: the pipeline's signals and results served over the Foxglove WebSocket protocol
(foxglove-sdk), so the Foxglove app plots them while the truck crosses, with no extension.

Every channel is JSON with a JSON Schema; times are the data's own (ns), so a plot's x axis is
the sensors' time. Topics (``w:s4`` becomes ``/bridgeid/w/s4``):

==============================  =============================================================
``/bridgeid/<q>/<id>``          every channel received (``w:``, ``e:``, ``F:``, ``x:``, ``T:``),
                                decimated to ≤ ``max_rate_hz``: ``value`` (bin mean), ``min``,
                                ``max``, in the channel's SI unit (:mod:`pipeline.stream.decimate`)
``/bridgeid/integral/<q>/<id>`` the pipeline's running ∫y dt of the passage in progress (m s, s);
                                for a measured force ``F:``, ∫F dt (N s) since the passage started
``/bridgeid/load``              declared axle loads on the bridge ``force`` (N) and their running
                                ∫F dt ``integral`` (N s) (:mod:`pipeline.stream.load_track`)
``/bridgeid/event``             every event as logged (axle hits, vehicles, faults)
``/bridgeid/passage``           ``state`` ``passage``/``idle``: a passage's start and its decay
``/bridgeid/result``            every result as published and logged (both stages)
``/bridgeid/ei``                the latest result flat: ``passage``, ``stage``, ``status``,
                                ``EI`` ± ``EI_std`` (N m²), ``per_sensor``
``/bridgeid/ei/<sensor>``       each sensor's own EI ± EI_std (N m²) per passage
``/bridgeid/status``            the pipeline's status message, each second
==============================  =============================================================

Off the hot path: the pipeline thread only puts references on a bounded queue
(:meth:`LiveView.offer_block` and the others never block: when the queue is full the item is
dropped and counted in :attr:`LiveView.dropped`); decimation, JSON and sending run on the view's
own thread, and a channel nobody subscribes to is not encoded at all. The thread shares the
interpreter with the pipeline, so it keeps to a budget (:data:`MAX_MESSAGES_PER_S`) rather than
take the pipeline's time when the data come faster than a view needs.
"""

from __future__ import annotations

import errno
import json
import logging
import math
import queue
import threading
import time
from typing import Self

import foxglove
import numpy as np

from pipeline.core import wire
from pipeline.core.block import Event, FrameBlock, SampleBlock
from pipeline.core.errors import BridgeidError
from pipeline.core.site.config import SiteConfig
from pipeline.core.site.devices import UNITS_BY_PREFIX
from pipeline.core.site.live_view import LiveViewRequest
from pipeline.service.view_guard import ViewGuard
from pipeline.stream.decimate import Decimator
from pipeline.stream.identifier import site_channels
from pipeline.stream.load_track import LoadTrack

log = logging.getLogger(__name__)

QUEUE_SIZE = 4096  # items (blocks, events, results) waiting for the view thread
#: The view's send budget: 16 channels at 100 Hz are 1600 messages/s; past this many the view
#: thread pauses (and drops what overflows its queue) instead of taking the pipeline's CPU.
MAX_MESSAGES_PER_S = 20_000
BUDGET_BURST_S = 0.1  # the budget saved up while idle: this many seconds' worth
#: Messages the server holds per client before dropping its oldest (the SDK's default is 1024,
#: less than two bursts of the budget); a client that cannot keep up loses the oldest samples, never the
#: pipeline's time.
CLIENT_BACKLOG = 8192
PREFIX = "/bridgeid"

_SCHEMA = "https://json-schema.org/draft/2020-12/schema"
SAMPLE_SCHEMA = {
    "$schema": _SCHEMA, "title": "bridgeid.view.Sample", "type": "object",
    "description": "A bin of decimated samples of one channel, in the channel's SI unit "
                   "(metadata 'unit'); time = the bin's middle.",
    "properties": {"value": {"type": "number", "description": "mean of the bin"},
                   "min": {"type": "number"}, "max": {"type": "number"}},
    "required": ["value", "min", "max"],
}
INTEGRAL_SCHEMA = {
    "$schema": _SCHEMA, "title": "bridgeid.view.Integral", "type": "object",
    "description": "Running ∫y dt of the passage in progress (unit × s, metadata 'unit').",
    "properties": {"value": {"type": "number"}}, "required": ["value"],
}
LOAD_SCHEMA = {
    "$schema": _SCHEMA, "title": "bridgeid.view.Load", "type": "object",
    "description": "Declared axle loads on the bridge (N) and their running integral since "
                   "the latest vehicle's entry (N s).",
    "properties": {"force": {"type": "number"}, "integral": {"type": "number"}},
    "required": ["force", "integral"],
}
PASSAGE_SCHEMA = {
    "$schema": _SCHEMA, "title": "bridgeid.view.Passage", "type": "object",
    "description": "The pipeline's passage state: 'passage' from a passage's start, 'idle' "
                   "once it decayed (or was aborted).",
    "properties": {"state": {"type": "string", "enum": ["passage", "idle"]}},
    "required": ["state"],
}
EI_SCHEMA = {
    "$schema": _SCHEMA, "title": "bridgeid.view.EI", "type": "object",
    "description": "A result, flat: EI ± EI_std in N m² (standard uncertainty).",
    "properties": {"passage": {"type": ["integer", "null"]}, "stage": {"type": ["string", "null"]},
                   "status": {"type": "string"}, "EI": {"type": ["number", "null"]},
                   "EI_std": {"type": ["number", "null"]}, "EI_unit": {"type": "string"},
                   "per_sensor": {"type": "array"}},
    "required": ["passage", "stage", "status", "EI", "EI_std", "EI_unit"],
}
SENSOR_EI_SCHEMA = {
    "$schema": _SCHEMA, "title": "bridgeid.view.SensorEI", "type": "object",
    "description": "One sensor's own EI ± EI_std of a passage, N m².",
    "properties": {"passage": {"type": ["integer", "null"]}, "EI": {"type": "number"},
                   "EI_std": {"type": "number"}},
    "required": ["passage", "EI", "EI_std"],
}
_WIRE_SCHEMAS = {name: json.loads(json.dumps(s)) for name, s in wire.JSON_SCHEMAS.items()}


class LiveViewError(BridgeidError):
    """The live view could not be served (its port is in use, the address is not this host's)."""


def channel_topic(channel: str) -> str:
    """``w:s4`` → ``/bridgeid/w/s4`` (a channel name is ``<quantity>:<id>``)."""
    quantity, _, ident = channel.partition(":")
    return f"{PREFIX}/{quantity}/{ident}" if ident else f"{PREFIX}/{quantity}"


def ei_summary(result: dict) -> dict:
    """The flat ``/bridgeid/ei`` message of a result (EI and σ None where it has none)."""
    return {"passage": result.get("passage"), "stage": result.get("stage"),
            "status": str(result.get("status")), "EI": result.get("EI"),
            "EI_std": result.get("EI_std"), "EI_unit": "N m^2",
            "per_sensor": [{"id": s.get("id"), "EI": s.get("EI"), "EI_std": s.get("EI_std")}
                           for s in result.get("per_sensor") or ()]}


class LiveView:
    """A Foxglove WebSocket server fed by the pipeline process. Use :meth:`start`."""

    def __init__(self, site: SiteConfig, request: LiveViewRequest,
                 server: foxglove.WebSocketServer, context: foxglove.Context, *,
                 queue_size: int = QUEUE_SIZE, showing: bool = True,
                 guard: ViewGuard | None = None) -> None:
        self.site, self.request = site, request
        self.server, self.context = server, context
        self.guard = guard  # what clients connect to (None: the SDK's server directly)
        self.port = guard.port if guard is not None else server.port
        self.url = f"ws://{request.host}:{self.port}"
        self._ids: frozenset[int] = frozenset()  # the advertised channels' ids, for the guard
        self.dropped = 0  # items not shown because the view lagged (the pipeline never waits)
        self.served = 0  # messages logged to a channel with a subscriber
        self.shown = 0  # items taken from the queue and shown
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._channels: dict[str, foxglove.Channel] = {}
        self._decimators: dict[str, Decimator] = {}
        self._loads = LoadTrack(site)
        self._in_passage = False  # the passage state last shown
        self._force_totals: dict[str, float] = {}  # F: channel → ∫F dt since the passage began
        self._load_clock = next(iter(site_channels(site)), None)
        self._advertise_known()
        self._budget = MAX_MESSAGES_PER_S * BUDGET_BURST_S  # messages it may send now ...
        self._budget_at = time.monotonic()  # ... counted at this time ...
        self._budget_served = 0  # ... when it had served this many
        self._stopped = False  # close() was called
        self._discard = False  # the thread drops what is queued (closing)
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        if showing:
            self.show()

    def show(self) -> None:
        """Start the view's thread (done at once unless ``showing=False``)."""
        self._thread.start()

    @classmethod
    def start(cls, site: SiteConfig, request: LiveViewRequest, *, queue_size: int = QUEUE_SIZE,
              showing: bool = True) -> Self:
        """Bind the server on ``request.host:request.port``; LiveViewError (one line naming the
        address) when that fails. queue_size: items waiting for the view thread; showing:
        start that thread now (else :meth:`show`)."""
        context = foxglove.Context()
        try:  # the SDK's server, reached through the guard only: loopback, a port of its own
            server = foxglove.start_server(name=f"bridgeid {site.name}", host="127.0.0.1",
                                           port=0, context=context,
                                           message_backlog_size=CLIENT_BACKLOG)
        except RuntimeError as exc:
            why = str(exc).removeprefix("FoxgloveError: ")
            raise LiveViewError(f"live view: cannot serve on {request.host}:{request.port}: "
                                f"{why}") from exc
        views: list[LiveView] = []  # the guard asks the view for its channels' ids
        try:  # the guard holds the view's port: bounded (pipeline.service.view_guard)
            guard = ViewGuard(request.host, request.port, server.port,
                              lambda: views[0]._ids if views else frozenset())
        except OSError as exc:
            server.stop()
            if exc.errno == errno.EADDRINUSE:
                raise LiveViewError(f"live view: port {request.port} on {request.host} is in "
                                    "use") from exc
            raise LiveViewError(f"live view: cannot serve on {request.host}:{request.port}: "
                                f"{exc.strerror or exc}") from exc
        views.append(cls(site, request, server, context, queue_size=queue_size,
                         showing=showing, guard=guard))
        return views[0]

    # -- from the pipeline thread: never blocks ----------------------------------------------
    def _offer(self, item: tuple) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def offer_block(self, block: SampleBlock) -> None:
        """A raw block as received."""
        self._offer(("block", block))

    def offer_frame(self, frame: FrameBlock) -> None:
        """A device's frame as received: one item, cut into its rows' blocks on the view's
        thread (a frame of many channels must not fill the queue)."""
        self._offer(("frame", frame))

    def offer_integrals(self, t_ns: int, integrals: dict[str, float]) -> None:
        """The running integrals (channel → ∫y dt) at data time ``t_ns``."""
        self._offer(("integrals", t_ns, integrals))

    def offer_event(self, event: Event) -> None:
        self._offer(("event", event))

    def offer_passage_state(self, t_ns: int, active: bool) -> None:
        self._offer(("passage", t_ns, active))

    def offer_result(self, t_ns: int, result: dict) -> None:
        """A result message (finite numbers only, as published) at data time ``t_ns``."""
        self._offer(("result", t_ns, result))

    def offer_status(self, t_ns: int, status: dict) -> None:
        self._offer(("status", t_ns, status))

    # -- the view thread ---------------------------------------------------------------------
    def _run(self) -> None:
        handlers = {"block": self._block, "frame": self._frame, "integrals": self._integrals, "event": self._event,
                    "passage": self._passage, "result": self._result, "status": self._status}
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self._discard:
                continue  # stopping: what is still queued is not shown (a stop stays quick)
            try:
                handlers[item[0]](*item[1:])
            except Exception:
                log.exception("live view: could not show a %s item", item[0])
            self.shown += 1
            self._keep_to_budget()

    def _keep_to_budget(self) -> None:
        """At most MAX_MESSAGES_PER_S on average (a token bucket holding BUDGET_BURST_S of
        them): past it the thread waits (the interpreter is then the pipeline's; what overflows
        the queue meanwhile is dropped and counted). A late wake-up is made up afterwards."""
        now = time.monotonic()
        earned = (now - self._budget_at) * MAX_MESSAGES_PER_S
        self._budget = min(self._budget + earned, MAX_MESSAGES_PER_S * BUDGET_BURST_S)
        self._budget -= self.served - self._budget_served
        self._budget_at, self._budget_served = now, self.served
        if self._budget < 0:
            time.sleep(-self._budget / MAX_MESSAGES_PER_S)  # a rate limit, not a sync

    def _advertise_known(self) -> None:
        """Every channel the site names, advertised at once: a client subscribes before the
        first message (a channel made when its first message comes loses that message)."""
        units = {n: UNITS_BY_PREFIX.get(n.partition(":")[0], "") for n in site_channels(self.site)}
        units.update({c.name: c.units for d in self.site.devices for c in d.channels
                      if not c.name.startswith("axle:")})  # axle channels are events
        units.update({p.channel: "N" for p in self.site.pulses})
        for name, unit in units.items():
            self._channel(channel_topic(name), SAMPLE_SCHEMA, unit)
        for name in [*site_channels(self.site), *(n for n in units if n.startswith("F:"))]:
            self._integral_channel(name)
        for s in self.site.sensors:
            self._channel(f"{PREFIX}/ei/{s.id}", SENSOR_EI_SCHEMA, "N m^2")
        for topic, schema, unit in (
                ("event", _WIRE_SCHEMAS["bridgeid.Event"], ""), ("passage", PASSAGE_SCHEMA, ""),
                ("result", _WIRE_SCHEMAS["bridgeid.Result"], ""), ("ei", EI_SCHEMA, "N m^2"),
                ("status", _WIRE_SCHEMAS["bridgeid.Status"], ""), ("load", LOAD_SCHEMA, "N")):
            self._channel(f"{PREFIX}/{topic}", schema, unit)

    def _integral_channel(self, channel: str) -> foxglove.Channel:
        unit = {"w": "m s", "F": "N s"}.get(channel.partition(":")[0], "s")
        return self._channel(PREFIX + "/integral" + channel_topic(channel)[len(PREFIX):],
                             INTEGRAL_SCHEMA, unit)

    def _channel(self, topic: str, schema: dict, unit: str = "") -> foxglove.Channel:
        ch = self._channels.get(topic)
        if ch is None:
            ch = foxglove.Channel(topic, schema=schema, context=self.context,
                                  metadata={"unit": unit} if unit else None)
            self._channels[topic] = ch
            self._ids = self._ids | {ch.id()}  # replaced whole: read by the guard's threads
        return ch

    def _log(self, ch: foxglove.Channel, msg: dict | bytes, t_ns: int) -> None:
        if ch.has_sinks():
            ch.log(msg if isinstance(msg, bytes) else
                   json.dumps(msg, allow_nan=False).encode("utf-8"), log_time=int(t_ns))
            self.served += 1

    def _block(self, block: SampleBlock) -> None:
        dec = self._decimators.setdefault(block.channel, Decimator(self.request.max_rate_hz))
        bins = dec.update(block)
        ch = self._channel(channel_topic(block.channel), SAMPLE_SCHEMA, block.units)
        if ch.has_sinks():
            send = ch.base.log  # the bytes as they are: JSON written here (finite floats only)
            for t, v, lo, hi in zip(bins.t_ns.tolist(), bins.mean.tolist(), bins.min.tolist(),
                                    bins.max.tolist()):
                send(f'{{"value":{v!r},"min":{lo!r},"max":{hi!r}}}'.encode(), t)
            self.served += bins.n
        if block.channel.startswith("F:") and self._in_passage:
            self._force_integral(block.channel, bins, dec.factor / dec.rate_hz)
        if block.channel == self._load_clock:  # the declared loads, at the first sensor's bins
            load = self._channel(f"{PREFIX}/load", LOAD_SCHEMA, "N")
            if load.has_sinks():
                for t in bins.t_ns.tolist():
                    at = self._loads.at(t)
                    if at is not None:
                        self._log(load, {"force": at.force, "integral": at.integral}, t)

    def _frame(self, frame: FrameBlock) -> None:
        for k in range(len(frame.channels)):
            self._block(frame.block(k))

    def _force_integral(self, channel: str, bins, bin_s: float) -> None:
        """Running ∫F dt (N s) of a measured force since the passage started: Σ F_i · dt, as
        each bin's mean × its length ``bin_s`` (a bin with no finite sample adds nothing)."""
        running = self._force_totals.get(channel, 0.0) + np.cumsum(bins.mean * bin_s)
        if running.size:
            self._force_totals[channel] = float(running[-1])
        ch = self._integral_channel(channel)
        for t, value in zip(bins.t_ns.tolist(), running.tolist()):
            self._log(ch, {"value": value}, t)

    def _integrals(self, t_ns: int, integrals: dict[str, float]) -> None:
        for channel, value in integrals.items():
            if math.isfinite(value):
                self._log(self._integral_channel(channel), {"value": value}, t_ns)

    def _event(self, event: Event) -> None:
        self._loads.add(event)
        ch = self._channel(f"{PREFIX}/event", _WIRE_SCHEMAS["bridgeid.Event"])
        self._log(ch, wire.encode_event(event), event.time_ns)

    def _passage(self, t_ns: int, active: bool) -> None:
        if active and not self._in_passage:
            self._force_totals.clear()  # the measured forces' integrals start again
        self._in_passage = active
        ch = self._channel(f"{PREFIX}/passage", PASSAGE_SCHEMA)
        self._log(ch, {"state": "passage" if active else "idle"}, t_ns)

    def _result(self, t_ns: int, result: dict) -> None:
        self._log(self._channel(f"{PREFIX}/result", _WIRE_SCHEMAS["bridgeid.Result"]),
                  wire.encode_json(result, "bridgeid.Result"), t_ns)
        self._log(self._channel(f"{PREFIX}/ei", EI_SCHEMA, "N m^2"), ei_summary(result), t_ns)
        for s in result.get("per_sensor") or ():
            if s.get("EI") is not None and s.get("EI_std") is not None:
                ch = self._channel(f"{PREFIX}/ei/{s.get('id')}", SENSOR_EI_SCHEMA, "N m^2")
                self._log(ch, {"passage": result.get("passage"), "EI": s["EI"],
                               "EI_std": s["EI_std"]}, t_ns)

    def _status(self, t_ns: int, status: dict) -> None:
        self._log(self._channel(f"{PREFIX}/status", _WIRE_SCHEMAS["bridgeid.Status"]),
                  wire.encode_json(status, "bridgeid.Status"), t_ns)

    # -- lifetime ----------------------------------------------------------------------------
    def close(self, timeout: float = 2.0, *, drain: bool = False) -> None:
        """Stop the thread and the server. What is still queued is dropped (a stop stays
        quick), unless ``drain``: then it is shown first, within ``timeout`` s. Idempotent."""
        if self._stopped:
            return
        self._stopped = True
        self._discard = not drain
        if self._thread.is_alive():
            try:
                self._queue.put(None, timeout=timeout)
            except queue.Full:
                pass  # the thread is stuck; it is a daemon, the server goes anyway
            self._thread.join(timeout)
        for ch in self._channels.values():
            ch.close()
        self.server.stop()  # it closes its clients' sessions: the guard relays the close
        if self.guard is not None:
            self.guard.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
