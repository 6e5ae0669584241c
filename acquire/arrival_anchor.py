"""Where a device's time axis lies on the host clock, from the arrival times of its reads.

A device's samples carry a time on the device's own axis ``d`` (ns from its first sample): the
sample index times the declared period for a device without a clock, or its clock's reading.
A read that delivers samples up to ``d`` arrives at host time ``a``, never before the sample
was taken: ``a ≥ T + d · h``, where ``T`` is the host time of the device's first sample and
``h`` the host seconds per device second (1 for a real device; ``1 / pace`` for a simulated one
paced faster than real time). Every read is an upper bound ``T ≤ a − d · h``, and the best
estimate is the least of them: the read that came soonest after its last sample was taken.

Anchoring on the first read alone (as before) put that read's own latency into every time
stamp of the run: 0.4–1.8 ms in the streamed demo, where the host reads a paced pty among
other threads, and up to the latency timer of a USB-serial bridge (16 ms by default on FTDI
chips) on a field laptop. Against another device's time base that is a time lag the closed
loop then finds (``time_lag``, or the same misfit read as ``speed_profile``).

So the adapter holds its first samples for :data:`ANCHOR_SPAN_S` of host time after the first
read, offering each read here; then ``T`` is fixed (stamps must not move once published) and
the held samples go out stamped ``T + d``. A run shorter than that (a close, a fault) releases
them with the estimate so far: nothing is lost. A device whose clock runs fast by ε against its
declared rate makes the later reads' bounds early by up to ε × the span: 25 µs at 100 ppm.
"""

from __future__ import annotations

import math

#: host seconds after the first read over which reads are offered before the anchor is fixed
ANCHOR_SPAN_S = 0.25


class ArrivalAnchor:
    """The least ``a − d · h`` over the reads of :data:`ANCHOR_SPAN_S` (see the module).

    host_per_device: ``h``, host seconds per device second (0: the device sends as fast as the
    host takes it, so arrivals say nothing of sample times and the first read fixes ``T``).
    """

    def __init__(self, host_per_device: float = 1.0, span_s: float = ANCHOR_SPAN_S) -> None:
        if not (host_per_device >= 0 and math.isfinite(host_per_device)):
            raise ValueError(f"host_per_device must be finite and >= 0, got {host_per_device}")
        self.host_per_device = float(host_per_device)
        self.span_ns = round(span_s * 1e9) if host_per_device > 0 else 0
        self.reset()

    def reset(self) -> None:
        """Forget every read (after a reconnect the device's axis starts afresh)."""
        self.host_ns: int | None = None  # T, the host time of device time 0, ns
        self.first_arrival_ns: int | None = None
        self.reads = 0
        self.best_read: tuple[int, int] | None = None  # (d, a) of the bound that holds
        self.fixed = False

    def offer(self, device_ns: int, arrival_ns: int) -> None:
        """A read whose last sample is at ``device_ns`` on the device's axis arrived at
        ``arrival_ns`` (host, ns). Ignored once the anchor is fixed."""
        if self.fixed:
            return
        bound = int(arrival_ns) - round(device_ns * self.host_per_device)
        if self.host_ns is None or bound < self.host_ns:
            self.host_ns, self.best_read = bound, (int(device_ns), int(arrival_ns))
        if self.first_arrival_ns is None:
            self.first_arrival_ns = int(arrival_ns)
        self.reads += 1
        self.settle(arrival_ns)

    def settle(self, now_ns: int) -> bool:
        """Fix the anchor if its span has passed by host time ``now_ns``; True once fixed."""
        if not self.fixed and self.first_arrival_ns is not None:
            self.fixed = now_ns - self.first_arrival_ns >= self.span_ns
        return self.fixed

    def fix(self) -> None:
        """Fix the anchor now, on the reads so far (the device is closing)."""
        self.fixed = self.host_ns is not None

    def describe(self) -> dict:
        """The clock_map's account of the anchor: the read it rests on and how many it saw."""
        assert self.best_read is not None
        d, a = self.best_read
        return {"device_ns": d, "arrival_ns": a, "reads": self.reads}
