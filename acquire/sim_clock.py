"""One clock for the simulated devices of a process: the simulated world starts at one instant.

Simulated devices replay pre-computed signals from sample 0 when they start. Devices opened one
after the other would each start their own sample 0 at a different moment, and their host
timestamps would then disagree by the start-up delay (hundreds of ms when a node encodes its
frames first) — an artificial time lag between channels that no real site has. The acquisition
service sets a common start a little in the future; each simulated device waits for it before
sending sample 0 and paces from it.
"""

from __future__ import annotations

import time

_epoch: float | None = None  # time.monotonic() of sample 0 for every simulated device


def set_epoch(monotonic_s: float | None) -> None:
    """Set (or clear, with None) the shared start of the simulated devices, time.monotonic() s."""
    global _epoch
    _epoch = monotonic_s


def start_time() -> float:
    """When sample 0 is due: the shared epoch if it is still ahead, else now (monotonic s)."""
    now = time.monotonic()
    return _epoch if _epoch is not None and _epoch > now else now
