"""Sample-grid arithmetic shared by the streaming stages: index <-> integer-nanosecond time.

Sample ``i`` of a uniformly sampled record starting at ``t0_ns`` with rate ``rate_hz`` lies at
``t0_ns + round(i * 1e9 / rate_hz)`` ns. Every stage uses these two functions, so a window given in
nanoseconds selects the same samples wherever it is evaluated (streaming or batch).
"""

from __future__ import annotations

import math


def sample_time_ns(t0_ns: int, rate_hz: float, i: int) -> int:
    """Time of sample ``i`` in integer ns (exact integer arithmetic when 1e9/rate is integral)."""
    step = 1e9 / rate_hz
    if step.is_integer():
        return int(t0_ns) + int(i) * int(step)
    return int(t0_ns) + round(int(i) * 1e9 / rate_hz)


def index_at_or_after(t0_ns: int, rate_hz: float, t_ns: int) -> int:
    """Smallest sample index whose time (``sample_time_ns``) is >= ``t_ns`` (may be negative)."""
    k = math.ceil((int(t_ns) - int(t0_ns)) * rate_hz / 1e9)
    # The float estimate can be one off either way; settle it on the exact grid.
    while sample_time_ns(t0_ns, rate_hz, k - 1) >= t_ns:
        k -= 1
    while sample_time_ns(t0_ns, rate_hz, k) < t_ns:
        k += 1
    return k


def index_at_or_before(t0_ns: int, rate_hz: float, t_ns: int) -> int:
    """Largest sample index whose time is <= ``t_ns``."""
    k = index_at_or_after(t0_ns, rate_hz, t_ns)
    return k if sample_time_ns(t0_ns, rate_hz, k) == t_ns else k - 1


def n_samples(seconds: float, rate_hz: float, minimum: int = 1) -> int:
    """A duration in s as a whole number of samples (rounded up, at least ``minimum``)."""
    # The 1e-9 guard keeps e.g. 0.05 s * 1000 Hz = 50.000000000000007 at 50 samples.
    return max(minimum, math.ceil(seconds * rate_hz - 1e-9))
