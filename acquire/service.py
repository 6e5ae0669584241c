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

import numpy as np

from acquire.axle_detector import AxleTracker, Detector
from acquire.block import Event, SampleBlock
from acquire.device_config import DeviceSpec, make_adapter, parse_devices
from acquire.node import AcquisitionNode
from acquire.transport import Publisher
from pipeline.config import SiteConfig
from pipeline.errors import ConfigError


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
    recorder: optional local McapRecorder receiving the published bytes.
    """

    def __init__(self, site: SiteConfig, zenoh, *, signals: Mapping[str, np.ndarray] | None = None,
                 specs: list[DeviceSpec] | None = None, preview_factor: int = 20,
                 recorder=None) -> None:
        self.site = site
        self.specs = specs if specs is not None else parse_devices(list(site.devices), site.path)
        if not self.specs:
            raise ConfigError(f"{site.path}: devices: no [[devices]] to acquire from")
        self.adapters = []
        for spec in self.specs:
            sig = None
            if spec.kind.startswith("sim_"):
                if signals is None:
                    raise ConfigError(f"{site.path}: device {spec.id!r} is simulated "
                                      f"({spec.kind}) but no simulated signals were given")
                sig = {ch.name: signals[ch.name] for ch in spec.channels if ch.name in signals}
            self.adapters.append(make_adapter(spec, sig))
        self.tracker = AxleTracker([Detector(d.id, d.x) for d in site.axle_detectors]) \
            if site.axle_detectors else None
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
        elif self.tracker is not None and isinstance(item, SampleBlock):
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

    def start(self) -> "AcquisitionService":
        self.node.start()
        return self

    def stop(self) -> None:
        """Stop the devices (flushing partial blocks), then the tracker, then the publisher."""
        self.node.stop()
        if self.tracker is not None:
            for ev in self.tracker.flush():
                self._publish(ev)
        self.publisher.close()

    def __enter__(self) -> "AcquisitionService":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
