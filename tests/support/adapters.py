"""Helpers for the acquisition tests: collect an adapter's output, check for leaked resources."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from acquire.adapter import Adapter
from pipeline.core.block import Event, SampleBlock


@dataclass
class Collected:
    """What an adapter produced, split by type."""

    blocks: list[SampleBlock] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)

    def add(self, items: list) -> None:
        for it in items:
            (self.blocks if isinstance(it, SampleBlock) else self.events).append(it)

    def channel(self, name: str) -> list[SampleBlock]:
        return [b for b in self.blocks if b.channel == name]

    def values(self, name: str) -> np.ndarray:
        bl = self.channel(name)
        return np.concatenate([b.values for b in bl]) if bl else np.zeros(0)

    def kind(self, kind: str) -> list[Event]:
        return [e for e in self.events if e.kind == kind]


def collect(adapter: Adapter, n_items: int, timeout: float = 10.0,
            out: Collected | None = None) -> Collected:
    """Poll until samples_ok + rejected >= n_items (or timeout), then close and drain."""
    out = out or Collected()
    deadline = time.monotonic() + timeout
    st = adapter.stats
    while st.samples_ok + st.rejected_total < n_items and time.monotonic() < deadline:
        out.add(adapter.poll(0.05))
    adapter.close()
    out.add(adapter.drain())
    return out


def _fds() -> set[str]:
    return set(os.listdir("/proc/self/fd"))


@contextmanager
def no_leaks(timeout: float = 5.0) -> Iterator[None]:
    """Fail if threads or file descriptors opened inside the block are still there after it."""
    threads = set(threading.enumerate())
    fds = _fds()
    yield
    deadline = time.monotonic() + timeout
    while True:
        extra_t = [t for t in threading.enumerate() if t not in threads and t.is_alive()]
        extra_fd = _fds() - fds
        # an fd can be listed by the listing itself; check it still exists
        extra_fd = {fd for fd in extra_fd if os.path.exists(f"/proc/self/fd/{fd}")}
        if not extra_t and not extra_fd:
            return
        if time.monotonic() > deadline:
            links = {fd: os.readlink(f"/proc/self/fd/{fd}") for fd in extra_fd
                     if os.path.exists(f"/proc/self/fd/{fd}")}
            raise AssertionError(f"leaked threads {extra_t} / fds {links}")
        time.sleep(0.01)  # polling for teardown of threads that were already told to stop
