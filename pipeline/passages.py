"""From sample blocks and events to identified passages: the pipeline's in-process core.

Blocks of every channel are aligned on a common grid (:class:`ChannelAligner`), passages are
cut by the onset/decay detector (:class:`PassageAssembler`), and every completed passage is handed
to :func:`~pipeline.identify.passage.identify_passage` together with the window the detector
found. The live pipeline, replay and ``bridgeid identify LOG.mcap`` all run this class, so they
give the same results on the same samples; the streaming stages themselves are chunk-invariant.

Vehicle timing: a ``vehicle`` event (from axle detectors: entry time and measured speed) moves
the site's declared vehicles to that entry time and speed; without one, the declared vehicles are
placed at the detected onset with their declared speeds (only the time-domain shape depends on
the entry time; W₀ and hence EI do not).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from acquire.block import Event, SampleBlock
from pipeline.config import SiteConfig
from pipeline.errors import BridgeidError
from pipeline.identify.integrals import Window
from pipeline.identify.passage import fundamental_frequency, identify_passage
from pipeline.stream.align import ChannelAligner
from pipeline.stream.detect import AxleEvent, DetectParams
from pipeline.stream.passage import CompletedPassage, PassageAssembler


def detect_params(site: SiteConfig) -> DetectParams:
    """Detection parameters from the site's [identify] options and the model's f₁."""
    opts = site.identify
    f1 = fundamental_frequency(site, site.structure.EI_design or 1.0)
    lead = min(0.5, 0.1 * opts.pre_window)
    if site.vehicles and not site.axle_detectors:
        # Without an axle detector the onset is seen only once the vehicle is close enough to a
        # sensor to move it above the noise, possibly after it has crossed several spans. The
        # window must start before the vehicle entered: at most (sensor x)/(speed) before the
        # onset, whatever the sensitivity.
        slowest = min(v.speed for v in site.vehicles)
        lead = max(lead, max(s.x for s in site.sensors) / slowest)
    return DetectParams(
        f1_hz=f1, n_periods=opts.hold_periods, k_on=opts.onset_k, k_off=opts.decay_k,
        pre_s=opts.pre_window, max_duration_s=max(opts.max_duration, 2 * lead), lead_s=lead)


def site_channels(site: SiteConfig) -> list[str]:
    """Response channels of the configured sensors, in config order."""
    return [("w:" if s.quantity == "displacement" else "e:") + s.id for s in site.sensors]


@dataclass
class PassageCounters:
    """What the pipeline has seen: blocks and samples per channel, passages, rejects."""

    blocks: dict[str, int] = field(default_factory=dict)
    samples: dict[str, int] = field(default_factory=dict)
    ignored_blocks: int = 0  # blocks of channels the site does not use (still logged)
    passages: int = 0
    aborted: int = 0
    failed: int = 0
    events: int = 0


class PassagePipeline:
    """Blocks and events in, result dicts out (via ``on_result``).

    channels: the channels to align; default the site's response channels plus any ``F:``/``x:``
    channel named by the site's vehicles. Blocks of other channels are counted and ignored.
    """

    def __init__(self, site: SiteConfig, *, on_result: Callable[[dict], None] | None = None,
                 channels: list[str] | None = None, params: DetectParams | None = None):
        self.site = site
        self.params = params or detect_params(site)
        self.channels = channels or site_channels(site)
        self.on_result = on_result or (lambda r: None)
        self.counters = PassageCounters()
        self.results: list[dict] = []
        self._aligner: ChannelAligner | None = None
        self._assembler = PassageAssembler(self.params)
        self._vehicle_events: list[Event] = []
        self._n_aborted_seen = 0

    # -- inputs ------------------------------------------------------------------------------
    def feed_block(self, block: SampleBlock) -> None:
        c = self.counters
        if block.channel not in self.channels:
            c.ignored_blocks += 1
            return
        c.blocks[block.channel] = c.blocks.get(block.channel, 0) + 1
        c.samples[block.channel] = c.samples.get(block.channel, 0) + block.n
        if self._aligner is None:
            self._aligner = ChannelAligner(self.channels, block.rate_hz)
        self._aligner.update(block)
        for item in self._aligner.pop():
            self._assembler.update(item)
        self._collect()

    def feed_event(self, event: Event) -> None:
        """Axle hits start a passage (they come before the vehicle enters); a vehicle event
        (speed, entry time) sets the vehicle's timing and the earliest possible end."""
        self.counters.events += 1
        if event.kind == "axle":
            slowest = min((v.speed for v in self.site.vehicles), default=None)
            if slowest:
                first = min((d.x for d in self.site.axle_detectors), default=0.0)
                span = self.site.structure.length - first + max(
                    v.length for v in self.site.vehicles)
                self._assembler.add_axle(AxleEvent(event.time_ns,
                                                   event.time_ns + int(span / slowest * 1e9)))
            return
        if event.kind != "vehicle":
            return
        self._vehicle_events.append(event)
        entry = int(event.data["entry_time_ns"])
        speed = float(event.data["speed"])
        v = self._vehicle(event.data.get("vehicle"))
        L = self.site.structure.length + (v.length if v else 0.0)
        self._assembler.add_axle(AxleEvent(entry, entry + int(L / speed * 1e9)))

    # -- outputs -----------------------------------------------------------------------------
    @property
    def live_integrals(self) -> dict[str, float]:
        return self._assembler.live_integrals()

    @property
    def active(self) -> bool:
        return self._assembler.active

    def _vehicle(self, vid):
        return next((v for v in self.site.vehicles if v.id == vid), None)

    def _collect(self) -> None:
        for cp in self._assembler.pop_completed():
            self.counters.passages += 1
            result = self.identify(cp)
            self.results.append(result)
            self.on_result(result)
        aborted = self._assembler.aborted
        for a in aborted[self._n_aborted_seen:]:
            self.counters.aborted += 1
            result = {"passage": self.counters.passages + self.counters.aborted,
                      "status": "aborted", "reason": a.reason, "start_ns": a.start_ns,
                      "onset_ns": a.onset_ns, "site": self.site.name}
            self.results.append(result)
            self.on_result(result)
        self._n_aborted_seen = len(aborted)

    def passage_site(self, cp: CompletedPassage) -> SiteConfig:
        """The site with its vehicles placed at this passage's entry time (s from cp.t0_ns)."""
        if not self.site.vehicles:
            return self.site
        w = cp.window
        events = [e for e in self._vehicle_events
                  if w.start_ns - 1e9 * self.params.pre_s <= int(e.data["entry_time_ns"])
                  <= w.end_ns]
        by_id = {e.data.get("vehicle"): e for e in events}
        first_declared = min(v.entry_time for v in self.site.vehicles)
        anchor = (events[0].data["entry_time_ns"] if events else w.onset_ns) - cp.t0_ns
        vehicles = []
        for v in self.site.vehicles:
            ev = by_id.get(v.id)
            if ev is not None:
                vehicles.append(replace(v, speed=float(ev.data["speed"]), entry_time=(
                    int(ev.data["entry_time_ns"]) - cp.t0_ns) / 1e9))
            else:
                vehicles.append(replace(v, entry_time=anchor / 1e9 + v.entry_time -
                                        first_declared))
        return replace(self.site, vehicles=tuple(vehicles))

    def identify(self, cp: CompletedPassage) -> dict:
        """Identify one completed passage; returns the result dict published on …/result."""
        t, channels, window = passage_arrays(cp)
        w = cp.window
        head = {"passage": self.counters.passages, "site": self.site.name, "t0_ns": cp.t0_ns,
                "window_ns": {"start": w.start_ns, "onset": w.onset_ns, "decay": w.decay_ns,
                              "end": w.end_ns}}
        try:
            site = self.passage_site(cp)
            res = identify_passage(site, t, channels, window=window)
        except BridgeidError as exc:
            self.counters.failed += 1
            return {**head, "status": "failed", "reason": str(exc)}
        return {**head, "status": "timed_out" if w.timed_out else "ok", **res.to_json(),
                "vehicles": [{"id": v.id, "speed": v.speed, "entry_time": v.entry_time}
                             for v in site.vehicles]}


def passage_arrays(cp: CompletedPassage) -> tuple[np.ndarray, dict[str, np.ndarray], Window]:
    """(t, channels, window) of a completed passage as :meth:`PassagePipeline.identify` uses
    them, for offline re-identification of the very same samples."""
    n = len(next(iter(cp.channels.values())))
    w = cp.window
    return (np.arange(n) / cp.rate_hz, dict(cp.channels),
            Window((w.start_ns - cp.t0_ns) / 1e9, (w.end_ns - cp.t0_ns) / 1e9,
                   (w.end_ns - w.decay_ns) / 1e9, w.timed_out))
