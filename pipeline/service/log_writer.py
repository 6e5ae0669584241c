"""MCAP writing off the pipeline's hot thread: a bounded queue in front of a McapRecorder.

The thread that drains Zenoh only puts (kind, bytes, channel, times) on the queue; this writer's
thread calls :meth:`McapRecorder.write_bytes`. Nothing is dropped: a full queue makes ``put``
wait, which backs up to the subscriber and, with BLOCK congestion control, to the publisher
(the semantics of the synchronous write, one queue later). The log time is taken at receipt,
by the caller, not when the message is written. mcap's chunk compression (zstd) releases the
GIL, so on two cores the writing overlaps the decoding and detection instead of adding to them.

A write that fails (disk full, :class:`~pipeline.core.errors.LogError`) stops the writer; the
error is raised by the next ``put`` (or by :meth:`wait` / :meth:`close`), in the caller's
thread, as the synchronous write raised it.
"""

from __future__ import annotations

import queue
import threading

from pipeline.core.byte_queue import ByteBoundedQueue
from pipeline.core.errors import LogError
from pipeline.service.recorder import McapRecorder

QUEUE_ITEMS = 4096  # messages queued at most (each a reference to bytes already received)
QUEUE_BYTES = 256 << 20  # and their bytes: frames of many channels are megabytes each
_PUT_WAIT_S = 0.5  # a full queue is re-checked this often for a writer that failed


class LogWriter:
    """Writes to ``recorder`` on its own thread, in the order of :meth:`put`."""

    def __init__(self, recorder: McapRecorder, maxsize: int = QUEUE_ITEMS,
                 max_bytes: int = QUEUE_BYTES) -> None:
        self.recorder = recorder
        self._queue = ByteBoundedQueue(maxsize, max_bytes)
        self._error: LogError | None = None
        self._closed = False
        self.written = 0
        self._thread = threading.Thread(target=self._run, name="pipeline-mcap", daemon=True)
        self._thread.start()

    def put(self, kind: str, data: bytes, *, channel: str = "",
            publish_time_ns: int | None = None, log_time_ns: int | None = None,
            sequence: int = 0) -> None:
        """Queue one message for :meth:`McapRecorder.write_bytes` (same arguments); waits
        while the queue is full. Raises the writer's LogError once it has failed."""
        item = (kind, data, channel, publish_time_ns, log_time_ns, sequence)
        while True:
            if self._error is not None:
                raise self._error
            try:
                self._queue.put(item, len(data), timeout=_PUT_WAIT_S)
                return
            except queue.Full:
                continue

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                if self._error is None:
                    kind, data, channel, publish_ns, log_ns, seq = item
                    self.recorder.write_bytes(kind, data, channel=channel,
                                              publish_time_ns=publish_ns, log_time_ns=log_ns,
                                              sequence=seq)
                    self.written += 1
            except LogError as exc:
                self._error = exc  # the rest queued is lost with the file: raise it to the caller
            finally:
                self._queue.task_done()

    def wait(self) -> None:
        """Return once everything put so far is written (or raise the writer's LogError)."""
        self._queue.join()
        if self._error is not None:
            raise self._error

    @property
    def pending(self) -> int:
        """Messages queued and not yet written."""
        return self._queue.qsize()

    def close(self) -> None:
        """Write what is queued, stop the thread. Idempotent; the recorder stays open."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(None, 0)
        self._thread.join()
