"""What the passage pipeline takes from a site and from a frame: the detection parameters, the
channels it aligns, its counters, and which rows of a device's frame it uses (:class:`FramePlan`,
computed once per frame layout, so a frame of thousands of channels costs no step per channel
beyond the counters)."""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline.core.site.config import SiteConfig
from pipeline.identification.record import fundamental_frequency
from pipeline.stream.detect.types import DetectParams

__all__ = ["FramePlan", "PassageCounters", "detect_params", "frame_plan", "measured_load_channels",
           "site_channels"]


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
    return [s.channel for s in site.sensors]


def measured_load_channels(site: SiteConfig) -> list[str]:
    """The measured loads and positions a site's devices stream: ``F:<axle id>`` of a vehicle's
    axle, ``x:<vehicle id>``, a pulse's force channel — the channels identification reads by
    these names (pipeline/identification/loads.py). Only those a device declares: the aligner waits
    for every channel it is given, and a channel no device sends would hold every passage."""
    named = [f"F:{a.id}" for v in site.vehicles for a in v.axles]
    named += [f"x:{v.id}" for v in site.vehicles] + [p.channel for p in site.pulses]
    streamed = {ch.name for dev in site.devices for ch in dev.channels}
    return [ch for ch in dict.fromkeys(named) if ch in streamed]


@dataclass
class PassageCounters:
    """What the pipeline has seen: blocks and samples per channel, passages, rejects.

    A frame counts one block of each of its channels; it is tallied once per frame layout and
    spread over the channels only when :attr:`blocks` or :attr:`samples` is read (a status
    each second), not once per channel per frame."""

    ignored_blocks: int = 0  # blocks of channels the site does not use (still logged)
    passages: int = 0
    aborted: int = 0
    failed: int = 0
    events: int = 0
    rejected_events: int = 0  # events unfit to feed the detector (pipeline/core/event_limits.py)
    errors: int = 0  # blocks the streaming stages refused (each restarts them, see feed_block)
    _blocks: dict[str, int] = field(default_factory=dict, repr=False)
    _samples: dict[str, int] = field(default_factory=dict, repr=False)
    _tally: dict[tuple[str, ...], list[int]] = field(default_factory=dict, repr=False)

    def add_block(self, channel: str, n: int) -> None:
        """One block of ``n`` samples of ``channel``."""
        self._blocks[channel] = self._blocks.get(channel, 0) + 1
        self._samples[channel] = self._samples.get(channel, 0) + n

    def add_frame(self, channels: tuple[str, ...], n: int) -> None:
        """One block of ``n`` samples of each of ``channels`` (a frame)."""
        tally = self._tally.get(channels)
        if tally is None:
            self._tally[channels] = [1, n]
        else:
            tally[0] += 1
            tally[1] += n

    def _fold(self) -> None:
        for channels, (frames, samples) in self._tally.items():
            for name in channels:
                self._blocks[name] = self._blocks.get(name, 0) + frames
                self._samples[name] = self._samples.get(name, 0) + samples
        self._tally.clear()

    @property
    def blocks(self) -> dict[str, int]:
        """Blocks per aligned channel (a frame: one of each of its channels)."""
        self._fold()
        return self._blocks

    @property
    def samples(self) -> dict[str, int]:
        """Samples per aligned channel."""
        self._fold()
        return self._samples


@dataclass(frozen=True)
class FramePlan:
    """The rows of a frame layout the pipeline uses: ``used`` (names of aligned channels),
    ``temperature`` (row indices of ``T:`` channels), ``ignored`` (how many rows it does not
    align, counted like ignored blocks)."""

    used: tuple[str, ...]
    temperature: tuple[int, ...]
    ignored: int


def frame_plan(frame_channels: tuple[str, ...], aligned: list[str] | set[str]) -> FramePlan:
    """The :class:`FramePlan` of a frame with rows ``frame_channels`` for the ``aligned``
    channels of a pipeline."""
    wanted = set(aligned)
    used = tuple(c for c in frame_channels if c in wanted)
    temps = tuple(k for k, c in enumerate(frame_channels) if c.startswith("T:"))
    return FramePlan(used, temps, len(frame_channels) - len(used))
