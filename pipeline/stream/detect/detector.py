"""Passage detection: onset and decay triggers with on/off thresholds (ObsPy-trigger style).

A passage is the stretch from an onset to the decay of the response, the window over which the
static substitute integrates (docs/method.md §1.3, §6.2: stop after decay).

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
its batch twin; ``tests/support/oracles.py`` has a plain-Python per-sample twin that tests it.

Implementation (the same decisions, sample for sample, as that twin): an idle block whose
samples all lie inside per-channel calm bounds (no onset evidence possible, :mod:`.characteristic`),
with no force or event due, is only stored; the reference is computed exactly only when needed
(a passage, a late event, ``noise``), standing until then as certified bounds from chunk
summaries (:mod:`.reference`); quantised envelope samples are computed when a passage needs them;
in a passage, blocks in which it cannot end are kept aside and evaluated in one batch with the
block that may end it (:class:`BlockTriage`, :class:`PendingBlocks`).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping, Sequence

import numpy as np

from pipeline.core.errors import ConfigError, DataError
from pipeline.stream._grid import index_at_or_after, sample_time_ns
from pipeline.stream.detect.characteristic import (
    QuantisedHistory,
    first_run_reaching,
    quantise,
    squared_deviation,
)
from pipeline.stream.detect.characteristic import runs as _runs
from pipeline.stream.detect.reference import Reference, reference_stats
from pipeline.stream.detect.reference_store import ReferenceStore
from pipeline.stream.detect.stacking import nonfinite, row_selector, split_channels, stack_rows
from pipeline.stream.detect.types import (
    NOISE_RATIO,
    QMAX,
    SCALE,
    ActivePassage,
    AxleEvent,
    DetectParams,
    PassageWindow,
    SampleCounts,
)

__all__ = ["DecayDetector", "detect_passages", "reference_stats", "split_channels"]

_BIG = np.finfo(np.float64).max


# ---- how each block is taken: stored only, kept aside, or evaluated sample by sample -------

def _sum(rows: np.ndarray) -> float:
    """Σ of all samples; an overflow is no error here (it only sends the block to the
    elementwise test)."""
    with np.errstate(over="ignore", invalid="ignore"):
        return float(np.add.reduce(rows, axis=None))


class BlockTriage:
    """Mixin of :class:`pipeline.stream.detect.detector.DecayDetector`: the per-block checks and
    decisions (they read the detector's state and change none)."""

    def _check_start(self, start_ns: int) -> None:
        expect = sample_time_ns(self.t0_ns, self.rate_hz, self._i + self._pending.n)
        if abs(int(start_ns) - expect) * self.rate_hz > 0.5e9:
            raise DataError(f"frame starts at {start_ns} ns, detector expects {expect} ns "
                            "(gap: start a new detector)")

    def _quiet_through(self, n: int) -> bool:
        """True when the next ``n`` samples, if calm, can only be stored: idle, no reference
        boundary at or inside them (step 1), no axle event due before their end."""
        a = self._i
        nref = self.n.ref
        return (not self._active and a % nref != 0 and (a + n - 1) // nref == a // nref
                and not (self._events and self._events[0][0] < a + n))

    def _cannot_end_in(self, n: int) -> bool:
        """True when the passage in progress cannot end in the next ``n`` samples after those
        kept aside (step 4): its quiet hold, continuing the run of quiet samples evaluated so
        far (none before the earliest end), cannot be complete before them, nor the time-out
        due; and they fit in the ring's length (the batch stays bounded)."""
        n_ = self.n
        stop = self._i + self._pending.n + n
        decay_from = max(self._i + n_.hold - self._run_q - 1, self._ee + n_.hold - 1)
        return (stop <= min(decay_from, self._onset + n_.max_len)
                and self._pending.n + n <= self._ring.capacity)

    def _block_state(self, y: np.ndarray, f: np.ndarray) -> tuple | None:
        """(ymax, ymin, fmax, calm) of a block as :meth:`_run` takes it, None when a sample is
        not finite. In a passage every sample is decided exactly, so only finiteness is
        checked (one sum over the block: a finite sum has no NaN or infinity in it; a sum
        that overflows takes the elementwise test) and the extremes are left for :meth:`_run` to
        compute if the passage ends and a reference is taken inside the block."""
        if not self._active:
            return self._calm_block(y, f)
        for rows in (y, f):
            if rows.shape[0] and not math.isfinite(_sum(rows)) and not np.isfinite(rows).all():
                return None
        return None, None, None, False

    def _calm_block(self, y: np.ndarray, f: np.ndarray) -> tuple | None:
        """Per-channel extremes of the block and whether they are calm under the reference in
        effect (no sample can give onset evidence or exceed the force threshold); None when a
        sample is not finite."""
        if y.shape[1] == 0:
            return None, None, None, True
        ymax, ymin = np.maximum.reduce(y, axis=1), np.minimum.reduce(y, axis=1)
        fmax = np.maximum.reduce(f, axis=1) if f.shape[0] else None
        calm = self._calm(ymax, ymin, fmax)
        # NaN fails every comparison and ±inf every finite bound: a calm block is finite.
        ext = (ymax, ymin) if fmax is None else (ymax, ymin, fmax)
        if not calm and not all(np.isfinite(e).all() for e in ext):
            return None
        return (ymax, ymin, fmax, calm)

    def _calm(self, ymax: np.ndarray, ymin: np.ndarray, fmax: np.ndarray | None) -> bool:
        # Comparing the bytes of the boolean arrays with all-True ones is the cheapest "all"
        # on 16 values (a reduction costs more than the comparison); NaN compares False.
        yes = self._all_true
        ref = self._ref
        lo, hi = (self._lo, self._hi) if ref is None else (ref.lo, ref.hi)
        return (np.less_equal(ymax, hi).tobytes() == yes
                and np.greater_equal(ymin, lo).tobytes() == yes
                and (fmax is None or bool(np.all(fmax <= self._f_hi))))


class PendingBlocks:
    """Response and force rows of consecutive blocks, in arrival order; ``n`` samples held."""

    def __init__(self) -> None:
        self._y: list[np.ndarray] = []
        self._f: list[np.ndarray] = []
        self.n = 0

    def __bool__(self) -> bool:
        return self.n > 0

    def add(self, y: np.ndarray, f: np.ndarray) -> None:
        """Keep copies of ``y`` (response rows) and ``f`` (force rows) of one block: the
        caller may reuse its buffers."""
        self._y.append(y.copy())
        self._f.append(f.copy())
        self.n += y.shape[1]

    def take(self, y: np.ndarray | None = None,
             f: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The blocks held, followed by ``y``/``f`` when given, as one (rows, samples) array
        each; nothing is held afterwards."""
        ys, fs = self._y, self._f
        if y is not None:
            ys, fs = [*ys, y], [*fs, f]
        self._y, self._f, self.n = [], [], 0
        if len(ys) == 1:
            return ys[0], fs[0]
        return np.concatenate(ys, axis=1), np.concatenate(fs, axis=1)


class DecayDetector(BlockTriage):
    """Streaming passage detector (onset + decay) over one multi-channel sample grid
    (docs/method.md §6.2; the steps of the module docstring).

    ``update(frame)`` takes the next samples and returns ``self``; :meth:`pop_completed`
    returns the passages that ended since the last call, each exactly once. :meth:`add_axle`
    schedules an axle event; one that arrives after the samples at its time is counted in
    ``late_events`` and handled as the module docstring says (step 3), or counted in
    ``ignored_events``. ``fired`` counts the passages completed, ``refused_references`` the
    references refused after a gap.

    Parameters
    ----------
    rate_hz : float
        Sample rate, Hz.
    t0_ns : int
        Time of the first sample fed, integer ns.
    channels : sequence of str
        Names of the channels the frames carry (roles by prefix, see :class:`DetectParams`).
    params : DetectParams
        Thresholds (in units of the reference σ) and durations (s).
    noise_hint : numpy.ndarray, optional
        σ per response channel of the data before a gap, in the channels' units (step 1).

    Raises
    ------
    ConfigError
        ``rate_hz`` not > 0, no response channel among ``channels``, or durations the rate
        cannot take (:class:`SampleCounts`).
    """

    def __init__(
        self,
        rate_hz: float,
        t0_ns: int,
        channels: Sequence[str],
        params: DetectParams,
        noise_hint: np.ndarray | None = None,
    ) -> None:
        if not rate_hz > 0:
            raise ConfigError(f"rate_hz must be > 0, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.t0_ns = int(t0_ns)
        self.params = params
        self.response, self.force = split_channels(channels, params)
        self.n = n_ = SampleCounts.of(params, self.rate_hz)
        nr = len(self.response)
        self._store = ReferenceStore(nr, n_, params)
        self._ring = self._store.ring
        self._exact = self._store.exact
        self._qhist = QuantisedHistory(nr, n_.env)
        self._thr = math.ceil(params.k_off**2 * n_.env * SCALE)
        self._kon2 = params.k_on * params.k_on
        self._names = list(channels)
        self._rows_r = row_selector([self._names.index(c) for c in self.response])
        self._rows_f = row_selector([self._names.index(c) for c in self.force])
        self._ref: Reference | None = None
        # Calm bounds before the first reference: every finite sample is calm (nothing can
        # start), so the same test checks finiteness.
        self._lo = np.full(nr, -_BIG)
        self._hi = np.full(nr, _BIG)
        self._f_hi = _BIG if params.force_threshold is None else float(params.force_threshold)
        self._all_true = np.ones(nr, dtype=bool).tobytes()
        self._i = 0  # absolute index of the next sample to evaluate
        self._pending = PendingBlocks()  # samples from _i on, kept aside in a passage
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
        self.fired = 0
        self.late_events = 0
        self.ignored_events = 0
        self.refused_references = 0
        self._noise = None if noise_hint is None else np.asarray(noise_hint, dtype=np.float64)

    # -- inputs ------------------------------------------------------------------------------
    def add_axle(self, event: AxleEvent) -> DecayDetector:
        """Schedule an axle event (module docstring, step 3).

        Parameters
        ----------
        event : AxleEvent
            Its time and optional earliest end, integer ns.

        Returns
        -------
        DecayDetector
            ``self``.
        """
        self._flush()  # blocks kept aside are evaluated first: the event's lateness is as
        # it would have been without them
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
            ref = self._store.at(idx) if retro and idx < self._onset else None
            if ref is not None:  # the reference freezes at the onset: the one in effect at idx
                self._set_reference(ref)
                self._onset = idx
                self._start = max(idx - self.n.lead, self._prev_end + 1, 0)
            return
        ref = self._store.at(idx) if retro else None
        if ref is None:
            self.ignored_events += 1
            return
        self._set_reference(ref)
        self._activate(idx, ee)

    def update(self, frame: Mapping[str, np.ndarray] | object) -> DecayDetector:
        """Process the next samples of every channel (contiguous with the previous ones).

        Parameters
        ----------
        frame : mapping of str to numpy.ndarray, or object
            Channel name → 1-D array of the next samples (all of one length), or an object
            with ``.channels`` (such a mapping) and ``.start_ns`` (integer ns, checked
            against where the previous samples ended).

        Returns
        -------
        DecayDetector
            ``self``.

        Raises
        ------
        DataError
            A channel missing or not 1-D of the frame's length, a non-finite sample, or a
            start not where the previous samples ended (a gap: start a new detector).
        """
        channels = getattr(frame, "channels", frame)
        start_ns = getattr(frame, "start_ns", None)
        if start_ns is not None:
            self._check_start(start_ns)
        y = stack_rows(channels, self.response, None)
        f = stack_rows(channels, self.force, y.shape[1])
        return self._feed(y, f, lambda: nonfinite(self.response, y) or nonfinite(self.force, f))

    def update_stacked(self, arr: np.ndarray, start_ns: int | None = None) -> DecayDetector:
        """Like :meth:`update` for an array whose rows follow the ``channels`` order given at
        construction (saves building a mapping per block).

        Parameters
        ----------
        arr : numpy.ndarray
            (len(channels), n).
        start_ns : int, optional
            Time of the first column, integer ns, checked as in :meth:`update`.

        Returns
        -------
        DecayDetector
            ``self``.

        Raises
        ------
        DataError
            Another shape, a non-finite sample, or a start not where the previous samples
            ended.
        """
        arr = np.asarray(arr, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[0] != len(self._names):
            raise DataError(f"expected shape ({len(self._names)}, n) for channels "
                            f"{self._names}, got {arr.shape}")
        if start_ns is not None:
            self._check_start(start_ns)
        y = arr[self._rows_r]
        f = arr[self._rows_f] if self._rows_f else arr[:0]
        return self._feed(y, f, lambda: nonfinite(self._names, arr))

    def _feed(self, y: np.ndarray, f: np.ndarray, bad_channels) -> DecayDetector:
        """One block of response rows ``y`` and force rows ``f``; ``bad_channels()`` names
        the channels of a non-finite sample for the error."""
        n = y.shape[1]
        if n == 0:
            return self  # nothing to evaluate (and nothing kept aside is due)
        block = self._block_state(y, f)
        if block is not None and block[3] and self._quiet_through(n):
            # The idle fast path: a calm block here is only stored (what _run and _segment
            # would do with it, in one step).
            self._run_on = 0
            self._store.push(y, self._i, self._ref)
            self._i += n
            return self
        if block is None:
            raise DataError(f"non-finite samples in channel(s) {bad_channels()}")
        if self._active:
            if self._cannot_end_in(n):
                self._pending.add(y, f)
                return self
            if self._pending:
                y, f = self._pending.take(y, f)
        return self._run(y, f, block)

    def _flush(self) -> None:
        """Evaluate the blocks kept aside (:meth:`_cannot_end_in`)."""
        if self._pending:
            y, f = self._pending.take()
            self._run(y, f, (None, None, None, False))

    def _run(self, y: np.ndarray, f: np.ndarray, block: tuple) -> DecayDetector:
        ymax, ymin, fmax, calm = block
        n_ = self.n
        n = y.shape[1]
        pos = 0
        while pos < n:
            a = self._i
            if (a % n_.ref == 0 and not self._active and a >= n_.pre
                    and a >= self._ref_ok_from and self._refresh_reference(a)):
                if ymax is None:  # a block that began in a passage (see _block_state)
                    ymax, ymin, fmax, _ = self._calm_block(y, f)
                calm = self._calm(ymax, ymin, fmax)  # new bounds (the block's extremes hold)
            pos = self._segment(y, f, pos, calm)
        return self

    # -- outputs -----------------------------------------------------------------------------
    def pop_completed(self) -> list[PassageWindow]:
        """The passages completed since the last call, in time order.

        Returns
        -------
        list of PassageWindow
            Times in integer ns.
        """
        done, self._done = self._done, []
        return done

    @property
    def active(self) -> ActivePassage | None:
        """The passage in progress (its window start and onset, integer ns), or None."""
        if not self._active:
            return None
        return ActivePassage(self._time(self._start), self._time(self._onset))

    @property
    def noise(self) -> np.ndarray | None:
        """σ per response channel of the reference in effect, in the channels' units (None
        before the first)."""
        return None if self._ref is None else self._exact(self._ref)[1]

    @property
    def armed(self) -> bool:
        """True once a reference exists."""
        return self._ref is not None

    @property
    def samples(self) -> int:
        """Samples processed."""
        return self._i + self._pending.n

    @property
    def envelope(self) -> float:
        """The latest RMS envelope in units of the reference σ (max over response channels;
        dimensionless)."""
        self._flush()
        if self._i == 0:
            return math.sqrt(QMAX / (self.n.env * SCALE))
        q = self._qhist.catch_up(self._ring, self._i, self._exact)
        return math.sqrt(int(q.sum(axis=1).max()) / (self.n.env * SCALE))

    # -- internals ---------------------------------------------------------------------------
    def _time(self, i: int) -> int:
        return sample_time_ns(self.t0_ns, self.rate_hz, i)

    def _segment(self, y: np.ndarray, f: np.ndarray, pos: int, calm: bool) -> int:
        """Process samples from ``pos`` up to the next reference boundary or event; return end.

        calm: no sample of the block can give onset evidence or force under the reference in
        effect. An idle segment that is calm (or has no reference yet) and has no event due
        changes nothing but the sample count: it only goes into the ring, and its quantised d²
        are left for the history to compute if a passage needs them.
        """
        n_ = self.n
        base = self._i - pos  # absolute index of y[:, 0]
        a = self._i
        end = min(y.shape[1], (a // n_.ref + 1) * n_.ref - base)
        due = bool(self._events) and self._events[0][0] <= a
        if self._events and not due:
            end = min(end, self._events[0][0] - base)
        ys = y if pos == 0 and end == y.shape[1] else y[:, pos:end]
        if not due and not self._active and (calm or self._ref is None):
            self._run_on = 0  # no onset evidence in a calm segment (and none before a reference)
        else:
            self._segment_exact(ys, f[:, pos:end], a)
        self._store.push(ys, self._i, self._ref)
        self._i = base + end
        return end

    def _segment_exact(self, ys: np.ndarray, fs: np.ndarray, a: int) -> None:
        """Samples ``a …`` (``ys``, one reference throughout) through the state machine, with
        the characteristic functions of every sample."""
        n_ = self.n
        length = ys.shape[1]
        if self._ref is not None:
            sq = squared_deviation(ys, *self._exact(self._ref))
            q = quantise(sq, keep=True)
        else:
            sq = None
            q = np.full(ys.shape, QMAX, dtype=np.int64)
        hist = self._qhist.catch_up(self._ring, a, self._exact)
        qq = np.concatenate((hist[:, 1:], q), axis=1)
        c0 = np.zeros((qq.shape[0], qq.shape[1] + 1), dtype=np.int64)
        np.cumsum(qq, axis=1, out=c0[:, 1:])
        msum = np.maximum.reduce(c0[:, n_.env:] - c0[:, : length], axis=0)
        self._qhist.advance(qq[:, qq.shape[1] - n_.env:], a + length)
        forced = (np.logical_or.reduce(fs > self.params.force_threshold, axis=0)
                  if fs.shape[0] else None)

        # Axle events due now.
        s = 0
        while self._events and self._events[0][0] <= a:
            _, _, ee = self._events.pop(0)
            if self._active:
                self._ee = max(self._ee, ee)
            elif self._ref is not None:
                self._activate(a, ee)
                s = 1  # the activation sample is not tested for decay
            else:
                self.ignored_events += 1
        self._hop(a, s, sq, forced, msum)

    def _hop(self, a: int, s: int, sq: np.ndarray | None, forced: np.ndarray | None,
             msum: np.ndarray) -> None:
        """The state machine over samples ``a + s …``, hopping from transition to transition
        (sq/forced/msum: d², force and envelope sum of each sample from ``a``; sq None before
        a reference, forced None without force channels)."""
        n_ = self.n
        length = msum.shape[0]
        while s < length:
            if not self._active:
                if sq is None:
                    break
                exceed = np.logical_or.reduce(sq[:, s:] > self._kon2, axis=0)
                r = _runs(exceed, self._run_on)
                trig = r >= n_.min_on
                if forced is not None:
                    trig |= forced[s:]
                j = int(np.argmax(trig))
                if not trig[j]:
                    self._run_on = int(r[-1])
                    break
                i = a + s + j
                self._activate(i - max(int(r[j]), 1) + 1, i)
                s += j + 1
            else:
                idx0 = a + s
                quiet = msum[s:] < self._thr
                if forced is not None:
                    quiet &= ~forced[s:]
                if self._ee > idx0:
                    quiet[: min(self._ee - idx0, length - s)] = False
                j, self._run_q = first_run_reaching(quiet, self._run_q, n_.hold)
                j = length if j < 0 else j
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
                    break

    def _refresh_reference(self, a: int) -> bool:
        """Take a new reference at sample ``a`` (step 1); False when it is refused. It is
        computed exactly only when it must be checked against the noise before a gap."""
        hinted = self._ref is None and self._noise is not None and a < self.n.max_len
        ref = self._store.take(a, exact=hinted)
        if hinted and np.any(ref.sig > NOISE_RATIO * self._noise):
            self.refused_references += 1  # not quiet: the structure is still moving
            return False
        self._store.keep(ref)
        self._set_reference(ref)
        return True

    def _set_reference(self, ref: Reference) -> None:
        """Put ``ref`` in effect from the next sample on."""
        self._ref = ref
        self._qhist.set_reference(self._i, ref)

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

    A passage still in progress at the end of the record is not returned.

    Parameters
    ----------
    t0_ns : int
        Time of the first sample, integer ns.
    rate_hz : float
        Sample rate, Hz.
    channels : mapping of str to numpy.ndarray
        Name → 1-D array, all of one length.
    params : DetectParams
    axles : sequence of AxleEvent
        Axle events, scheduled before the samples are processed.

    Returns
    -------
    list of PassageWindow
        In time order, times in integer ns.

    Raises
    ------
    ConfigError, DataError
        As :class:`DecayDetector` and :meth:`DecayDetector.update`.
    """
    det = DecayDetector(rate_hz, t0_ns, list(channels), params)
    for ev in axles:
        det.add_axle(ev)
    return det.update(channels).pop_completed()
