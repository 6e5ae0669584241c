"""What every simulated device shares: a sender thread, its stop, and a raw pty.

A simulated device (serial sensor on a pty, CAN node on a virtual bus, slcan adapter on a pty)
sends pre-computed data from one thread until it is done or closed. :class:`SimulatedDevice`
holds that life cycle — ``start()`` once, ``wait_done()``, ``close()`` idempotent, a context
manager — so each device writes only its ``_run`` (the sending) and ``_release`` (its
resources). :func:`open_raw_pty` makes the pty pair the real adapter opens by path.
"""

from __future__ import annotations

import os
import threading
import tty
from typing import Self

from acquire import sim_clock
from pipeline.core.errors import ConfigError


def open_raw_pty() -> tuple[int, int, str]:
    """A pty pair in raw mode: (master fd, non-blocking; slave fd; slave path).

    Raw before the adapter opens the slave: no echo and no CR/LF translation of what the device
    writes.
    """
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


def require_signals(spec, signals) -> dict:  # type: ignore[no-untyped-def]
    """The signals (channel → SI array) of a simulated device spec's channels; ConfigError
    naming the device and the channels without one."""
    missing = [ch.name for ch in spec.channels if ch.name not in signals]
    if missing:
        raise ConfigError(f"device {spec.id!r}: no signal given for channel(s) {missing}")
    return dict(signals)


def close_fds(*fds: int) -> None:
    """Close file descriptors, ignoring those already closed."""
    for fd in fds:
        try:
            os.close(fd)
        except OSError:
            pass


class SimulatedDevice:
    """Life cycle of a simulated device's sender thread (subclasses set ``thread_name``, call
    :meth:`_init_device` and implement ``_run`` and ``_release``).

    ``done`` is set when everything was sent or the device was closed; ``error`` holds an
    unexpected error of the sender.
    """

    thread_name = "sim-device"

    def _init_device(self) -> None:
        self.done = threading.Event()
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False

    def start(self) -> Self:
        """Start the sender thread (idempotent; not after close)."""
        if self._thread is None and not self._closed:
            self._thread = threading.Thread(target=self._run, name=self.thread_name, daemon=True)
            self._thread.start()
        return self

    def wait_done(self, timeout: float) -> bool:
        """Wait until everything was sent (or the device closed); True if it was."""
        return self.done.wait(timeout)

    def close(self) -> None:
        """Stop sending, then release the device (the adapter sees it unplugged). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._release()
        self.done.set()

    def _wait_for_start(self) -> float | None:
        """Wait for the shared start of the simulated world (acquire/sim_clock.py: a barrier
        across the devices, then the start time). Its monotonic time, or None if closed."""
        return sim_clock.wait_start(self._stop)

    def _run(self) -> None:
        raise NotImplementedError

    def _release(self) -> None:
        """Free what the device holds (pty, bus); called once by close()."""

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
