"""From sample blocks and events to identified passages: the pipeline's in-process core.

Blocks of every channel are aligned on a common grid (:class:`ChannelAligner`), passages are
cut by the onset/decay detector (:class:`PassageAssembler`), and every completed passage is handed
to :func:`~pipeline.identification.record.identify_passage` together with the window the detector
found. The live pipeline, replay and ``bridgeid identify LOG.mcap`` all run this class, so they
give the same results on the same samples; the streaming stages themselves are chunk-invariant.

After each identification the loop is closed (:func:`pipeline.loop.diagnose.diagnose`: residuals,
effect library, EI before/after) and a second result with ``stage = "diagnosis"`` follows the
first (``stage = "identify"``, published as soon as the passage has decayed). Over the series of
passages the bridge's effects are fitted jointly and the environmental trend of EI against the
mean of a ``T:`` temperature channel when one is streamed, else against the time of day
(:mod:`pipeline.stream.live_series`).

Vehicle timing: a ``vehicle`` event (from axle detectors: entry time and measured speed) moves
the site's declared vehicles to that entry time and speed; without one, the declared vehicles
keep their declared speeds and are placed where their quasi-static response best matches the
measured one (:mod:`pipeline.identification.entry_time`), before the detected onset (only the
time-domain shape depends on the entry time; W₀ and hence EI do not).
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from pipeline.core.block import Event, FrameBlock, SampleBlock
from pipeline.core.errors import BridgeidError
from pipeline.core.event_limits import event_problem
from pipeline.core.site.config import SiteConfig
from pipeline.identification.entry_time import entry_from_response
from pipeline.identification.integrals import Window
from pipeline.identification.record import identify_passage
from pipeline.stream.align import ChannelAligner, Gap
from pipeline.stream.declared import detector_findings, match_vehicle_events
from pipeline.stream.detect.types import AxleEvent, DetectParams
from pipeline.stream.diagnosis_worker import DiagnosisWorker
from pipeline.stream.feed_plan import (
    FramePlan,
    PassageCounters,
    detect_params,
    frame_plan,
    measured_load_channels,
    site_channels,
)
from pipeline.stream.live_series import LiveSeries
from pipeline.stream.results import PassageResult, of_window
from pipeline.stream.windows import CompletedPassage, PassageAssembler

log = logging.getLogger(__name__)

RECENT_EVENTS = 64  # axle hits and vehicle events kept


class PassagePipeline:
    """Blocks and events in, one result dict per passage and stage out (via ``on_result``).

    Parameters
    ----------
    site : SiteConfig
        The bridge, its sensors and the declared vehicles.
    on_result : callable, optional
        Called with each result dict (``stage`` "identify" or "diagnosis", ``status``, ``EI``
        and ``EI_std`` in N·m², ...), in the thread that fed the block (or the diagnosis
        worker's, with ``diagnose_async``).
    channels : list of str, optional
        The channels to align; default the site's response channels plus any ``F:``/``x:``
        channel named by the site's vehicles. Blocks of other channels are counted and ignored.
    params : DetectParams, optional
        The decay detector's parameters; default from the site.
    diagnose : bool
        Close the loop on every identified passage.
    diagnose_async : bool
        Close it on a worker thread (the live pipeline) rather than in line (replay, tests).
    keep_results : int, optional
        Keep only the last this many result dicts in :attr:`results` (a live pipeline runs for
        days; every result went to ``on_result`` already); None keeps all (replay).
    series : LiveSeries, optional
        The series the diagnosed passages join (default one of its own).
    """

    def __init__(self, site: SiteConfig, *, on_result: Callable[[dict], None] | None = None,
                 channels: list[str] | None = None, params: DetectParams | None = None,
                 diagnose: bool = True, diagnose_async: bool = False,
                 keep_results: int | None = None, series: LiveSeries | None = None):
        self.site = site
        self.diagnose = diagnose
        # The live pipeline closes the loop on a worker thread (a diagnosis takes seconds; the
        # stream must go on); replay and tests do it in line, so results come in a fixed order.
        self._worker: DiagnosisWorker | None = None
        if diagnose and diagnose_async:
            self._worker = DiagnosisWorker(lambda job: self.diagnosis(*job), self._publish,
                                           self._skipped_diagnosis)
        # Start of the data after the last gap (or of the stream: a pipeline restarted mid-
        # passage sees its data resume): a passage that may have begun before it is incomplete.
        self._resume_ns: int | None = None
        self._resume_pending = True
        # The recent axle hits and vehicle events are enough (a passage looks back one
        # pre-window); bounded for days of operation.
        self._axle_times: deque[int] = deque(maxlen=RECENT_EVENTS)
        # The passages diagnosed: the campaign's joint fit and the environmental trend
        self.series = series or LiveSeries()
        self._last_identification = None
        self._last_site: SiteConfig | None = None
        self._temperature: dict[str, tuple[float, int]] = {}  # T: channel → (sum, n)
        self.params = params or detect_params(site)
        self.channels = channels or [*site_channels(site), *measured_load_channels(site)]
        self._aligned = frozenset(self.channels)
        self.on_result = on_result or (lambda r: None)
        self.counters = PassageCounters()
        self._reported = 0  # passages reported so far, any outcome: their numbers
        self._clock_ns: int | None = None  # end of the latest block: the data clock
        self.results: list[dict] | deque[dict] = (
            [] if keep_results is None else deque(maxlen=keep_results))
        self._aligner: ChannelAligner | None = None
        responses = set(site_channels(site))
        self._detect = [c for c in self.channels if c in responses] or None
        self._assembler = PassageAssembler(self.params, detect=self._detect)
        self._vehicle_events: deque[Event] = deque(maxlen=RECENT_EVENTS)
        self.last_error = ""
        self._last_refusal = ""  # why the stages last restarted (_restart)
        self._plans: dict[tuple[str, ...], FramePlan] = {}  # per frame layout

    # -- inputs ------------------------------------------------------------------------------
    def feed_block(self, block: SampleBlock) -> None:
        """Feed one block of one channel.

        A block the streaming stages refuse (another rate, non-finite values) or that trips
        them never stops the pipeline: the passage in progress is reported aborted with the
        reason and the stages restart from the next block (``counters.errors``,
        :attr:`last_error`). A ``T:`` block joins the temperature mean; a block of a channel
        not aligned is counted (``counters.ignored_blocks``) and ignored.

        Parameters
        ----------
        block : SampleBlock
            Samples of one channel, start time in integer ns, rate in Hz.
        """
        c = self.counters
        if block.channel.startswith("T:") and block.n:
            self._add_temperature(block.channel, block.values)
        if block.channel not in self._aligned:
            c.ignored_blocks += 1
            return
        c.add_block(block.channel, block.values.shape[0])
        self._align(block, ChannelAligner.update)

    def feed_frame(self, frame: FrameBlock) -> None:
        """Feed one device's frame: the same as feeding each of its rows as a block (seq = the
        frame's), done on the whole array at once when it continues the stream of every
        aligned channel (:meth:`ChannelAligner.update_frame`).

        Parameters
        ----------
        frame : FrameBlock
            A (channels, n) array of samples, start time in integer ns, rate in Hz.
        """
        c = self.counters
        plan = self._plans.get(frame.channels)
        if plan is None:
            if len(self._plans) > 64:
                self._plans.clear()
            plan = self._plans[frame.channels] = frame_plan(frame.channels, self.channels)
        if frame.n:
            for k in plan.temperature:
                self._add_temperature(frame.channels[k], frame.values[k])
        c.ignored_blocks += plan.ignored
        if not plan.used:
            return
        c.add_frame(plan.used, frame.n)
        self._align(frame, ChannelAligner.update_frame)

    def _add_temperature(self, channel: str, values: np.ndarray) -> None:
        # Temperature: slow, not aligned; its mean since the last passage goes with the next.
        total, n = self._temperature.get(channel, (0.0, 0))
        self._temperature[channel] = (total + float(values.sum()), n + values.size)

    def _align(self, item: SampleBlock | FrameBlock, update) -> None:
        """Advance the data clock, hand ``item`` to the aligner (``update(aligner, item)``) and
        its released frames to the assembler; a refusal restarts the stages (see
        :meth:`feed_block`)."""
        self._clock_ns = max(self._clock_ns or item.end_ns, item.end_ns)
        try:
            if self._aligner is None:
                self._aligner = ChannelAligner(self.channels, item.rate_hz)
            update(self._aligner, item)
            self._assemble()
        except (BridgeidError, ValueError, IndexError, ArithmeticError) as exc:
            what = (f"frame seq {item.seq} of {item.source!r}" if isinstance(item, FrameBlock)
                    else f"block seq {item.seq} of {item.channel!r}")
            self._restart(what, f"{type(exc).__name__}: {exc}")
        self._collect()

    def _assemble(self) -> None:
        for item in self._aligner.pop():
            if isinstance(item, Gap):
                self._resume_pending = True
            elif self._resume_pending and item.n:
                self._resume_ns, self._resume_pending = item.start_ns, False
            self._assembler.update(item)

    def _restart(self, what: str, why: str) -> None:
        # Report the passage in progress (if any) as aborted, then start the stages afresh:
        # nothing is integrated across the block that could not be placed.
        self.counters.errors += 1
        reason = f"{what} refused: {why}"
        # The same refusal block after block (a rate the detector cannot take) is logged once,
        # then counted (counters.errors): 16 x 2.56 MHz frames logged 8 lines a second.
        if why != self._last_refusal:
            log.warning("pipeline restarts its streaming stages: %s (repeats of this refusal "
                        "are counted, not logged)", reason)
        self._last_refusal = why
        self.last_error = reason
        self._collect()
        if self._assembler.active:
            self.counters.aborted += 1
            self._publish(PassageResult(self._next_number(), self.site.name, "aborted",
                                        reason=reason))
        self._aligner = None
        self._assembler = PassageAssembler(self.params, detect=self._detect,
                                           event_timing=self._assembler.event_timing)
        for ev in self._vehicle_events:
            self._assembler.add_axle(self._axle_of(ev))

    def feed_event(self, event: Event) -> None:
        """Feed one event: axle hits start a passage (they come before the vehicle enters); a
        vehicle event (speed, entry time) sets the vehicle's timing and the earliest possible
        end. Other kinds are counted and ignored.

        An event that fails :func:`~pipeline.core.event_limits.event_problem` (a time far from
        the data clock, an impossible speed, ...) is rejected: counted
        (``counters.rejected_events``), logged and kept in :attr:`last_error`.

        Parameters
        ----------
        event : Event
            ``kind`` ``"axle"`` (``time_ns``, integer ns) or ``"vehicle"`` (``data``:
            ``entry_time_ns``, integer ns; ``speed``, m/s; optional ``vehicle`` id).
        """
        self.counters.events += 1
        problem = event_problem(event, self._clock_ns)
        if problem is not None:
            self.counters.rejected_events += 1
            self.last_error = f"{event.kind} event from {event.source or '?'} rejected: {problem}"
            log.warning("%s", self.last_error)
            return
        if event.kind == "axle":
            self._axle_times.append(event.time_ns)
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
        self._assembler.add_axle(self._axle_of(event))

    def _axle_of(self, event: Event) -> AxleEvent:
        entry = int(event.data["entry_time_ns"])
        speed = float(event.data["speed"])
        v = self._vehicle(event.data.get("vehicle"))
        L = self.site.structure.length + (v.length if v else 0.0)
        return AxleEvent(entry, entry + int(L / speed * 1e9))

    # -- outputs -----------------------------------------------------------------------------
    @property
    def live_integrals(self) -> dict[str, float]:
        """The running ∫y dt per channel of the passage in progress, in the channel's unit
        times s (m·s for ``w:``); empty when idle."""
        return self._assembler.live_integrals()

    @property
    def active(self) -> bool:
        """True while a passage is in progress (onset detected, not yet decayed)."""
        return self._assembler.active

    @property
    def axle_event_timing(self) -> dict[str, int]:
        """Late and ignored axle/vehicle events since the start, restarts included
        (:attr:`PassageAssembler.event_timing`)."""
        return self._assembler.event_timing

    def _vehicle(self, vid):
        return next((v for v in self.site.vehicles if v.id == vid), None)

    def _collect(self) -> None:
        for cp in self._assembler.pop_completed():
            self.counters.passages += 1
            number = self._next_number()
            reason = self.incomplete_reason(cp)
            if reason:
                self.counters.aborted += 1
                self._publish(of_window(cp, number, self.site.name, "identify", "aborted",
                                        reason=reason))
                continue
            result = self.identify(cp, number)
            self._publish(result)
            if self.diagnose and result.identified:
                # the identification and the site with its vehicles placed, as identify() made
                # them (placing them from the response is a matched filter: not done twice)
                job = (cp, result, self._last_identification, self._last_site,
                       self._take_temperature())
                if self._worker is not None:
                    self._worker.submit(job)
                else:
                    self._publish(self.diagnosis(*job))
        for a in self._assembler.pop_aborted():
            self.counters.aborted += 1
            self._publish(PassageResult(self._next_number(), self.site.name, "aborted",
                                        reason=a.reason,
                                        body={"start_ns": a.start_ns, "onset_ns": a.onset_ns}))

    def _vehicle_events_of(self, cp: CompletedPassage) -> list[Event]:
        """Vehicle events whose entry lies in the passage's window or one pre-window before."""
        w = cp.window
        return [e for e in self._vehicle_events
                if w.start_ns - 1e9 * self.params.pre_s <= int(e.data["entry_time_ns"])
                <= w.end_ns]

    def passage_site(self, cp: CompletedPassage) -> SiteConfig:
        """The site with its vehicles placed for this passage.

        A matched vehicle event gives its vehicle's speed and entry time; without one the
        vehicles keep their declared speeds and spacing in time, placed where the response
        says they entered, else at the detected onset.

        Parameters
        ----------
        cp : CompletedPassage

        Returns
        -------
        SiteConfig
            With each vehicle's ``entry_time`` in s from ``cp.t0_ns`` (the passage's sample 0)
            and ``speed`` in m/s.
        """
        if not self.site.vehicles:
            return self.site
        events = self._vehicle_events_of(cp)
        by_id = match_vehicle_events(self.site.vehicles, events)
        first_declared = min(v.entry_time for v in self.site.vehicles)
        if events:
            anchor = events[0].data["entry_time_ns"] - cp.t0_ns
        else:
            # No axle detector: when the response says the vehicles entered (a matched filter
            # on their declared loads, pipeline/identification/entry_time.py), else at the onset.
            entry = entry_from_response(self.site, cp.rate_hz, cp.channels, cp.n_pre,
                                        round((cp.window.onset_ns - cp.t0_ns) * cp.rate_hz / 1e9))
            anchor = (cp.window.onset_ns - cp.t0_ns if entry is None else round(entry * 1e9))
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

    def entry_from_response(self, cp: CompletedPassage) -> bool:
        """Whether :meth:`passage_site` placed this passage's vehicles from the response.

        Returns
        -------
        bool
            True when the site declares vehicles and no vehicle event (axle detectors) lies
            in the passage's window or one pre-window before it.
        """
        return bool(self.site.vehicles) and not self._vehicle_events_of(cp)

    def incomplete_reason(self, cp: CompletedPassage) -> str:
        """Why a detected passage cannot be a whole passage.

        After a gap (or when the stream starts, e.g. a pipeline restarted mid-passage) a vehicle
        may already be on the structure: a passage whose onset comes sooner after the data
        resumed than the slowest declared vehicle takes to cross, with no axle hit after the
        resumption to show where it began, may have been cut, and is never identified.

        Parameters
        ----------
        cp : CompletedPassage

        Returns
        -------
        str
            The reason (``"incomplete: ..."``), or ``""`` when the passage can be whole.
        """
        if self._resume_ns is None or not self.site.vehicles:
            return ""
        w = cp.window
        crossing = (self.site.structure.length + max(v.length for v in self.site.vehicles)) / min(
            v.speed for v in self.site.vehicles)
        if w.onset_ns - self._resume_ns >= crossing * 1e9:
            return ""
        if any(self._resume_ns <= t <= w.onset_ns + 1e9 * self.params.lead_s
               for t in self._axle_times):
            return ""
        return (f"incomplete: the data resumed {(w.onset_ns - self._resume_ns) / 1e9:.1f} s "
                f"before the onset (after a gap or a restart), less than a vehicle takes to "
                f"cross ({crossing:.1f} s), and no axle hit shows the vehicle entered after it")

    def speed_uncertainty(self, cp: CompletedPassage) -> float:
        """The relative standard uncertainty of the speed the axle detectors measured.

        Each hit is timed to one sample (uniform error, σ_t = Δt/√12), so per axle
        σ_v/v = √2·σ_t·v/Δx over the detector spacing Δx (m), divided by √(n axles) for a
        vehicle; the RMS over the passage's vehicle events.

        Parameters
        ----------
        cp : CompletedPassage

        Returns
        -------
        float
            σ_v / v (dimensionless); 0 with fewer than two detectors or no vehicle event.
        """
        dets = self.site.axle_detectors
        if len(dets) < 2:
            return 0.0
        events = self._vehicle_events_of(cp)
        if not events:
            return 0.0
        dx = max(d.x for d in dets) - min(d.x for d in dets)
        sigma_t = 1.0 / (cp.rate_hz * np.sqrt(12.0))
        rel = [np.sqrt(2.0) * sigma_t * float(e.data["speed"]) / dx
               / np.sqrt(max(1, int(e.data.get("n_axles") or 1))) for e in events]
        return float(np.sqrt(np.mean(np.square(rel))))

    def _next_number(self) -> int:
        """The number of the next passage reported, whatever its outcome (identified, failed,
        aborted): one sequence, so no two passages share a number."""
        self._reported += 1
        return self._reported

    def _publish(self, result: PassageResult) -> None:
        message = result.to_json()
        self.results.append(message)
        self.on_result(message)

    def identify(self, cp: CompletedPassage, number: int | None = None) -> PassageResult:
        """Identify one completed passage (the result published on …/result).

        With vehicle speeds measured by the axle detectors, ``EI_std`` also carries the
        speed's relative uncertainty (:meth:`speed_uncertainty`), in quadrature.

        Parameters
        ----------
        cp : CompletedPassage
        number : int, optional
            The passage's number; default: the next one.

        Returns
        -------
        PassageResult
            Stage ``"identify"``, status ``"ok"``, ``"timed_out"`` (the window was cut) or
            ``"failed"`` (a :class:`BridgeidError` from the identification, its message the
            reason; counted in ``counters.failed``, never raised).
        """
        t, channels, window = passage_arrays(cp)
        number = self._next_number() if number is None else number
        try:
            site = self.passage_site(cp)
            res = identify_passage(site, t, channels, window=window)
        except BridgeidError as exc:
            self.counters.failed += 1
            return of_window(cp, number, self.site.name, "identify", "failed", reason=str(exc))
        speed_rel = self.speed_uncertainty(cp)
        if speed_rel:
            # W₀ ∝ 1/v for declared loads at a measured constant speed: the speed's relative
            # uncertainty enters EI one to one, beside the noise (independent, so in quadrature).
            res = replace(res, EI_std=float(np.hypot(res.EI_std, res.EI * speed_rel)),
                          notes=[*res.notes, (f"EI_std includes the measured speed's relative "
                                              f"uncertainty {speed_rel:.2e} (axle detectors)")],
                          findings=[*res.findings, *detector_findings(
                              self.site.vehicles, match_vehicle_events(
                                  self.site.vehicles, self._vehicle_events_of(cp)),
                              speed_rel, cp.rate_hz, len(self.site.axle_detectors))])
        self._last_identification, self._last_site = res, site
        vehicles = [{"id": v.id, "speed": v.speed, "entry_time": v.entry_time}
                    for v in site.vehicles]
        return of_window(cp, number, self.site.name, "identify",
                         "timed_out" if cp.window.timed_out else "ok",
                         body={**res.to_json(), "vehicles": vehicles})

    @property
    def pending_diagnoses(self) -> int:
        """The number of diagnoses queued or running on the worker (0 without one)."""
        return self._worker.pending if self._worker is not None else 0

    def close(self) -> None:
        """Stop the worker (idempotent): queued diagnoses, and one still running after
        STOP_WAIT_S, are reported as skipped, not dropped silently."""
        if self._worker is not None:
            self._worker.close()
            self._worker = None

    def _skipped_diagnosis(self, job, why: str) -> PassageResult:
        cp, result = job[0], job[1]
        return of_window(cp, result.passage, self.site.name, "diagnosis", "skipped",
                         reason=f"{why} (re-run `bridgeid identify` on the log)")

    def _take_temperature(self) -> float | None:
        """Mean of the T: channels since the last passage (and start a new mean)."""
        temps = {ch: total / n for ch, (total, n) in self._temperature.items() if n}
        self._temperature = {}
        return float(np.mean(list(temps.values()))) if temps else None

    def diagnosis(self, cp: CompletedPassage, result: PassageResult, ident, site: SiteConfig,
                  temperature: float | None) -> PassageResult:
        """Close the loop on an identified passage and add it to the series' joint fit and
        environmental trend (:class:`LiveSeries`).

        Parameters
        ----------
        cp : CompletedPassage
        result : PassageResult
            The passage's identify-stage result (its number is reused).
        ident : Identification
            The identification it reported.
        site : SiteConfig
            The site with the vehicles placed as for that identification.
        temperature : float or None
            The mean of the ``T:`` channels since the previous passage, °C; None without.

        Returns
        -------
        PassageResult
            Stage ``"diagnosis"``, status ``"ok"`` or ``"failed"`` (a :class:`BridgeidError`,
            its message the reason; never raised).
        """
        from pipeline.loop.diagnose import diagnose

        t, channels, _ = passage_arrays(cp)
        try:
            dg = diagnose(site, t, channels, ident, entry_free=self.entry_from_response(cp))
        except BridgeidError as exc:
            return of_window(cp, result.passage, self.site.name, "diagnosis", "failed",
                             reason=str(exc))
        d = dg.to_json()
        lane_y = site.vehicles[0].y if len(site.vehicles) == 1 else None
        deck = d.get("deck_after")
        series = self.series.add(f"passage {result.passage}", dg, d["EI_after"], d["EI_std"],
                                  (cp.t0_ns / 3.6e12) % 24.0, temperature, lane_y,
                                  (deck[0]["EI"], deck[0]["EI_std"]) if deck else None)
        return of_window(cp, result.passage, self.site.name, "diagnosis", "ok",
                         body={"temperature": temperature, **d, **series})


def passage_arrays(cp: CompletedPassage) -> tuple[np.ndarray, dict[str, np.ndarray], Window]:
    """The arrays of a completed passage as :meth:`PassagePipeline.identify` uses them, for
    offline re-identification of the very same samples.

    Parameters
    ----------
    cp : CompletedPassage

    Returns
    -------
    t : numpy.ndarray
        Sample times, s from ``cp.t0_ns``.
    channels : dict of str to numpy.ndarray
        The passage's samples per channel.
    window : Window
        The detected window, s from ``cp.t0_ns`` (its tail: the decay hold).
    """
    n = len(next(iter(cp.channels.values())))
    w = cp.window
    return (np.arange(n) / cp.rate_hz, dict(cp.channels),
            Window((w.start_ns - cp.t0_ns) / 1e9, (w.end_ns - cp.t0_ns) / 1e9,
                   (w.end_ns - w.decay_ns) / 1e9, w.timed_out))
