"""Passage assembly: aligned frames in, completed passages (quiet pre-window + passage + hold) out.

What is implemented
-------------------
:class:`PassageAssembler` keeps the last few seconds of every channel (bounded: ``pre_s`` +
``lead_s`` + ``min_on_s`` + ``late_s`` while idle: an axle event up to ``late_s`` late still starts
its passage at its own sample), runs the :class:`~pipeline.stream.detect.detector.DecayDetector`,
buffers a passage from its window start, keeps a live running ∫y dt per channel for a status
display, and when the detector fires returns a :class:`CompletedPassage` holding the very samples
an offline run on the same record would cut: ``pre_s`` of quiet data before the window start
(less at the start of a segment), the window, and the hold. Identification is then called on
those arrays by the caller; nothing here does identification.

A gap reported by the aligner ends the current segment: a passage in progress is reported in
``aborted`` (never integrated across the gap), and detection restarts after the gap with a fresh
reference, taken only once the data are as quiet as before the gap (the noise σ is handed on: data
that resume with a vehicle on the structure are no reference to decay back to).
:func:`assemble_passages` is the batch twin on a whole record.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.core.errors import DataError
from pipeline.stream._grid import index_at_or_after, sample_time_ns
from pipeline.stream.align import AlignedFrame, Gap
from pipeline.stream.detect.detector import DecayDetector, detect_passages
from pipeline.stream.detect.types import AxleEvent, DetectParams, PassageWindow, SampleCounts
from pipeline.stream.integrator import IntegralResult, RunningIntegrator, integrate


@dataclass(frozen=True)
class CompletedPassage:
    """One passage ready for identification.

    window: the detected window (int ns). t0_ns: time of sample 0 of every array in ``channels``;
    rate_hz: Hz. channels: name → samples from the pre-window start to ``window.end_ns``
    inclusive. n_pre: samples before ``window.start_ns`` (the quiet data for the baseline fit).
    integrals: name → trapezoidal ∫y dt over [window.start_ns, window.end_ns] (the running
    integral, equal bit for bit to :func:`~pipeline.stream.integrator.integrate` on the same
    samples). gaps: gaps reported since the previous completed passage (informational: no gap lies
    inside the arrays).
    """

    window: PassageWindow
    t0_ns: int
    rate_hz: float
    channels: dict[str, np.ndarray]
    n_pre: int
    integrals: dict[str, IntegralResult]
    gaps: tuple[Gap, ...] = ()


@dataclass(frozen=True)
class AbortedPassage:
    """A passage that could not complete: its start/onset (int ns) and why."""

    start_ns: int
    onset_ns: int
    reason: str
    gap: Gap | None = None


class _FrameBuffer:
    """Consecutive (channels, n) arrays indexed by segment sample index; drops whole frames."""

    def __init__(self) -> None:
        self._frames: deque[tuple[int, np.ndarray]] = deque()
        self.start = 0
        self.end = 0

    def append(self, arr: np.ndarray) -> None:
        if arr.shape[1]:
            self._frames.append((self.end, arr))
            self.end += arr.shape[1]

    def trim(self, keep_from: int) -> None:
        while self._frames and self._frames[0][0] + self._frames[0][1].shape[1] <= keep_from:
            self._frames.popleft()
        self.start = self._frames[0][0] if self._frames else self.end

    def slice(self, a: int, b: int) -> np.ndarray:
        """Samples [a, b) of every channel, shape (channels, b - a)."""
        if a < self.start or b > self.end:
            raise DataError(f"samples [{a}, {b}) not buffered (hold [{self.start}, {self.end}))")
        parts = []
        for s, arr in self._frames:
            e = s + arr.shape[1]
            if e <= a or s >= b:
                continue
            parts.append(arr[:, max(a - s, 0):min(b, e) - s])
        if not parts:
            return np.zeros((len(self._frames[0][1]) if self._frames else 0, 0))
        return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)

    @property
    def samples(self) -> int:
        return self.end - self.start


class PassageAssembler:
    """Streaming passage assembler over aligned multi-channel frames.

    params: detection parameters; event_timing: the counts of an assembler this one replaces
    (see :attr:`event_timing`). ``update(item)`` takes an :class:`AlignedFrame` or a
    :class:`Gap` (as released by :class:`~pipeline.stream.align.ChannelAligner`) and returns
    ``self``; ``pop_completed()`` returns the passages completed since the last call.
    ``add_axle`` passes an axle event on to the detector. ``live_integrals()`` is the running
    ∫y dt per channel of the passage in progress.
    """

    def __init__(self, params: DetectParams, *, event_timing: dict[str, int] | None = None,
                 detect: Sequence[str] | None = None) -> None:
        self.params = params
        self._names: list[str] | None = None
        self._names_of: tuple[str, ...] | None = None  # the names tuple checked last
        # The channels the detector watches (default all): the responses, not a measured axle
        # load or a vehicle's position, which move whether or not the bridge does.
        self._detect = None if detect is None else list(detect)
        self._det_rows: list[int] | None = None
        self.rate_hz: float | None = None
        self._det: DecayDetector | None = None
        self._seg_t0 = 0
        self._expect_ns: int | None = None
        self._buf = _FrameBuffer()
        self._live: RunningIntegrator | None = None
        self._live_onset: int | None = None
        self._live_next = 0
        self._axles: list[AxleEvent] = []
        self._gaps: list[Gap] = []
        self._done: list[CompletedPassage] = []
        self.aborted: list[AbortedPassage] = []
        self.max_buffered = 0
        self._noise = None  # σ per response channel before the last gap (DecayDetector hint)
        # axle events of the segments already ended (and of the assemblers this one replaces)
        self._events_before = {"late": 0, "ignored": 0, **(event_timing or {})}

    # -- inputs ------------------------------------------------------------------------------
    def add_axle(self, event: AxleEvent) -> PassageAssembler:
        """Schedule an axle event (deliver it before the frames after its time)."""
        self._axles.append(event)
        if self._det is not None:
            self._det.add_axle(event)
        return self

    def update(self, item: AlignedFrame | Gap) -> PassageAssembler:
        """Feed the next aligned frame, or a gap."""
        if isinstance(item, Gap):
            self._break(item, f"gap ({item.kind}) in channel {item.channel!r}")
            return self
        frame = item
        if frame.n == 0:
            return self
        names = getattr(frame.channels, "names", None)  # Rows: a tuple, the same each frame
        if self._names is None:
            self._names = list(frame.channels)
            self.rate_hz = frame.rate_hz
            if self._detect is not None and self._detect != self._names:
                missing = [c for c in self._detect if c not in self._names]
                if missing:
                    raise DataError(f"channels to detect on {missing} are not in the frames")
                self._det_rows = [self._names.index(c) for c in self._detect]
        if names is None or names is not self._names_of:
            if list(frame.channels) != self._names:
                raise DataError(f"frame channels {list(frame.channels)} differ from "
                                f"{self._names}")
            self._names_of = names
        if self._det is not None and abs(frame.start_ns - self._expect_ns) * self.rate_hz > 0.5e9:
            gap = Gap("*", "time", -1, self._expect_ns, frame.start_ns, -1, -1,
                      round((frame.start_ns - self._expect_ns) * self.rate_hz / 1e9))
            self._break(gap, "frames not contiguous")
        if self._det is None:
            self._start_segment(frame.start_ns)
        arr = frame.stacked
        if arr is None:
            arr = np.stack([np.asarray(frame.channels[c], dtype=np.float64)
                            for c in self._names])
        self._buf.append(arr)
        self._det.update_stacked(arr if self._det_rows is None else arr[self._det_rows])
        self._expect_ns = sample_time_ns(self._seg_t0, self.rate_hz, self._buf.end)
        for window in self._det.pop_completed():
            self._complete(window)
        active = self._det.active
        if active is not None:
            if self._live is None or self._live_onset != active.onset_ns:
                self._open_live(active.start_ns, active.onset_ns)
            self._feed_live(self._buf.end)
        self._trim(active)
        self._axles = [ev for ev in self._axles
                       if (ev.earliest_end_ns or ev.time_ns) >= self._expect_ns]
        return self

    # -- outputs -----------------------------------------------------------------------------
    def pop_completed(self) -> list[CompletedPassage]:
        """Passages completed since the last call, in time order."""
        done, self._done = self._done, []
        return done

    def pop_aborted(self) -> list[AbortedPassage]:
        """Passages aborted since the last call (each reported once; the list does not grow
        over days of operation)."""
        aborted, self.aborted = self.aborted, []
        return aborted

    def live_integrals(self) -> dict[str, float]:
        """Running ∫y dt per channel of the passage in progress ((unit)·s); empty when idle."""
        if self._live is None or self._names is None:
            return {}
        return dict(zip(self._names, self._live.value.tolist()))

    @property
    def active(self) -> bool:
        return self._det is not None and self._det.active is not None

    @property
    def buffered_samples(self) -> int:
        """Samples per channel currently held."""
        return self._buf.samples

    # -- internals ---------------------------------------------------------------------------
    def _idx(self, t_ns: int) -> int:
        return index_at_or_after(self._seg_t0, self.rate_hz, t_ns)

    def _start_segment(self, t0_ns: int) -> None:
        self._seg_t0 = int(t0_ns)
        watched = self._names if self._det_rows is None else self._detect
        self._det = DecayDetector(self.rate_hz, t0_ns, watched, self.params,
                                  noise_hint=self._noise)
        self._counts = SampleCounts.of(self.params, self.rate_hz)
        for ev in self._axles:
            if ev.time_ns >= t0_ns:
                self._det.add_axle(ev)
        self._buf = _FrameBuffer()
        self._live = None
        self._live_onset = None

    def _break(self, gap: Gap, reason: str) -> None:
        self._gaps.append(gap)
        if self._det is not None:
            self._events_before = self.event_timing
            if self._det.noise is not None:
                # The noise before the gap: the next segment's first reference must be as quiet.
                self._noise = self._det.noise
            a = self._det.active
            if a is not None:
                self.aborted.append(AbortedPassage(a.start_ns, a.onset_ns, reason, gap))
        self._det = None
        self._live = None
        self._live_onset = None
        self._buf = _FrameBuffer()

    @property
    def event_timing(self) -> dict[str, int]:
        """Axle events over all segments that arrived after the samples at their time
        (``late``; within ``late_s`` they still act at their own sample) and that could not
        act (``ignored``: unarmed, too late, or inside a passage already ended)."""
        late, ignored = self._events_before["late"], self._events_before["ignored"]
        if self._det is not None:
            late, ignored = late + self._det.late_events, ignored + self._det.ignored_events
        return {"late": late, "ignored": ignored}

    def _open_live(self, start_ns: int, onset_ns: int) -> None:
        self._live = RunningIntegrator(self.rate_hz, start_ns, len(self._names))
        self._live_onset = onset_ns
        self._live_next = self._idx(start_ns)

    def _feed_live(self, stop: int) -> None:
        if stop > self._live_next:
            self._live.update(self._buf.slice(self._live_next, stop))
            self._live_next = stop

    def _complete(self, window: PassageWindow) -> None:
        start, end = self._idx(window.start_ns), self._idx(window.end_ns)
        if self._live is None or self._live_onset != window.onset_ns:
            self._open_live(window.start_ns, window.onset_ns)
        self._feed_live(end + 1)
        p0 = max(start - self._counts.pre, 0)
        data = self._buf.slice(p0, end + 1)
        self._done.append(CompletedPassage(
            window=window,
            t0_ns=sample_time_ns(self._seg_t0, self.rate_hz, p0),
            rate_hz=self.rate_hz,
            channels={c: data[k].copy() for k, c in enumerate(self._names)},
            n_pre=start - p0,
            integrals=dict(zip(self._names, self._live.results())),
            gaps=tuple(self._gaps),
        ))
        self._gaps = []
        self._live = None
        self._live_onset = None

    def _trim(self, active) -> None:
        c = self._counts
        # Idle, the buffer holds what a passage starting now needs (pre-window, lead, onset run),
        # plus late_s for an axle event that arrives late and starts it at its own sample.
        keep_from = self._buf.end - (c.pre + c.lead + c.min_on + 1 + c.late)
        if active is not None:
            keep_from = min(keep_from, self._idx(active.start_ns) - c.pre)
        self._buf.trim(keep_from)
        self.max_buffered = max(self.max_buffered, self._buf.samples)


def assemble_passages(
    t0_ns: int,
    rate_hz: float,
    channels: Mapping[str, np.ndarray],
    params: DetectParams,
    *,
    axles: Sequence[AxleEvent] = (),
) -> list[CompletedPassage]:
    """Batch twin of :class:`PassageAssembler` on one gap-free record (name → 1-D arrays)."""
    names = list(channels)
    pre = SampleCounts.of(params, rate_hz).pre
    out = []
    for w in detect_passages(t0_ns, rate_hz, channels, params, axles=axles):
        start = index_at_or_after(t0_ns, rate_hz, w.start_ns)
        end = index_at_or_after(t0_ns, rate_hz, w.end_ns)
        p0 = max(start - pre, 0)
        cut = {c: np.asarray(channels[c], dtype=np.float64)[p0:end + 1].copy() for c in names}
        t0 = sample_time_ns(t0_ns, rate_hz, p0)
        out.append(CompletedPassage(
            window=w, t0_ns=t0, rate_hz=rate_hz, channels=cut, n_pre=start - p0,
            integrals={c: integrate(t0, rate_hz, cut[c], (w.start_ns, w.end_ns)) for c in names},
        ))
    return out
