"""Passage detection: onset and decay triggers with on/off thresholds (ObsPy-trigger style).

A passage is the stretch from an onset to the decay of the response, the window over which the
static substitute integrates (method.md §1, §4 "Truncation": stop after decay).

What is implemented (per sample i of the stream, in this order)
---------------------------------------------------------------
1. Reference. While idle, at every multiple of ``ref_every_s`` once ``pre_s`` of data are held,
   each response channel's reference (mean μ and standard deviation σ of the last ``pre_s``)
   is refreshed. It is frozen during a passage and after one until a whole ``pre_s`` of data past
   the decay is available. Until the first reference exists the detector is not armed. Given the
   noise of the data before a gap (``noise_hint``, σ per response channel), the first reference
   after it is taken only when no channel's σ exceeds ``NOISE_RATIO`` times that noise: data that
   resume while a vehicle is on the structure are not a quiet reference, and a passage armed on one
   would never decay back to it (for at most ``max_duration_s``; then the reference is taken).
2. Characteristic functions. ``d = (y − μ)/σ`` per response channel (displacement ``w:``,
   strain ``e:``). Onset evidence: ``d² > k_on²`` on any channel. Decay evidence: the RMS envelope
   ``sqrt(mean(d²))`` over the last ``env_s`` below ``k_off`` on *every* channel. The mean of d² is
   taken over d² clipped at 2²⁰ and quantised to 2⁻²⁰ as integers, so the moving sums are exact
   integer arithmetic and the triggers do not depend on how the stream is cut into blocks.
3. Axle events (:class:`AxleEvent`) due at sample i: while idle they start a passage at i; while
   in a passage they move its earliest end later. An event that arrives after the samples at its
   time were processed (events and blocks travel separately) acts as if it had come in time when
   it is at most ``late_s`` late: it starts the passage at its own sample, with the reference that
   was in effect there, or moves the onset of the passage in progress back to it. An event older
   than that, before the data, or inside a passage already ended cannot start one; it is counted
   (``ignored_events``), never acted on at a later sample (a window starting after the vehicle
   entered would be integrated silently short).
4. Idle: a passage starts when a force channel exceeds ``force_threshold`` or the response onset
   evidence has held for ``min_on_s`` (onset = the first sample of that run).
   In a passage: it ends normally when the decay evidence, with no force above threshold and at or
   after the earliest end, has held for ``hold = n_periods / f1_hz`` (decay = first sample of the
   hold, end = its last sample), or as ``timed_out`` ``max_duration_s`` after the onset.

:class:`DecayDetector` is the streaming stage (vectorised over blocks), :func:`detect_passages`
its batch twin, :func:`detect_passages_reference` a plain-Python per-sample twin used to test it.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.core.errors import ConfigError, DataError
from pipeline.stream._grid import index_at_or_after, n_samples, sample_time_ns
from pipeline.stream.ring import RingBuffer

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


def split_channels(names: Sequence[str], params: DetectParams) -> tuple[list[str], list[str]]:
    """(response channels, force channels) among ``names``, in the given order."""
    response = [c for c in names if c.startswith(params.response_prefixes)]
    force = ([c for c in names if c.startswith(params.force_prefixes)]
             if params.force_threshold is not None else [])
    if not response:
        raise ConfigError(f"no response channel (prefixes {params.response_prefixes}) among "
                          f"{list(names)}")
    return response, force


def reference_stats(window: np.ndarray, sigma_floor: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (ddof 1) per row of a C-contiguous (channels, pre) window; σ floored > 0."""
    mu = window.mean(axis=1)
    sig = np.maximum(window.std(axis=1, ddof=1), sigma_floor)
    return mu, np.where(sig > 0, sig, np.finfo(np.float64).tiny)


def _runs(flags: np.ndarray, carry: int) -> np.ndarray:
    """Length of the run of True ending at each position, continuing a run of ``carry``."""
    idx = np.arange(flags.shape[0])
    last_false = np.where(flags, -1, idx)
    np.maximum.accumulate(last_false, out=last_false)
    runs = idx - last_false
    return np.where(last_false < 0, runs + carry, runs)


