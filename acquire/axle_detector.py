"""Vehicle speed and entry time from axle-detector hits at known positions (pure logic).

Detectors lie along the lane at positions ``x`` (m, increasing in the direction of travel, bridge
entry at ``x_entry``). Each hit arrives as ``Event(kind="axle", time_ns=..., data={"detector":
<id>})`` (as the CAN adapter emits them). Grouping and speed:

* a vehicle's axles hit the first detector in a burst; a hit there more than ``vehicle_gap_s``
  after the previous one starts a new vehicle;
* the k-th hit of the vehicle at every detector is its k-th axle; axle k's speed is the
  least-squares slope of ``x_d`` against ``t_{d,k}`` (with two detectors: ``Δx / Δt``); the
  vehicle's speed is the mean over its axles;
* entry time of the first axle: ``t_{first, 0} + (x_entry - x_first) / v``;
* a vehicle is complete when every detector has seen as many hits as the first one and nothing
  has hit any detector for ``vehicle_gap_s``; it is then emitted as ``Event(kind="vehicle",
  data={"vehicle", "speed" (m/s), "entry_time_ns", "n_axles", "axle_offsets"})``, with
  ``axle_offsets`` (m) each axle's distance behind the first: the speed times the mean over the
  detectors of its hit's delay after the first axle's (what the site file declares as the axles'
  ``offset``; the streaming pipeline compares the two). Unequal hit counts (a missed or
  extra hit) give ``Event(kind="rejected", data={"reason": "axle_count_mismatch", ...})``.

Position channels ``x:<vehicle>`` (SampleBlocks of a measured track, m) pass through unchanged;
when a track first crosses ``x_entry`` a vehicle event is emitted with the speed from the two
samples around the crossing and ``n_axles`` None.

Time advances with the items fed (event times, block end times) or ``tick(now_ns)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from pipeline.core.block import Event, SampleBlock


@dataclass(frozen=True)
class Detector:
    """An axle detector: ``id`` as it appears in the axle event's ``data["detector"]``; ``x``,
    m, along the direction of travel; ``shift_ns``: taken off each hit's time to make it the
    arrival's unbiased estimate (half a sample for a detector that fires at the first sample
    at or after the axle, ``pipeline.identification.axle_hits``)."""

    id: str
    x: float
    shift_ns: int = 0


@dataclass
class _Vehicle:
    hits: dict[str, list[int]] = field(default_factory=dict)
    last_ns: int = 0


class AxleTracker:
    """Streaming grouping of axle hits into vehicles (see the module docstring).

    detectors: at least two, distinct positions; x_entry: bridge entry position, m;
    vehicle_gap_s: quiet time that separates vehicles (and completes one), s;
    source: ``source`` of the emitted events.
    """

    def __init__(self, detectors: Sequence[Detector], x_entry: float = 0.0,
                 vehicle_gap_s: float = 1.0, source: str = "axles") -> None:
        dets = sorted(detectors, key=lambda d: d.x)
        if len(dets) < 2:
            raise ValueError("need at least two axle detectors to measure speed")
        if len({d.x for d in dets}) != len(dets) or len({str(d.id) for d in dets}) != len(dets):
            raise ValueError(f"detector ids and positions must be distinct, got {dets}")
        if not vehicle_gap_s > 0:
            raise ValueError(f"vehicle_gap_s must be > 0, got {vehicle_gap_s}")
        self.detectors = [Detector(str(d.id), float(d.x), int(d.shift_ns)) for d in dets]
        self._shift = {d.id: d.shift_ns for d in self.detectors}
        self._x = {d.id: d.x for d in self.detectors}
        self.x_entry = float(x_entry)
        self.gap_ns = round(vehicle_gap_s * 1e9)
        self.source = source
        self._open: list[_Vehicle] = []
        self._count = 0
        self._tracks: dict[str, tuple[float, int] | None] = {}  # last (x, t_ns) per x-channel
        self._entered: set[str] = set()

    def update(self, item: Event | SampleBlock) -> list[Event | SampleBlock]:
        """Feed one item; returns position blocks passed through and vehicle events."""
        out: list[Event | SampleBlock] = []
        if isinstance(item, SampleBlock):
            if item.channel.startswith("x:"):
                out.append(item)
                out.extend(self._track(item))
            out.extend(self.tick(item.end_ns))
            return out
        if item.kind == "axle":
            out.extend(self.tick(item.time_ns))
            det = str(item.data.get("detector"))
            self._hit(det, int(item.time_ns) - self._shift.get(det, 0), out)
        else:
            out.extend(self.tick(item.time_ns))
        return out

    def tick(self, now_ns: int) -> list[Event]:
        """Complete the vehicles quiet for ``vehicle_gap_s`` at ``now_ns``."""
        out: list[Event] = []
        keep = []
        for v in self._open:
            if now_ns - v.last_ns > self.gap_ns:
                out.append(self._finish(v))
            else:
                keep.append(v)
        self._open = keep
        return out

    def flush(self) -> list[Event]:
        """Complete every open vehicle now (end of the record)."""
        out = [self._finish(v) for v in self._open]
        self._open = []
        return out

    # ---- internals ------------------------------------------------------------------------

    def _hit(self, det: str, t_ns: int, out: list) -> None:
        if det not in self._x:
            out.append(Event(kind="rejected", time_ns=t_ns, source=self.source,
                             data={"reason": "unknown_detector", "detector": det}))
            return
        first = self.detectors[0].id
        if det == first:
            last = self._open[-1] if self._open else None
            if last is None or t_ns - last.hits.get(first, [-self.gap_ns - 1])[-1] > self.gap_ns:
                last = _Vehicle()
                self._open.append(last)
        else:
            # the oldest open vehicle still missing hits at this detector gets it
            last = next((v for v in self._open
                         if len(v.hits.get(det, [])) < len(v.hits.get(first, []))), None)
            if last is None:
                out.append(Event(kind="rejected", time_ns=t_ns, source=self.source,
                                 data={"reason": "orphan_hit", "detector": det}))
                return
        last.hits.setdefault(det, []).append(t_ns)
        last.last_ns = max(last.last_ns, t_ns)

    def _complete_counts(self, v: _Vehicle) -> bool:
        counts = {len(v.hits.get(d.id, [])) for d in self.detectors}
        return len(counts) == 1

    def _finish(self, v: _Vehicle) -> Event:
        first = self.detectors[0].id
        t_first = v.hits.get(first, [])
        if not self._complete_counts(v):
            return Event(kind="rejected", time_ns=v.last_ns, source=self.source,
                         data={"reason": "axle_count_mismatch",
                               "hits": {d: len(h) for d, h in v.hits.items()}})
        x = np.array([d.x for d in self.detectors])
        speeds = []
        for k in range(len(t_first)):
            t = np.array([v.hits[d.id][k] for d in self.detectors], dtype=np.float64) * 1e-9
            t -= t[0]
            if np.ptp(t) <= 0:
                continue
            speeds.append(float(np.polyfit(t, x, 1)[0]))
        self._count += 1
        vid = f"V{self._count}"
        if not speeds or not all(s > 0 for s in speeds):
            return Event(kind="rejected", time_ns=v.last_ns, source=self.source,
                         data={"reason": "bad_speed", "vehicle": vid, "speeds": speeds})
        speed = float(np.mean(speeds))
        entry = t_first[0] + round((self.x_entry - self.detectors[0].x) / speed * 1e9)
        hits = np.array([v.hits[d.id] for d in self.detectors], dtype=np.float64)  # (det, axle)
        delays = np.mean(hits - hits[:, :1], axis=0) * 1e-9
        return Event(kind="vehicle", time_ns=v.last_ns, source=self.source,
                     data={"vehicle": vid, "speed": speed, "entry_time_ns": int(entry),
                           "n_axles": len(t_first),
                           "axle_offsets": [float(speed * d) for d in delays]})

    def _track(self, block: SampleBlock) -> list[Event]:
        name = block.channel.split(":", 1)[1]
        if block.n == 0:
            return []
        last = (float(block.values[-1]),
                block.start_ns + round((block.n - 1) * 1e9 / block.rate_hz))
        if name in self._entered:
            self._tracks[name] = last
            return []
        t = block.start_ns + np.round(np.arange(block.n) * 1e9 / block.rate_hz).astype(np.int64)
        x = block.values
        prev = self._tracks.get(name)
        if prev is not None:
            x = np.concatenate([[prev[0]], x])
            t = np.concatenate([[prev[1]], t])
        self._tracks[name] = last
        idx = np.flatnonzero((x[:-1] < self.x_entry) & (x[1:] >= self.x_entry))
        if idx.size == 0:
            return []
        i = int(idx[0])
        dt = (t[i + 1] - t[i]) * 1e-9
        speed = float((x[i + 1] - x[i]) / dt)
        entry = t[i] + round((self.x_entry - x[i]) / speed * 1e9)
        self._entered.add(name)
        return [Event(kind="vehicle", time_ns=int(t[i + 1]), source=self.source,
                      channel=block.channel,
                      data={"vehicle": name, "speed": speed, "entry_time_ns": int(entry),
                            "n_axles": None})]


def site_tracker(site) -> AxleTracker | None:
    """The tracker for a site's ``[[axle_detectors]]`` (None without any): hits of one vehicle
    may be apart by the travel time between the outer detectors at the slowest declared
    speed, so the vehicle gap is 1.5 × that (at least 1 s). A detector that fires at the first
    sample at or after the axle has its hits taken half a sample of the device that sends the
    hits earlier."""
    if not site.axle_detectors:
        return None
    xs = [d.x for d in site.axle_detectors]
    slowest = min((v.speed for v in site.vehicles), default=1.0)
    gap = max(1.0, 1.5 * (max(xs) - min(xs)) / slowest)
    rate = next((dev.rate_hz for dev in site.devices
                 if any(ch.is_event for ch in dev.channels)), None)
    half = round(0.5e9 / rate) if rate else 0
    return AxleTracker([Detector(d.id, d.x, half if d.fires == "at_or_after" else 0)
                        for d in site.axle_detectors], vehicle_gap_s=gap)

