"""Fixed-capacity multi-channel ring buffer of float64 samples (bounded memory for quiet windows)."""

from __future__ import annotations

import numpy as np


class RingBuffer:
    """The last ``capacity`` samples of ``n_channels`` channels, oldest first on read.

    ``total`` counts every sample ever pushed, so ``total - len(self)`` is the absolute index of
    the oldest sample held.
    """

    def __init__(self, n_channels: int, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"ring capacity must be >= 1, got {capacity}")
        self._buf = np.zeros((n_channels, capacity))
        self._cap = capacity
        self._head = 0  # next write position
        self._len = 0
        self.total = 0

    def __len__(self) -> int:
        return self._len

    @property
    def capacity(self) -> int:
        return self._cap

    @property
    def nbytes(self) -> int:
        return int(self._buf.nbytes)

    def push(self, x: np.ndarray) -> None:
        """Append samples ``x`` of shape (n_channels, n)."""
        n = x.shape[1]
        self.total += n
        if n >= self._cap:
            self._buf[:, :] = x[:, n - self._cap:]
            self._head = 0
            self._len = self._cap
            return
        head = self._head
        if head + n <= self._cap:
            self._buf[:, head:head + n] = x  # the common case: one copy, no slicing of x
        else:
            first = self._cap - head
            self._buf[:, head:] = x[:, :first]
            self._buf[:, : n - first] = x[:, first:]
        self._head = (self._head + n) % self._cap
        self._len = min(self._cap, self._len + n)

    def last(self, k: int) -> np.ndarray:
        """A C-contiguous copy of the newest ``k`` samples, shape (n_channels, k), oldest first."""
        if k > self._len:
            raise ValueError(f"ring holds {self._len} samples, {k} requested")
        start = (self._head - k) % self._cap
        if start + k <= self._cap:
            return self._buf[:, start:start + k].copy()
        return np.concatenate((self._buf[:, start:], self._buf[:, : (start + k) - self._cap]), axis=1)

    def copy_range(self, first: int, stop: int, out: np.ndarray | None = None) -> np.ndarray:
        """Samples of absolute indices ``first … stop − 1`` (all still held) as a C-contiguous
        (n_channels, stop − first) array, written into ``out`` when given."""
        k = stop - first
        oldest = self.total - self._len
        if first < oldest or stop > self.total or k < 0:
            raise ValueError(f"ring holds samples {oldest}..{self.total - 1}, "
                             f"{first}..{stop - 1} requested")
        if out is None:
            out = np.empty((self._buf.shape[0], k))
        start = (self._head - (self.total - first)) % self._cap
        part = min(k, self._cap - start)
        out[:, :part] = self._buf[:, start:start + part]
        if part < k:
            out[:, part:] = self._buf[:, : k - part]
        return out

    def view_range(self, first: int, stop: int) -> np.ndarray | None:
        """A read-only view of the samples of absolute indices ``first … stop − 1`` when they
        lie in one piece of the buffer (no wrap), else None (use :meth:`copy_range`)."""
        k = stop - first
        if first < self.total - self._len or stop > self.total or k < 0:
            raise ValueError(f"ring holds samples {self.total - self._len}..{self.total - 1}, "
                             f"{first}..{stop - 1} requested")
        start = (self._head - (self.total - first)) % self._cap
        if start + k > self._cap:
            return None
        view = self._buf[:, start:start + k]
        view.flags.writeable = False
        return view

    def clear(self) -> None:
        self._head = 0
        self._len = 0
