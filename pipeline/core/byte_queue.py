"""A FIFO bounded in items and in bytes: the queues between Zenoh, the pipeline and the MCAP
writer hold messages of a few hundred bytes (one channel's block) or of megabytes (a frame of
thousands of channels); a bound in items alone would let 8192 frames of 20 MB queue up.

An item larger than the byte bound is still taken when the queue is empty (it is never stuck).
``put`` and ``get`` raise ``queue.Full`` / ``queue.Empty`` after their timeout, like
:class:`queue.Queue`; ``task_done`` / ``join`` work as there.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from typing import Any


class ByteBoundedQueue:
    """FIFO of at most ``maxsize`` items and ``max_bytes`` bytes (sizes given to ``put``)."""

    def __init__(self, maxsize: int, max_bytes: int) -> None:
        self.maxsize = int(maxsize)
        self.max_bytes = int(max_bytes)
        self._items: deque[tuple[Any, int]] = deque()
        self._bytes = 0
        self._unfinished = 0
        self._lock = threading.Lock()
        self._not_empty = threading.Condition(self._lock)
        self._not_full = threading.Condition(self._lock)
        self._all_done = threading.Condition(self._lock)

    def _full(self, size: int) -> bool:
        return bool(self._items) and (len(self._items) >= self.maxsize
                                      or self._bytes + size > self.max_bytes)

    def put(self, item: Any, size: int = 0, timeout: float | None = None) -> None:
        """Append ``item`` of ``size`` bytes; waits while full (``queue.Full`` after timeout)."""
        with self._not_full:
            end = None if timeout is None else time.monotonic() + timeout
            while self._full(size):
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    raise queue.Full
                self._not_full.wait(left)
            self._items.append((item, size))
            self._bytes += size
            self._unfinished += 1
            self._not_empty.notify()

    def get(self, timeout: float | None = None) -> Any:
        """The oldest item; waits while empty (``queue.Empty`` after timeout)."""
        with self._not_empty:
            end = None if timeout is None else time.monotonic() + timeout
            while not self._items:
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    raise queue.Empty
                self._not_empty.wait(left)
            item, size = self._items.popleft()
            self._bytes -= size
            self._not_full.notify_all()  # a small item may fit where a big one did not
            return item

    def task_done(self) -> None:
        with self._all_done:
            self._unfinished -= 1
            if self._unfinished <= 0:
                self._all_done.notify_all()

    def join(self) -> None:
        """Wait until every item put has been taken and marked done."""
        with self._all_done:
            while self._unfinished:
                self._all_done.wait()

    def qsize(self) -> int:
        return len(self._items)

    @property
    def queued_bytes(self) -> int:
        return self._bytes
