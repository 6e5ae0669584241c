"""Acquisition loop: poll adapters in threads and hand every block and event to a sink.

``AcquisitionNode(adapters, sink)`` runs one thread per adapter (a slow or faulted device never
holds up another). Each thread opens its adapter, polls it, and calls ``sink(item)`` for every
SampleBlock/Event (a FrameBlock for the blocks of one time of a device whose spec says
``frames``, :mod:`acquire.framing`) -- calls are serialised by a lock, so a sink (Zenoh publisher, MCAP logger)
need not be thread-safe. A sink that raises is logged and counted (``sink_errors``); acquisition
goes on.

Faults: when ``open()`` or ``poll()`` raises DeviceError (the adapter wraps SerialException,
OSError and can.CanError), the node emits ``Event(kind="fault", data={"error": ...})`` once per
outage, closes the adapter (its partial blocks are flushed to the sink), and retries ``open()``
with exponential backoff (``backoff_initial`` = 0.05 s, doubling, capped at ``backoff_max`` =
1 s). When the device is back it emits ``Event(kind="gap", data={"start_ns", "end_ns",
"reason": "fault", "missing": <samples at rate_hz>})`` spanning from the fault to the reopen.
For a serial device that comes back under another path, point ``port`` at a symlink that is
repointed (as udev's /dev/serial/by-id/ does) or make it a callable; it is resolved at every open.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Self

from acquire.adapter import Adapter, fault_types
from acquire.framing import group_frames
from pipeline.core.block import Event, FrameBlock, SampleBlock
from pipeline.core.errors import BridgeidError, DeviceError

log = logging.getLogger(__name__)

Sink = Callable[[SampleBlock | FrameBlock | Event], None]


@dataclass
class NodeStats:
    """Counters of the loop, cumulative.

    Attributes
    ----------
    items : int
        Items handed to the sink.
    sink_errors : int
        Sink calls that raised (logged, not re-raised).
    faults : int
        Device outages (a failed first open or a fault during a poll).
    failed_opens : int
        ``open()`` attempts that failed.
    """

    items: int = 0
    sink_errors: int = 0
    faults: int = 0
    failed_opens: int = 0


class AcquisitionNode:
    """Runs adapters in threads and forwards their output to ``sink`` (see module docstring);
    a context manager (start on enter, stop on exit).

    Parameters
    ----------
    adapters : sequence of Adapter
        The devices, with distinct ids.
    sink : callable
        Called with every SampleBlock, FrameBlock and Event, one call at a time.
    poll_timeout : float
        The longest wait of one ``poll``, s.
    backoff_initial, backoff_max : float
        The first and the largest wait between reopen attempts, s (doubling in between).

    Raises
    ------
    ValueError
        Adapter ids that are not distinct, or not 0 < backoff_initial <= backoff_max.
    """

    def __init__(self, adapters: Sequence[Adapter], sink: Sink, poll_timeout: float = 0.05,
                 backoff_initial: float = 0.05, backoff_max: float = 1.0) -> None:
        ids = [a.id for a in adapters]
        if len(set(ids)) != len(ids):
            raise ValueError(f"adapter ids must be distinct, got {ids}")
        if not 0 < backoff_initial <= backoff_max:
            raise ValueError("need 0 < backoff_initial <= backoff_max")
        self.adapters = list(adapters)
        self.sink = sink
        self.poll_timeout = float(poll_timeout)
        self.backoff_initial = float(backoff_initial)
        self.backoff_max = float(backoff_max)
        self.stats = NodeStats()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def start(self) -> AcquisitionNode:
        """Start one thread per adapter (idempotent while running).

        Returns
        -------
        AcquisitionNode
            ``self``.
        """
        if self._threads:
            return self
        self._stop.clear()
        for ad in self.adapters:
            t = threading.Thread(target=self._run, args=(ad,), name=f"acquire {ad.id}",
                                 daemon=True)
            self._threads.append(t)
            t.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the threads, close the adapters and deliver what they flush. Idempotent.

        Parameters
        ----------
        timeout : float
            The longest wait for each thread to end, s.
        """
        self._stop.set()
        for t in self._threads:
            t.join(timeout)
        self._threads = []

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        """True while any adapter's thread is alive."""
        return any(t.is_alive() for t in self._threads)

    # ---- per-adapter loop -----------------------------------------------------------------

    def _deliver(self, items: Sequence[SampleBlock | Event], frames: bool = False) -> None:
        if not items:
            return
        if frames:
            items = group_frames(items)
        with self._lock:
            for item in items:
                self.stats.items += 1
                try:
                    self.sink(item)
                except Exception:  # a broken sink must not stop acquisition
                    self.stats.sink_errors += 1
                    log.exception("sink failed on %s", type(item).__name__)

    def _event(self, ad: Adapter, kind: str, data: dict, time_ns: int | None = None) -> None:
        self._deliver([Event(kind=kind, time_ns=time_ns or time.time_ns(), source=ad.id,
                             data=data)])

    def _run(self, ad: Adapter) -> None:
        faults = (DeviceError, *fault_types())
        # a port callable that cannot resolve yet (ConfigError) is an outage too, not a crash
        open_faults = (BridgeidError, *fault_types())
        fault_ns: int | None = None  # start of the current outage
        backoff = self.backoff_initial
        try:
            while not self._stop.is_set():
                if not ad.is_open:
                    try:
                        ad.open()
                    except open_faults as exc:
                        self.stats.failed_opens += 1
                        if fault_ns is None:  # could not open at start: an outage too
                            fault_ns = time.time_ns()
                            self.stats.faults += 1
                            self._event(ad, "fault", {"error": str(exc), "during": "open"},
                                        fault_ns)
                        self._stop.wait(backoff)  # backoff before the next attempt
                        backoff = min(2 * backoff, self.backoff_max)
                        continue
                    backoff = self.backoff_initial
                    if fault_ns is not None:
                        now = time.time_ns()
                        missing = round((now - fault_ns) * 1e-9 * ad.spec.rate_hz)
                        self._event(ad, "gap", {"start_ns": fault_ns, "end_ns": now,
                                                "reason": "fault", "missing": missing}, now)
                        fault_ns = None
                try:
                    items = ad.poll(self.poll_timeout)
                except faults as exc:
                    fault_ns = time.time_ns()
                    self.stats.faults += 1
                    items = ad.drain()
                    ad.close()
                    items += ad.drain()
                    self._deliver(items, ad.spec.frames)
                    self._event(ad, "fault", {"error": str(exc), "during": "poll"}, fault_ns)
                    continue
                self._deliver(items, ad.spec.frames)
        finally:
            ad.close()
            self._deliver(ad.drain(), ad.spec.frames)
