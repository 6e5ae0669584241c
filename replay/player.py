"""Republish a recorded MCAP log over Zenoh: the recorded bytes, untouched, in log-time order.

Pacing follows the log times (receipt times of the run) against a monotonic clock: ``speed=1``
replays in real time, ``speed=N`` N times faster, ``speed=None`` as fast as the transport takes
it. This is real-time pacing of the output, not synchronisation. Nothing in the log is executed.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from pipeline.core.errors import DataError
from pipeline.core.transport import Publisher
from replay.reader import open_log

__all__ = ["PlayReport", "Player", "Progress"]


@dataclass(frozen=True)
class Progress:
    """Progress of a replay.

    Attributes
    ----------
    sent, total : int
        Messages sent, of the total to send.
    log_time_ns : int
        The log time reached, integer ns.
    elapsed_s : float
        Wall time since the start, s.
    """

    sent: int
    total: int
    log_time_ns: int
    elapsed_s: float


@dataclass(frozen=True)
class PlayReport:
    """What a replay sent.

    Attributes
    ----------
    sent : dict of str to int
        Messages sent, per kind.
    total : int
        Messages of the replayed kinds in the log.
    log_span_ns : int
        The log-time span covered, integer ns.
    elapsed_s : float
        Wall time, s.
    stopped : bool
        Stopped early by :meth:`Player.stop`.
    """

    sent: dict[str, int] = field(default_factory=dict)
    total: int = 0
    log_span_ns: int = 0
    elapsed_s: float = 0.0
    stopped: bool = False


class Player:
    """Republishes a log through a :class:`~pipeline.core.transport.Publisher`.

    Parameters
    ----------
    path : str or PathLike
        The MCAP log.
    publisher : Publisher
        Where to send (its site may differ from the recorded one).
    speed : float or None
        Replay speed factor (> 0; 1: real time), or None for as fast as possible.
    kinds : iterable of str
        Topic kinds to republish; default raw blocks, device frames and events (results,
        status and previews are what a live pipeline computes again).
    progress : callable, optional
        Called with a :class:`Progress` every ``progress_every`` messages and at the end.
    progress_every : int
        Messages between progress calls (at least 1).

    Raises
    ------
    DataError
        ``speed`` is neither > 0 nor None.
    """

    def __init__(self, path: str | os.PathLike, publisher: Publisher, speed: float | None = 1.0,
                 *, kinds: Iterable[str] = ("raw", "frame", "event"),
                 progress: Callable[[Progress], None] | None = None,
                 progress_every: int = 1000) -> None:
        if speed is not None and not speed > 0:
            raise DataError(f"replay speed must be > 0 or None, got {speed!r}")
        self.path = path
        self.publisher = publisher
        self.speed = speed
        self.kinds = tuple(kinds)
        self.progress = progress
        self.progress_every = max(1, int(progress_every))
        self._stop = threading.Event()

    def stop(self) -> None:
        """Ask a running :meth:`run` (on another thread) to stop after the current message."""
        self._stop.set()

    def run(self) -> PlayReport:
        """Send the log, paced by its log times; returns when done or stopped.

        Returns
        -------
        PlayReport

        Raises
        ------
        LogError
            The log cannot be opened or read (:func:`replay.reader.open_log`).
        """
        sent: dict[str, int] = {}
        n = 0
        first_log: int | None = None
        last_log = 0
        t0 = time.monotonic()
        with open_log(self.path) as log:
            total = sum(info.count for info in log.metadata.topics.values()
                        if info.kind in self.kinds)
            for msg in log.messages(kinds=self.kinds, decode=False):
                if self._stop.is_set():
                    break
                if first_log is None:
                    first_log = msg.log_time_ns
                last_log = msg.log_time_ns
                if self.speed is not None:
                    due = t0 + (msg.log_time_ns - first_log) * 1e-9 / self.speed
                    delay = due - time.monotonic()
                    # Event.wait as the pacing sleep, so stop() interrupts it.
                    if delay > 0 and self._stop.wait(delay):
                        break
                self.publisher.publish_bytes(msg.kind, msg.data, msg.channel)
                sent[msg.kind] = sent.get(msg.kind, 0) + 1
                n += 1
                if self.progress is not None and n % self.progress_every == 0:
                    self.progress(Progress(n, total, msg.log_time_ns, time.monotonic() - t0))
        elapsed = time.monotonic() - t0
        if self.progress is not None:
            self.progress(Progress(n, total, last_log, elapsed))
        return PlayReport(sent=sent, total=total,
                          log_span_ns=0 if first_log is None else last_log - first_log,
                          elapsed_s=elapsed, stopped=self._stop.is_set())
