"""One clock for the simulated devices of a process: the simulated world starts at one instant.

Simulated devices replay pre-computed signals from sample 0 when they start. Devices opened one
after the other would each start their own sample 0 at a different moment, and their host
timestamps would then disagree by the start-up delay — an artificial time lag between channels
that no real site has. It grows with the record: a CAN node encodes every frame of its record
when it opens, which for a 30-minute soak took long enough that its data started 18.9 s after the
serial sensor's.

So the start is a barrier: the acquisition service announces how many simulated devices it
opens (:func:`expect`); each device, once open and encoded, calls :func:`wait_start`; when the
last one is ready the epoch is set ``margin_s`` ahead and every device sends its sample 0 then.
A device that never comes does not hold the others beyond ``timeout_s``. A device opened after
the epoch (re-plugged after a fault) starts at once. Without :func:`expect` (a device on its own,
in a test) :func:`wait_start` returns at once.
"""

from __future__ import annotations

import logging
import threading
import time

log = logging.getLogger(__name__)

_cond = threading.Condition()
_epoch: float | None = None  # time.monotonic() of sample 0 for every simulated device
_expected = 0  # devices announced by expect(); 0 = no barrier
_ready = 0
_deadline = 0.0
_margin = 0.2


def expect(n: int, *, margin_s: float = 0.2, timeout_s: float = 120.0) -> None:
    """``n`` simulated devices are about to open: their common start is set once all are ready
    (``margin_s`` later), or ``timeout_s`` from now at the latest."""
    global _epoch, _expected, _ready, _deadline, _margin
    with _cond:
        _epoch, _expected, _ready = None, int(n), 0
        _deadline = time.monotonic() + timeout_s
        _margin = margin_s
        _cond.notify_all()


def wait_start(stop: threading.Event) -> float | None:
    """Called by a device ready to send: wait for the common start (see the module docstring).

    Returns the start (monotonic s; now when there is no barrier or it has passed), or None if
    ``stop`` was set meanwhile.
    """
    global _epoch, _ready
    with _cond:
        if _expected and _epoch is None:
            _ready += 1
            if _ready >= _expected:
                _epoch = time.monotonic() + _margin
                _cond.notify_all()
        while _expected and _epoch is None:
            if stop.is_set():
                return None
            remaining = _deadline - time.monotonic()
            if remaining <= 0:
                log.warning("simulated devices: %d of %d ready after the timeout; starting",
                            _ready, _expected)
                _epoch = time.monotonic()
                _cond.notify_all()
                break
            _cond.wait(min(remaining, 0.1))  # re-check stop: close() must not wait for others
        now = time.monotonic()
        t_start = _epoch if _epoch is not None and _epoch > now else now
    if stop.wait(max(0.0, t_start - time.monotonic())):  # the start time, not a sync sleep
        return None
    return t_start

