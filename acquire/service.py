"""The acquisition process: the site's devices → sample blocks and events → Zenoh (and a log).

Adapters come from the site's ``[[devices]]`` through the registry; simulated kinds are fed with
the given signals. Axle hits from detector channels go through the :class:`AxleTracker`, which
turns them into ``vehicle`` events (entry time, measured speed). Every block and event is
published over Zenoh with congestion control BLOCK; a decimated preview per channel is published
for viewers. With ``recorder`` set, the very bytes published are also logged locally, so nothing
is lost while no subscriber is listening.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Self

import numpy as np

from acquire import sim_clock
from acquire.axle_detector import AxleTracker, Detector
from acquire.node import AcquisitionNode
from acquire.registry import make_adapter
from pipeline.core.block import Event, SampleBlock
from pipeline.core.config import SiteConfig
from pipeline.core.devices import DeviceSpec
from pipeline.core.errors import ConfigError
from pipeline.core.transport import Publisher


@dataclass
class AcquisitionCounters:
    """Published blocks per channel (and their last sequence number), events by kind."""

    blocks: dict[str, int] = field(default_factory=dict)
    last_seq: dict[str, int] = field(default_factory=dict)
    samples: dict[str, int] = field(default_factory=dict)
    events: dict[str, int] = field(default_factory=dict)
    last_value: dict[str, float] = field(default_factory=dict)


class AcquisitionService:
    """Runs the site's devices and publishes what they produce; a context manager.

    zenoh: where to publish (ZenohSettings or an open session); signals: channel → SI values
    for the simulated device kinds; preview_factor: decimation of the preview topic;
    recorder: optional local McapRecorder receiving the published bytes; adapters: adapters
    built by the caller (e.g. simulated devices with injected faults) instead of the site's.
    """

    def __init__(self, site: SiteConfig, zenoh, *, signals: Mapping[str, np.ndarray] | None = None,
                 specs: list[DeviceSpec] | None = None, preview_factor: int = 20,
                 recorder=None, adapters: list | None = None) -> None:
        self.site = site
        if adapters is not None:
            specs = [ad.spec for ad in adapters]
        self.specs = specs if specs is not None else list(site.devices)
        if not self.specs:
            raise ConfigError(f"{site.path}: devices: no [[devices]] to acquire from")
        self.adapters = list(adapters or [])
        for spec in self.specs if adapters is None else ():
            sig = None
            if spec.kind.startswith("sim_"):
                if signals is None:
                    raise ConfigError(f"{site.path}: device {spec.id!r} is simulated "
                                      f"({spec.kind}) but no simulated signals were given")
                sig = {ch.name: signals[ch.name] for ch in spec.channels if ch.name in signals}
            self.adapters.append(make_adapter(spec, sig))
        self._detector_sources = {spec.id for spec in self.specs if any(
            ch.name.startswith("axle:") for ch in spec.channels)}
        self.tracker = None
        if site.axle_detectors:
            xs = [d.x for d in site.axle_detectors]
            slowest = min((v.speed for v in site.vehicles), default=1.0)
            # Hits of one vehicle may be apart by the travel time between the outer detectors.
            gap = max(1.0, 1.5 * (max(xs) - min(xs)) / slowest)
            self.tracker = AxleTracker([Detector(d.id, d.x) for d in site.axle_detectors],
                                       vehicle_gap_s=gap)
        self.publisher = Publisher(zenoh, site.name)
        self.recorder = recorder
        self.preview_factor = preview_factor
        self.counters = AcquisitionCounters()
        self._lock = threading.Lock()
        self.node = AcquisitionNode(self.adapters, self._sink)

    # The sink is called by the node's threads, one call at a time (the node serialises them).
    def _sink(self, item: SampleBlock | Event) -> None:
        out = [item]
        if self.tracker is not None and (isinstance(item, Event) and item.kind == "axle"):
            out += self.tracker.update(item)
        elif (self.tracker is not None and isinstance(item, SampleBlock)
              and item.source in self._detector_sources):
            # Time advances for the tracker only on the clock of the device that reports the
            # hits: another device's host clock may run ahead of it by a fraction of a second,
            # which would close every vehicle after its first hit.
            out += self.tracker.tick(item.end_ns)
        for it in out:
            self._publish(it)

    def _publish(self, item: SampleBlock | Event) -> None:
        c = self.counters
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

    def start(self) -> AcquisitionService:
        n_sim = sum(1 for ad in self.adapters if ad.spec.kind.startswith("sim_"))
        if n_sim:
            # Simulated devices share one start, once every one of them has opened.
            sim_clock.expect(n_sim)
        self.node.start()
        return self

    def stop(self) -> None:
        """Stop the devices (flushing partial blocks), then the tracker, then the publisher."""
        self.node.stop()
        if self.tracker is not None:
            for ev in self.tracker.flush():
                self._publish(ev)
        self.publisher.close()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