def _stack(frame: Mapping[str, np.ndarray], names: Sequence[str], n: int | None) -> np.ndarray:
    rows = []
    for name in names:
        if name not in frame:
            raise DataError(f"channel {name!r} missing from the frame (has {sorted(frame)})")
        row = np.asarray(frame[name], dtype=np.float64)
        if row.ndim != 1 or (n is not None and row.shape[0] != n):
            raise DataError(f"channel {name!r}: expected 1-D array of {n} samples, got shape "
                            f"{row.shape}")
        n = row.shape[0]
        rows.append(row)
    if not rows:
        return np.zeros((0, n or 0))
    out = rows[0][np.newaxis, :] if len(rows) == 1 else np.stack(rows)
    if not np.all(np.isfinite(out)):
        bad = [nm for nm, r in zip(names, rows) if not np.all(np.isfinite(r))]
        raise DataError(f"non-finite samples in channel(s) {bad}")
    return out


class DecayDetector:
    """Streaming passage detector (onset + decay) over one multi-channel sample grid.

    rate_hz: sample rate, Hz; t0_ns: time of the first sample fed; channels: names of the
    channels the frames carry (roles by prefix, see :class:`DetectParams`). ``update(frame)``
    takes a mapping name → 1-D array (or an object with ``.channels`` such a mapping and
    ``.start_ns``) of the next samples and returns ``self``; ``pop_completed()`` returns the
    passages that ended since the last call, each exactly once. ``add_axle`` schedules an axle
    event; one that arrives after the samples at its time is counted in ``late_events`` and
    handled as the module docstring says (step 3). noise_hint: σ per response channel of the
    data before a gap, or None (step 1). coalesce: process input only once this many samples
    are pending (0: at once); trades up to that much latency for throughput on small blocks,
    never changes the windows; ``flush()`` processes what is pending.
    """

    def __init__(
        self,
        rate_hz: float,
        t0_ns: int,
        channels: Sequence[str],
        params: DetectParams,
        coalesce: int = 0,
        noise_hint: np.ndarray | None = None,
    ) -> None:
        if not rate_hz > 0:
            raise ConfigError(f"rate_hz must be > 0, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.t0_ns = int(t0_ns)
        self.params = params
        self.response, self.force = split_channels(channels, params)
        self.n = SampleCounts.of(params, self.rate_hz)
        nr = len(self.response)
        self._ring = RingBuffer(nr, self.n.pre)
        self._qhist = np.full((nr, self.n.env - 1), QMAX, dtype=np.int64)
        self._thr = math.ceil(params.k_off**2 * self.n.env * SCALE)
        self._kon2 = params.k_on * params.k_on
        self._names = list(channels)
        self._rows_r = [self._names.index(c) for c in self.response]
        self._rows_f = [self._names.index(c) for c in self.force]
        self._mu: np.ndarray | None = None
        self._sig: np.ndarray | None = None
        self._i = 0  # absolute index of the next sample
        self._active = False
        self._run_on = 0
        self._run_q = 0
        self._onset = 0
        self._start = 0
        self._ee = 0  # earliest end index of the passage in progress
        self._prev_end = -1
        self._ref_ok_from = 0
        self._events: list[tuple[int, int, int]] = []  # (index, order, earliest-end index)
        self._n_events = 0
        self._done: list[PassageWindow] = []
        self._menv = QMAX
        self.fired = 0
        self.late_events = 0
        self.ignored_events = 0
        self.refused_references = 0
        self._noise = None if noise_hint is None else np.asarray(noise_hint, dtype=np.float64)
        # The references of the last late_s (start index, μ, σ): a late event starts its passage
        # with the one that was in effect at its sample.
        self._refs: deque[tuple[int, np.ndarray, np.ndarray]] = deque()
        if coalesce < 0:
            raise ConfigError(f"coalesce must be >= 0 samples, got {coalesce}")
        self.coalesce = coalesce
        self._pend: list[tuple[np.ndarray, np.ndarray]] = []
        self._pend_n = 0

    # -- inputs ------------------------------------------------------------------------------
    def add_axle(self, event: AxleEvent) -> DecayDetector:
        """Schedule an axle event (see module docstring, step 3)."""
        idx = index_at_or_after(self.t0_ns, self.rate_hz, event.time_ns)
        if self._i == 0:
            idx = max(idx, 0)  # before any data: due at the first sample (as in the batch twin)
        ee = idx if event.earliest_end_ns is None else max(
            idx, index_at_or_after(self.t0_ns, self.rate_hz, event.earliest_end_ns))
        if idx < self._i:
            self.late_events += 1
            self._late_event(idx, ee)
            return self
        bisect.insort(self._events, (idx, self._n_events, ee))
        self._n_events += 1
        return self

    def _late_event(self, idx: int, ee: int) -> None:
        """An event whose sample ``idx`` was processed already: act as if it had come in time
        when that is still possible (module docstring, step 3), else count it ignored."""
        # Only within late_s, after the data began and after the previous passage ended; while
        # idle every sample since idx was quiet of onset evidence, so starting there is what
        # an event in time would have done.
        retro = idx >= 0 and idx > self._prev_end and self._i - idx <= self.n.late
        if self._active:
            self._ee = max(self._ee, ee)
            ref = self._reference_at(idx) if retro and idx < self._onset else None
            if ref is not None:  # the reference freezes at the onset: the one in effect at idx
                self._mu, self._sig = ref
                self._onset = idx
                self._start = max(idx - self.n.lead, self._prev_end + 1, 0)
            return
        ref = self._reference_at(idx) if retro else None
        if ref is None:
            self.ignored_events += 1
            return
        self._mu, self._sig = ref
        self._activate(idx, ee)

    def _reference_at(self, idx: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The reference (μ, σ) in effect at sample ``idx``, if it is still known."""
        for start, mu, sig in reversed(self._refs):
            if start <= idx:
                return mu, sig
        return None

    def update(self, frame: Mapping[str, np.ndarray] | object) -> DecayDetector:
        """Process the next samples of every channel (contiguous with the previous ones)."""
        channels = getattr(frame, "channels", frame)
        start_ns = getattr(frame, "start_ns", None)
        if start_ns is not None:
            self._check_start(start_ns)
        y = _stack(channels, self.response, None)
        f = _stack(channels, self.force, y.shape[1])
        return self._process(y, f)

    def update_stacked(self, arr: np.ndarray, start_ns: int | None = None) -> DecayDetector:
        """Like :meth:`update` for an array of shape (len(channels), n) whose rows follow the
        ``channels`` order given at construction (saves building a mapping per block)."""
        arr = np.asarray(arr, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[0] != len(self._names):
            raise DataError(f"expected shape ({len(self._names)}, n) for channels "
                            f"{self._names}, got {arr.shape}")
        if start_ns is not None:
            self._check_start(start_ns)
        y = arr[self._rows_r]
        f = arr[self._rows_f] if self._rows_f else arr[:0]
        if not np.all(np.isfinite(y)) or not np.all(np.isfinite(f)):
            bad = [c for c, r in zip(self._names, arr) if not np.all(np.isfinite(r))]
            raise DataError(f"non-finite samples in channel(s) {bad}")
        return self._process(y, f)

    def _check_start(self, start_ns: int) -> None:
        expect = sample_time_ns(self.t0_ns, self.rate_hz, self._i + self._pend_n)
        if abs(int(start_ns) - expect) * self.rate_hz > 0.5e9:
            raise DataError(f"frame starts at {start_ns} ns, detector expects {expect} ns "
                            "(gap: start a new detector)")

    def flush(self) -> DecayDetector:
        """Process samples held back by ``coalesce``."""
        if self._pend:
            ys = np.concatenate([p[0] for p in self._pend], axis=1)
            fs = np.concatenate([p[1] for p in self._pend], axis=1)
            self._pend, self._pend_n = [], 0
            self._run(ys, fs)
        return self

    def _process(self, y: np.ndarray, f: np.ndarray) -> DecayDetector:
        if self.coalesce:
            # Small blocks are gathered to amortise per-call overhead: same windows (the
            # detector is chunk-invariant), up to ``coalesce`` samples later.
            self._pend.append((y, f))
            self._pend_n += y.shape[1]
            if self._pend_n >= self.coalesce:
                self.flush()
            return self
        return self._run(y, f)

    def _run(self, y: np.ndarray, f: np.ndarray) -> DecayDetector:
        n = y.shape[1]
        pos = 0
        while pos < n:
            pos = self._segment(y, f, pos)
        return self

    # -- outputs -----------------------------------------------------------------------------
    def pop_completed(self) -> list[PassageWindow]:
        """Passages completed since the last call, in time order."""
        done, self._done = self._done, []
        return done

    @property
    def active(self) -> ActivePassage | None:
        """The passage in progress, or None."""
        if not self._active:
            return None
        return ActivePassage(self._time(self._start), self._time(self._onset))

    @property
    def noise(self) -> np.ndarray | None:
        """σ per response channel of the reference in effect (None before the first)."""
        return self._sig

    @property
    def armed(self) -> bool:
        """True once a reference exists."""
        return self._mu is not None

    @property
    def samples(self) -> int:
        """Samples processed."""
        return self._i

    @property
    def envelope(self) -> float:
        """Latest RMS envelope in units of the reference σ (max over response channels)."""
        return math.sqrt(self._menv / (self.n.env * SCALE))

    # -- internals ---------------------------------------------------------------------------
    def _time(self, i: int) -> int:
        return sample_time_ns(self.t0_ns, self.rate_hz, i)

    def _segment(self, y: np.ndarray, f: np.ndarray, pos: int) -> int:
        """Process samples from ``pos`` up to the next reference boundary or event; return end."""
        n_ = self.n
        base = self._i - pos  # absolute index of y[:, 0]
        a = self._i
        if a % n_.ref == 0 and not self._active and a >= n_.pre and a >= self._ref_ok_from:
            self._refresh_reference(a)
        end = min(y.shape[1], (a // n_.ref + 1) * n_.ref - base)
        if self._events and self._events[0][0] > a:
            end = min(end, self._events[0][0] - base)
        ys = y[:, pos:end]
        length = end - pos

        # Characteristic functions of this segment (one reference throughout).
        if self._mu is not None:
            d = (ys - self._mu[:, None]) / self._sig[:, None]
            sq = d * d
            exceed = (sq > self._kon2).any(axis=0)
            q = np.rint(np.minimum(sq, CLIP, out=sq) * SCALE).astype(np.int64)
        else:
            exceed = np.zeros(length, dtype=bool)
            q = np.full(ys.shape, QMAX, dtype=np.int64)
        qq = np.concatenate((self._qhist, q), axis=1)
        c0 = np.zeros((qq.shape[0], qq.shape[1] + 1), dtype=np.int64)
        np.cumsum(qq, axis=1, out=c0[:, 1:])
        msum = (c0[:, n_.env:] - c0[:, : length]).max(axis=0)
        if n_.env > 1:
            self._qhist = qq[:, qq.shape[1] - (n_.env - 1):]
        self._menv = int(msum[-1])
        if f.shape[0]:
            forced = (f[:, pos:end] > self.params.force_threshold).any(axis=0)
        else:
            forced = np.zeros(length, dtype=bool)

        # Axle events due now.
        s = 0
        while self._events and self._events[0][0] <= a:
            _, _, ee = self._events.pop(0)
            if self._active:
                self._ee = max(self._ee, ee)
            elif self._mu is not None:
                self._activate(a, ee)
                s = 1  # the activation sample is not tested for decay
            else:
                self.ignored_events += 1

        # State machine, hopping from transition to transition.
        while s < length:
            if not self._active:
                if self._mu is None:
                    break
                r = _runs(exceed[s:], self._run_on)
                trig = forced[s:] | (r >= n_.min_on)
                j = int(np.argmax(trig))
                if not trig[j]:
                    self._run_on = int(r[-1])
                    break
                i = base + pos + s + j
                self._activate(i - max(int(r[j]), 1) + 1, i)
                s += j + 1
            else:
                idx0 = base + pos + s
                quiet = (msum[s:] < self._thr) & ~forced[s:]
                if self._ee > idx0:
                    quiet[: min(self._ee - idx0, length - s)] = False
                r = _runs(quiet, self._run_q)
                hit = r >= n_.hold
                j = int(np.argmax(hit)) if hit.any() else length
                j_t = self._onset + n_.max_len - idx0
                if j < length - s and j <= j_t:
                    i = idx0 + j
                    self._finish(i - n_.hold + 1, i, timed_out=False)
                    s += j + 1
                elif j_t < length - s:
                    i = idx0 + j_t
                    self._finish(i, i, timed_out=True)
                    s += j_t + 1
                else:
                    self._run_q = int(r[-1])
                    break
        self._ring.push(ys)
        self._i = base + end
        return end

    def _refresh_reference(self, a: int) -> None:
        mu, sig = reference_stats(self._ring.last(self.n.pre), self.params.sigma_floor)
        if (self._mu is None and self._noise is not None and a < self.n.max_len
                and np.any(sig > NOISE_RATIO * self._noise)):
            self.refused_references += 1  # not quiet: the structure is still moving (step 1)
            return
        self._mu, self._sig = mu, sig
        self._refs.append((a, mu, sig))
        while len(self._refs) > 1 and self._refs[1][0] <= a - self.n.late:
            self._refs.popleft()  # the one before is no longer in effect within late_s

    def _activate(self, onset: int, ee: int) -> None:
        self._active = True
        self._onset = onset
        self._start = max(onset - self.n.lead, self._prev_end + 1, 0)
        self._ee = ee
        self._run_q = 0
        self._run_on = 0

    def _finish(self, decay: int, end: int, timed_out: bool) -> None:
        self._done.append(PassageWindow(
            start_ns=self._time(self._start), onset_ns=self._time(self._onset),
            end_ns=self._time(end), decay_ns=self._time(decay), timed_out=timed_out))
        self.fired += 1
        self._active = False
        self._run_on = 0
        self._prev_end = end
        self._ref_ok_from = decay + self.n.pre


def detect_passages(
    t0_ns: int,
    rate_hz: float,
    channels: Mapping[str, np.ndarray],
    params: DetectParams,
    *,
    axles: Sequence[AxleEvent] = (),
) -> list[PassageWindow]:
    """Batch twin of :class:`DecayDetector`: the completed passages of a whole record.

    t0_ns: time of the first sample; rate_hz: Hz; channels: name → 1-D array (same length).
    A passage still in progress at the end of the record is not returned.
    """
    det = DecayDetector(rate_hz, t0_ns, list(channels), params)
    for ev in axles:
        det.add_axle(ev)
    return det.update(channels).pop_completed()


def detect_passages_reference(
    t0_ns: int,
    rate_hz: float,
    channels: Mapping[str, np.ndarray],
    params: DetectParams,
    *,
    axles: Sequence[AxleEvent] = (),
) -> list[PassageWindow]:
    """Plain-Python, sample-by-sample twin of :func:`detect_passages` (slow; for tests).

    Follows the module docstring literally, with exact Python integers for the envelope sums.
    """
    response, force = split_channels(list(channels), params)
    n_ = SampleCounts.of(params, rate_hz)
    y = np.stack([np.asarray(channels[c], dtype=np.float64) for c in response])
    rows = y.tolist()
    frows = [np.asarray(channels[c], dtype=np.float64).tolist() for c in force]
    total = y.shape[1]
    time = [sample_time_ns(t0_ns, rate_hz, i) for i in range(total)]
    thr = math.ceil(params.k_off**2 * n_.env * SCALE)
    k_on2 = params.k_on * params.k_on
    events = sorted(
        (index_at_or_after(t0_ns, rate_hz, ev.time_ns), k,
         None if ev.earliest_end_ns is None else index_at_or_after(t0_ns, rate_hz,
                                                                   ev.earliest_end_ns))
        for k, ev in enumerate(axles))
    events = [(max(i, 0), k, max(i, 0) if e is None else max(i, 0, e)) for i, k, e in events]
    qwin = [deque([QMAX] * (n_.env - 1)) for _ in response]
    qsum = [QMAX * (n_.env - 1) for _ in response]
    mu = sig = None
    active = False
    run_on = run_q = onset = start = ee = 0
    prev_end, ref_ok_from = -1, 0
    out: list[PassageWindow] = []
    for i in range(total):
        if i % n_.ref == 0 and not active and i >= n_.pre and i >= ref_ok_from:
            m, s_ = reference_stats(y[:, i - n_.pre:i].copy(), params.sigma_floor)
            mu, sig = m.tolist(), s_.tolist()
        exceed = False
        menv = 0
        for c, row in enumerate(rows):
            if mu is not None:
                d = (row[i] - mu[c]) / sig[c]
                sq = d * d
                exceed = exceed or sq > k_on2
                q = round(min(sq, CLIP) * SCALE)
            else:
                q = QMAX
            qwin[c].append(q)
            qsum[c] += q
            if len(qwin[c]) > n_.env:
                qsum[c] -= qwin[c].popleft()
            menv = max(menv, qsum[c])
        forced = any(fr[i] > params.force_threshold for fr in frows)
        skip = False
        while events and events[0][0] <= i:
            _, _, e_end = events.pop(0)
            if active:
                ee = max(ee, e_end)
            elif mu is not None:
                active, onset, ee, run_q, run_on, skip = True, i, e_end, 0, 0, True
                start = max(onset - n_.lead, prev_end + 1, 0)
        if skip:
            continue
        if not active:
            if mu is None:
                continue
            run_on = run_on + 1 if exceed else 0
            if forced or run_on >= n_.min_on:
                active, ee, run_q = True, i, 0
                onset = i - max(run_on, 1) + 1
                start = max(onset - n_.lead, prev_end + 1, 0)
                run_on = 0
            continue
        quiet = menv < thr and not forced and i >= ee
        run_q = run_q + 1 if quiet else 0
        if run_q >= n_.hold:
            decay, timed_out = i - n_.hold + 1, False
        elif i - onset >= n_.max_len:
            decay, timed_out = i, True
        else:
            continue
        out.append(PassageWindow(time[start], time[onset], time[i], time[decay], timed_out))
        active, run_on, prev_end, ref_ok_from = False, 0, i, decay + n_.pre
    return out
