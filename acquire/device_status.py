"""Per-device health for the status message: samples/s, rejects by reason with an example, faults.

The acquisition service passes every block and event it publishes to :meth:`DeviceHealth.add`
(under the node's lock); :meth:`DeviceHealth.snapshot` (any thread) gives the JSON-ready entry of
the device in the ``devices`` table of the acquisition's ``bridgeid.Status`` message::

    {"kind": "serial", "state": "ok" | "waiting" | "error", "error": null | "<why>",
     "samples": 1234, "rate_hz": 199.8, "gaps": 0, "faults": 1,
     "rejected": {"malformed": {"count": 12, "example": "'12.3x\\r\\n'", "channel": ""}},
     "last_fault": {"error": "...", "during": "open", "age_s": 3.2} | null}

A device is in error (shown at once by ``bridgeid live``)

* while it cannot be opened (a fault during ``open``: a missing port, a CAN interface that is
  not there) or has faulted and not come back: from the fault event until the ``gap`` event of
  its reopen;
* when it has rejected input for ``REJECT_ALARM_S`` (5 s) without a sample accepted since
  (every sample rejected): a burst of rejects among good samples is counted, not an error.
  Accepted samples reach the service a block at a time, so the window is at least two block
  durations (``2 * block_size / rate_hz``): a slow device's good samples held in its block
  for 10 s are not mistaken for none.

"warn": rejecting everything, not for that long yet; "waiting": nothing yet. Times are ``time.monotonic()`` of arrival at the service, so a
device clock far from the host's cannot hide or fake an alarm.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from pipeline.core.block import Event, SampleBlock

#: every sample rejected for this long (s) makes the device an error
REJECT_ALARM_S = 5.0
#: shortest window of a samples/s figure, s (samples arrive a block at a time)
RATE_WINDOW_S = 0.5
#: raw bytes shown of a reject's example
EXAMPLE_BYTES = 24
_TEXT = set(range(0x20, 0x7F)) | {0x09, 0x0A, 0x0D}


def show_raw(raw: bytes, limit: int = EXAMPLE_BYTES) -> str:
    """Raw input for a terminal: text as a quoted, escaped string (``'12.3x\\r\\n'``), anything
    else as hex (``'01 02 ff'``, no quotes); cut after ``limit`` bytes (``... +N B``)."""
    head, rest = raw[:limit], len(raw) - limit
    if raw and all(b in _TEXT for b in head):
        shown = repr(head.decode("ascii"))
    else:
        shown = head.hex(" ") if head else "(empty)"
    return shown + (f" ... +{rest} B" if rest > 0 else "")


def alarm_s(spec) -> float:  # type: ignore[no-untyped-def]
    """The every-sample-rejected window of a DeviceSpec, s (see the module docstring)."""
    return max(REJECT_ALARM_S, 2.0 * spec.block_size / spec.rate_hz)


@dataclass
class _Reject:
    count: int = 0
    example: str = ""
    channel: str = ""


@dataclass
class DeviceHealth:
    """Health of one device from what it produced (see the module docstring)."""

    kind: str
    alarm_s: float = REJECT_ALARM_S
    samples: int = 0
    gaps: int = 0
    faults: int = 0
    rejected: dict[str, _Reject] = field(default_factory=dict)
    last_fault: dict | None = None
    down_since: float | None = None  # monotonic time of an outage not yet over
    last_ok: float | None = None  # monotonic time of the last accepted sample
    rejecting_since: float | None = None  # first reject after the last accepted sample
    _rate_mark: tuple[float, int] | None = None
    _rate: float = 0.0
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, item: SampleBlock | Event, now: float | None = None) -> bool:
        """Take one item of this device; True when it may change the device's state at once
        (a fault, a reopen)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            if isinstance(item, SampleBlock):
                if item.n:
                    self.samples += item.n
                    self.last_ok, self.rejecting_since = now, None
                return False
            if item.kind == "rejected":
                reason = str(item.data.get("reason", "?"))
                rej = self.rejected.setdefault(reason, _Reject())
                rej.count += 1
                if not rej.example:  # the first one: later ones are in the log
                    rej.example, rej.channel = show_raw(item.raw), item.channel
                if self.rejecting_since is None:
                    self.rejecting_since = now
                return False
            if item.kind == "fault":
                self.faults += 1
                self.last_fault = {"error": str(item.data.get("error", "")),
                                   "during": str(item.data.get("during", "")), "at": now}
                self.down_since = now
                return True
            if item.kind == "gap":
                self.gaps += 1
                if item.data.get("reason") == "fault":  # the reopen that ends an outage
                    self.down_since = None
                    return True
            return False

    def alarm_at(self) -> float | None:
        """Monotonic time the every-sample-rejected rule fires, if it is pending."""
        with self._lock:
            if self.rejecting_since is None:
                return None
            return self.rejecting_since + self.alarm_s

    def _error(self, now: float) -> str | None:
        """Why the device is in error now, or None (under the lock)."""
        if self.down_since is not None and self.last_fault is not None:
            what = "cannot open" if self.last_fault["during"] == "open" else "down"
            return f"{what} for {now - self.down_since:.1f} s (see last fault)"
        if self.rejecting_since is not None and now - self.rejecting_since >= self.alarm_s:
            since = ("none accepted since the start" if self.last_ok is None else
                     f"the last accepted {now - self.last_ok:.1f} s ago")
            return f"every sample rejected for {now - self.rejecting_since:.1f} s ({since})"
        return None

    def snapshot(self, now: float | None = None) -> dict:
        """The device's entry of the status message; samples/s since the previous snapshot."""
        now = time.monotonic() if now is None else now
        with self._lock:
            t_prev, n_prev = self._rate_mark or (now, self.samples)
            if now - t_prev >= RATE_WINDOW_S or self._rate_mark is None:
                self._rate = (self.samples - n_prev) / (now - t_prev) if now > t_prev else 0.0
                self._rate_mark = (now, self.samples)
            rate = self._rate  # a status right after another keeps the rate of the last window
            err = self._error(now)
            fault = None if self.last_fault is None else {
                "error": self.last_fault["error"], "during": self.last_fault["during"],
                "age_s": round(now - self.last_fault["at"], 1)}
            state = ("error" if err else "warn" if self.rejecting_since is not None
                     else "ok" if self.samples else "waiting")
            return {
                "kind": self.kind, "error": err, "state": state,
                "samples": self.samples, "rate_hz": rate, "gaps": self.gaps,
                "faults": self.faults, "last_fault": fault,
                "rejected": {k: {"count": r.count, "example": r.example, "channel": r.channel}
                             for k, r in sorted(self.rejected.items())},
            }

    @property
    def delivered(self) -> bool:
        """True once a valid sample came."""
        return self.samples > 0


def no_data_reason(device: str, health: dict) -> str:
    """One line: why a device delivered nothing valid (from its snapshot)."""
    parts = []
    rej = health.get("rejected") or {}
    if rej:
        total = sum(r["count"] for r in rej.values())
        by_reason = ", ".join(f"{k} {r['count']}" for k, r in rej.items())
        reason, first = next(iter(rej.items()))
        parts.append(f"{total} rejected ({by_reason}; e.g. {reason} {first['example']})")
    if health.get("last_fault"):
        error = health["last_fault"]["error"].removeprefix(f"device {device!r}: ")
        parts.append(f"last fault: {error}")
    return (f"device {device!r} delivered no valid sample"
            + (": " + "; ".join(parts) if parts else ": nothing arrived"))
