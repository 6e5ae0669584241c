"""The acquisition process: the site's devices → sample blocks and events → Zenoh (and a log).

Adapters come from the site's ``[[devices]]`` through the registry; simulated kinds are fed with
the given signals. Axle hits from detector channels go through the :class:`AxleTracker`, which
turns them into ``vehicle`` events (entry time, measured speed). Every block and event is
published over Zenoh with congestion control BLOCK; a decimated preview per channel is published
for viewers. With ``recorder`` set, the very bytes published are also logged locally, so nothing
is lost while no subscriber is listening.

Status: every ``status_every`` s, and at once when a device faults, comes back or starts
rejecting everything (:mod:`acquire.device_status`), a ``bridgeid.Status`` message
``{"node": "acquisition", "state": "acquiring", "devices": {<id>: <health>}}`` goes on the status
topic (and to the recorder) and to ``on_status`` (the terminal of ``bridgeid live``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Self

import numpy as np

from acquire import sim_clock
from acquire.adapter import Adapter
from acquire.axle_detector import site_tracker
from acquire.device_status import DeviceHealth, alarm_s
from acquire.node import AcquisitionNode
from acquire.registry import make_adapter
from pipeline.core.block import Event, FrameBlock, SampleBlock
from pipeline.core.errors import ConfigError
from pipeline.core.site.config import SiteConfig
from pipeline.core.site.devices import DeviceSpec
from pipeline.core.transport import Publisher

log = logging.getLogger(__name__)


@dataclass
class AcquisitionCounters:
    """What the acquisition has published, cumulative.

    Attributes
    ----------
    blocks, samples : dict of str to int
        Per channel, blocks and samples published.
    last_seq : dict of str to int
        Per channel, the last block sequence number published.
    events : dict of str to int
        Events published, by kind.
    last_value : dict of str to float
        Per channel, the last sample published (SI units).
    devices : dict of str to DeviceHealth
        Per device id, its health (:class:`~acquire.device_status.DeviceHealth`).
    """

    blocks: dict[str, int] = field(default_factory=dict)
    last_seq: dict[str, int] = field(default_factory=dict)
    samples: dict[str, int] = field(default_factory=dict)
    events: dict[str, int] = field(default_factory=dict)
    last_value: dict[str, float] = field(default_factory=dict)
    devices: dict[str, DeviceHealth] = field(default_factory=dict)


def make_adapters(site: SiteConfig, specs: list[DeviceSpec],
                  signals: Mapping[str, np.ndarray] | None = None) -> list[Adapter]:
    """Build the adapters of some devices through the registry, opening nothing, so a device
    that cannot be built fails before anything is started.

    Parameters
    ----------
    site : SiteConfig
        The site (its path names it in errors).
    specs : list of DeviceSpec
        The devices.
    signals : mapping of str to numpy.ndarray, optional
        Channel → values in SI units for the simulated kinds.

    Returns
    -------
    list of Adapter
        In the order of ``specs``, not opened.

    Raises
    ------
    ConfigError
        A simulated device without ``signals``, or a real one with them.
    DeviceError
        An unknown kind or an adapter that cannot be imported
        (:func:`acquire.registry.adapter_class`).
    """
    adapters = []
    for spec in specs:
        sig = None
        if spec.kind.startswith("sim_"):
            if signals is None:
                raise ConfigError(f"{site.path}: device {spec.id!r} is simulated "
                                  f"({spec.kind}) but no simulated signals were given")
            sig = {ch.name: signals[ch.name] for ch in spec.channels if ch.name in signals}
        adapters.append(make_adapter(spec, sig))
    return adapters


class AcquisitionService:
    """Runs the site's devices and publishes what they produce; a context manager.

    Parameters
    ----------
    site : SiteConfig
    zenoh : ZenohSettings or session
        Where to publish: settings, or an open Zenoh session.
    signals : mapping of str to numpy.ndarray, optional
        Channel → values in SI units for the simulated device kinds.
    specs : list of DeviceSpec, optional
        The devices to run; default the site's ``[[devices]]``.
    preview_factor : int
        Decimation factor of the preview topic (0: no preview).
    recorder : McapRecorder, optional
        A local log receiving the very bytes published.
    adapters : list of Adapter, optional
        Adapters built by the caller (e.g. simulated devices with injected faults, or by
        :func:`make_adapters` before anything started) instead of the site's; their specs
        replace ``specs``.
    on_status : callable, optional
        Called with every status message (see the module docstring).
    status_every : float
        The interval between status messages, s.

    Raises
    ------
    ConfigError
        No device to acquire from, or as :func:`make_adapters`.
    DeviceError
        As :func:`make_adapters`.
    """

    def __init__(self, site: SiteConfig, zenoh, *, signals: Mapping[str, np.ndarray] | None = None,
                 specs: list[DeviceSpec] | None = None, preview_factor: int = 20,
                 recorder=None, adapters: list | None = None,
                 on_status: Callable[[dict], None] | None = None,
                 status_every: float = 1.0) -> None:
        self.site = site
        if adapters is not None:
            specs = [ad.spec for ad in adapters]
        self.specs = specs if specs is not None else list(site.devices)
        if not self.specs:
            raise ConfigError(f"{site.path}: devices: no [[devices]] to acquire from")
        self.adapters = list(adapters) if adapters is not None else make_adapters(
            site, self.specs, signals)
        self._detector_sources = {spec.id for spec in self.specs if any(
            ch.name.startswith("axle:") for ch in spec.channels)}
        self.tracker = site_tracker(site)
        self.publisher = Publisher(zenoh, site.name)
        self.recorder = recorder
        self.preview_factor = preview_factor
        self.counters = AcquisitionCounters(
            devices={spec.id: DeviceHealth(spec.kind, alarm_s(spec)) for spec in self.specs})
        self._lock = threading.Lock()
        self.node = AcquisitionNode(self.adapters, self._sink)
        self.on_status = on_status
        self.status_every = float(status_every)
        self._status_now = threading.Event()  # a device changed state: a status at once
        self._status_stop = threading.Event()
        self._status_thread: threading.Thread | None = None

    # The sink is called by the node's threads, one call at a time (the node serialises them).
    def _sink(self, item: SampleBlock | FrameBlock | Event) -> None:
        out = [item]
        if self.tracker is not None and (isinstance(item, Event) and item.kind == "axle"):
            out += self.tracker.update(item)
        elif (self.tracker is not None and isinstance(item, (SampleBlock, FrameBlock))
              and item.source in self._detector_sources):
            # Time advances for the tracker only on the clock of the device that reports the
            # hits: another device's host clock may run ahead of it by a fraction of a second,
            # which would close every vehicle after its first hit.
            out += self.tracker.tick(item.end_ns)
        for it in out:
            self._publish(it)

    def _publish_frame(self, f: FrameBlock) -> None:
        """One message for the frame; the counters, previews and health per channel as for
        its rows published one by one."""
        c = self.counters
        data = self.publisher.publish_frame(f)
        if self.recorder is not None:
            self.recorder.write_bytes("frame", data, channel=f.source,
                                      publish_time_ns=f.start_ns, sequence=f.seq)
        health = c.devices.get(f.source)
        now = False
        for k, name in enumerate(f.channels):
            c.blocks[name] = c.blocks.get(name, 0) + 1
            c.samples[name] = c.samples.get(name, 0) + f.n
            c.last_seq[name] = f.seq
            if f.n:
                c.last_value[name] = float(f.values[k, -1])
            row = f.block(k)
            if self.preview_factor and f.n >= self.preview_factor:
                prev = self.publisher.publish_preview(row, self.preview_factor)
                if self.recorder is not None:
                    self.recorder.write_bytes("preview", prev, channel=name,
                                              publish_time_ns=f.start_ns)
            if health is not None:
                now = health.add(row) or now
        if now:
            self._status_now.set()

    def _publish(self, item: SampleBlock | FrameBlock | Event) -> None:
        c = self.counters
        if isinstance(item, FrameBlock):
            self._publish_frame(item)
            return
        if isinstance(item, SampleBlock):
            data = self.publisher.publish_block(item)
            c.blocks[item.channel] = c.blocks.get(item.channel, 0) + 1
            c.samples[item.channel] = c.samples.get(item.channel, 0) + item.n
            c.last_seq[item.channel] = item.seq
            if item.n:
                c.last_value[item.channel] = float(item.values[-1])
            if self.recorder is not None:
                self.recorder.write_bytes("raw", data, channel=item.channel,
                                          publish_time_ns=item.start_ns, sequence=item.seq)
            if self.preview_factor and item.n >= self.preview_factor:
                prev = self.publisher.publish_preview(item, self.preview_factor)
                if self.recorder is not None:
                    self.recorder.write_bytes("preview", prev, channel=item.channel,
                                              publish_time_ns=item.start_ns)
        else:
            data = self.publisher.publish_event(item)
            c.events[item.kind] = c.events.get(item.kind, 0) + 1
            if self.recorder is not None:
                self.recorder.write_bytes("event", data, publish_time_ns=item.time_ns)
        health = c.devices.get(item.source)
        if health is not None and health.add(item):
            self._status_now.set()

    def status(self) -> dict:
        """The acquisition's status message.

        Returns
        -------
        dict
            ``{"node": "acquisition", "state": "acquiring", "devices": {id: health}}``, each
            device's rates in samples/s since the previous call.
        """
        now = time.monotonic()
        return {"node": "acquisition", "state": "acquiring",
                "devices": {dev: h.snapshot(now) for dev, h in self.counters.devices.items()}}

    def _emit_status(self) -> None:
        st = self.status()
        try:
            data = self.publisher.publish_status(st)
            if self.recorder is not None:
                self.recorder.write_bytes("status", data)
            if self.on_status is not None:
                self.on_status(st)
        except Exception:  # a status is not worth stopping acquisition for
            log.exception("could not publish the acquisition status")

    def _status_loop(self) -> None:
        """A status every status_every s, and at once on a state change or a pending alarm."""
        last = time.monotonic()
        next_at = last + self.status_every
        while not self._status_stop.is_set():
            now = time.monotonic()
            alarms = [a for h in self.counters.devices.values()
                      if (a := h.alarm_at()) is not None and a > last]
            wake = min([next_at, *alarms])
            self._status_now.wait(max(0.0, wake - now))
            if self._status_stop.is_set():
                break
            now = time.monotonic()
            if self._status_now.is_set() or now >= wake:
                self._status_now.clear()
                self._emit_status()
                last, next_at = now, now + self.status_every

    def start(self) -> AcquisitionService:
        """Start the devices' threads and the status thread.

        Returns
        -------
        AcquisitionService
            ``self``.
        """
        n_sim = sum(1 for ad in self.adapters if ad.spec.kind.startswith("sim_"))
        if n_sim:
            # Simulated devices share one start, once every one of them has opened.
            sim_clock.expect(n_sim)
        self.node.start()
        if self._status_thread is None:
            self._status_thread = threading.Thread(target=self._status_loop, daemon=True,
                                                   name="acquisition-status")
            self._status_thread.start()
        return self

    def stop(self) -> None:
        """Stop the devices (flushing partial blocks), then the tracker, the status (a last one
        is sent), then the publisher."""
        self.node.stop()
        if self.tracker is not None:
            for ev in self.tracker.flush():
                self._publish(ev)
        if self._status_thread is not None:
            self._status_stop.set()
            self._status_now.set()
            self._status_thread.join(5.0)
            self._status_thread = None
            self._emit_status()
        self.publisher.close()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
