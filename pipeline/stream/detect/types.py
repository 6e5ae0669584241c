"""The decay detector's parameters, its inputs (axle events) and outputs (passage windows),
and the sample counts its thresholds become (:mod:`pipeline.stream.detect.detector`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from pipeline.core.errors import ConfigError
from pipeline.stream._grid import n_samples

SCALE = float(2**20)
"""Quantum of the squared normalised deviation d² in the envelope sums: 2⁻²⁰."""
CLIP = float(2**20)
"""d² is clipped here before quantising (far above any k_off², so decisions are unchanged)."""
QMAX = int(CLIP * SCALE)
"""Quantised d² of a sample with no reference yet (counts as 'not quiet')."""
NOISE_RATIO = 4.0
"""A first reference after a gap whose σ exceeds this many times the noise before it is refused."""


@dataclass(frozen=True)
class DetectParams:
    """Validated detection parameters; durations in s, thresholds in σ of the reference noise.

    f1_hz: fundamental frequency of the structure, Hz (sets the hold). n_periods: hold length in
    fundamental periods. k_on / min_on_s: onset threshold and minimum duration. k_off / env_s:
    decay threshold on the RMS envelope and the envelope window. pre_s: reference (quiet) window;
    also the pre-window a completed passage carries for the baseline fit. ref_every_s: reference
    refresh interval while idle. lead_s: how far before the onset the integration window starts.
    max_duration_s: time-out after the onset. late_s: how late (in data time) an axle event may
    arrive and still act at its own sample. force_threshold: N, or None to ignore force channels.
    response_prefixes / force_prefixes: channel-name prefixes of each role. sigma_floor: lower bound
    of a reference σ (units of the channel), for noise-free simulated channels.
    """

    f1_hz: float
    n_periods: float = 5.0
    k_on: float = 5.0
    min_on_s: float = 0.02
    k_off: float = 2.0
    env_s: float = 0.05
    pre_s: float = 5.0
    ref_every_s: float = 1.0
    lead_s: float = 0.5
    max_duration_s: float = 120.0
    late_s: float = 5.0
    force_threshold: float | None = None
    response_prefixes: tuple[str, ...] = ("w:", "e:")
    force_prefixes: tuple[str, ...] = ("F:",)
    sigma_floor: float = 0.0

    def __post_init__(self) -> None:
        positive = ("f1_hz", "n_periods", "k_on", "min_on_s", "k_off", "env_s", "pre_s",
                    "ref_every_s", "max_duration_s")
        for key in positive:
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"detection parameter {key!r}: expected a finite number > 0, "
                                  f"got {value!r}")
        for key in ("lead_s", "sigma_floor", "late_s"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ConfigError(f"detection parameter {key!r}: expected a finite number >= 0, "
                                  f"got {value!r}")
        if self.force_threshold is not None and not math.isfinite(self.force_threshold):
            raise ConfigError(f"detection parameter 'force_threshold': expected a finite number "
                              f"or None, got {self.force_threshold!r}")
        if self.max_duration_s <= self.hold_s + self.min_on_s:
            raise ConfigError(f"detection parameter 'max_duration_s' = {self.max_duration_s} s must "
                              f"exceed hold ({self.hold_s} s) + min_on_s")
        if self.pre_s < self.env_s:
            raise ConfigError(f"detection parameter 'pre_s' = {self.pre_s} s must be >= env_s")

    @property
    def hold_s(self) -> float:
        """Hold time of the decay trigger, s: n_periods / f1_hz."""
        return self.n_periods / self.f1_hz


@dataclass(frozen=True)
class AxleEvent:
    """An axle detector hit at ``time_ns``; the structure is not clear of the vehicle before
    ``earliest_end_ns`` (default: no constraint beyond the hit itself). Integer ns."""

    time_ns: int
    earliest_end_ns: int | None = None


@dataclass(frozen=True)
class PassageWindow:
    """One detected passage, integer ns on the sample grid.

    start_ns: first sample of the integration window (onset − lead, not before the previous
    passage's end). onset_ns: first sample of the onset evidence. decay_ns: first sample of the
    quiet hold (== end_ns when timed out). end_ns: last sample of the hold (or of the time-out).
    """

    start_ns: int
    onset_ns: int
    end_ns: int
    decay_ns: int
    timed_out: bool


@dataclass(frozen=True)
class ActivePassage:
    """The passage in progress: its integration-window start and onset, integer ns."""

    start_ns: int
    onset_ns: int


@dataclass(frozen=True)
class SampleCounts:
    """Detection parameters turned into sample counts at one rate."""

    pre: int
    ref: int
    lead: int
    min_on: int
    env: int
    hold: int
    max_len: int
    late: int

    @classmethod
    def of(cls, params: DetectParams, rate_hz: float) -> SampleCounts:
        counts = cls(
            pre=n_samples(params.pre_s, rate_hz),
            ref=n_samples(params.ref_every_s, rate_hz),
            lead=n_samples(params.lead_s, rate_hz, minimum=0),
            min_on=n_samples(params.min_on_s, rate_hz),
            env=n_samples(params.env_s, rate_hz),
            hold=n_samples(params.hold_s, rate_hz),
            max_len=n_samples(params.max_duration_s, rate_hz),
            late=n_samples(params.late_s, rate_hz, minimum=0),
        )
        # Bounds that keep the int64 moving sums exact (see SCALE/CLIP) and the clip harmless.
        if counts.env > 2**20 or counts.ref > 2**21:
            raise ConfigError(f"env_s/ref_every_s too long at {rate_hz} Hz "
                              f"({counts.env}/{counts.ref} samples; limits 2^20/2^21)")
        if params.k_off**2 * counts.env >= CLIP:
            raise ConfigError(f"k_off² · env samples = {params.k_off**2 * counts.env} must stay "
                              f"below {CLIP}")
        return counts
