"""The live pipeline's diagnosis thread: closes the loop on identified passages one at a time,
off the stream's thread, and stops within a bounded time.

A diagnosis takes seconds (a long record, a loaded machine: tens of seconds), and a stop
(Ctrl-C, SIGTERM from ``bridgeid live``) must finish the log within a few seconds. So
:meth:`DiagnosisWorker.close` reports every queued passage as skipped, waits at most
``wait_s`` for the one in progress, and if that is still running reports it as skipped too and
abandons it: the thread is a daemon, and whatever it computes afterwards is discarded, never
published into a closed log. ``bridgeid identify LOG`` closes the loop on those passages later.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any

STOP_WAIT_S = 2.0  # how long a stop waits for the diagnosis in progress

Job = Any  # (completed passage, its identify result, identification, site, temperature)


class DiagnosisWorker:
    """``run(job)`` → result on a thread, results to ``publish``; ``skipped(job, reason)`` →
    the result that says a job was not done."""

    def __init__(self, run: Callable[[Job], Any], publish: Callable[[Any], None],
                 skipped: Callable[[Job, str], Any]):
        self._run, self._publish, self._skipped = run, publish, skipped
        self._jobs: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self._current: Job | None = None
        self._abandoned = False
        self._thread: threading.Thread | None = threading.Thread(
            target=self._loop, name="diagnosis", daemon=True)
        self._thread.start()

    def submit(self, job: Job) -> None:
        self._jobs.put(job)

    @property
    def pending(self) -> int:
        """Diagnoses queued or running."""
        return self._jobs.unfinished_tasks

    def close(self, wait_s: float = STOP_WAIT_S) -> None:
        """Stop (idempotent): queued jobs are reported skipped; the one in progress gets
        ``wait_s`` seconds to finish, then is reported skipped and abandoned."""
        if self._thread is None:
            return
        while True:
            try:
                job = self._jobs.get_nowait()
            except queue.Empty:
                break
            self._publish(self._skipped(job, "the pipeline stopped before the loop was closed "
                                             "on this passage"))
            self._jobs.task_done()
        self._jobs.put(None)
        self._thread.join(timeout=wait_s)
        if self._thread.is_alive():
            with self._lock:
                self._abandoned = True
                job = self._current
            if job is not None:
                self._publish(self._skipped(job, f"the pipeline stopped while the loop was "
                                                 f"being closed on this passage (waited "
                                                 f"{wait_s:g} s)"))
        self._thread = None

    def _loop(self) -> None:
        while True:
            job = self._jobs.get()
            try:
                if job is None:
                    return
                with self._lock:
                    self._current = job
                result = self._run(job)
                with self._lock:
                    self._current = None
                    if self._abandoned:
                        return  # reported skipped at the stop: the log is closed
                    self._publish(result)
            finally:
                self._jobs.task_done()
