"""Is an event fit to feed the passage detector? Limits on what arrives from the bus.

An event comes from any node that can publish on the site's keys, so it is checked before it can
open or time a passage: times are integers of ns within ``EVENT_SLACK_NS`` of the data clock (the
end of the latest block; before any block, within ±2⁶² ns of the epoch), and a vehicle event
has an integer ``entry_time_ns`` under the same rule and a ``speed`` in m/s with
0 < speed ≤ ``MAX_SPEED_MS`` (and, when given, ``n_axles`` axle_offsets in [0,
``MAX_AXLE_OFFSET_M``] m). An event that fails is rejected, counted and logged with the reason
by the caller; it never reaches the detector (one with ``time_ns = 10⁴⁰`` froze the pipeline's
main loop, one without ``entry_time_ns`` raised KeyError).
"""

from __future__ import annotations

import math

from pipeline.core.block import Event

__all__ = ["EVENT_SLACK_NS", "MAX_AXLE_OFFSET_M", "MAX_SPEED_MS", "event_problem"]

MAX_SPEED_MS = 100.0  # 360 km/h: no road or rail vehicle on a bridge under test is faster
MAX_AXLE_OFFSET_M = 100.0  # m behind the first axle: longer than any road train
EVENT_SLACK_NS = 3600 * 10**9  # an hour from the data clock: not an event of this stream
_ABS_LIMIT_NS = 2**62  # the year 2116


def _time_problem(name: str, value, clock_ns: int | None) -> str | None:
    if isinstance(value, bool) or not isinstance(value, int):
        return f"{name} must be an integer number of ns, got {value!r}"
    if abs(value) > _ABS_LIMIT_NS:
        return f"{name} = {value} ns is out of range"
    if clock_ns is not None and abs(value - clock_ns) > EVENT_SLACK_NS:
        return (f"{name} is {(value - clock_ns) / 1e9:+.3g} s from the data clock (more than "
                f"{EVENT_SLACK_NS / 1e9:g} s)")
    return None


def event_problem(event: Event, clock_ns: int | None) -> str | None:
    """Why ``event`` must not feed the detector, or None when it may (see module doc)."""
    problem = _time_problem("time_ns", event.time_ns, clock_ns)
    if problem or event.kind != "vehicle":
        return problem
    data = event.data if isinstance(event.data, dict) else {}
    if "entry_time_ns" not in data:
        return "a vehicle event needs entry_time_ns"
    problem = _time_problem("entry_time_ns", data["entry_time_ns"], clock_ns)
    if problem:
        return problem
    speed = data.get("speed")
    if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not math.isfinite(
            speed) or not 0 < speed <= MAX_SPEED_MS:
        return f"speed must be a number of m/s in (0, {MAX_SPEED_MS:g}], got {speed!r}"
    n_axles = data.get("n_axles")
    if n_axles is not None and (isinstance(n_axles, bool) or not isinstance(n_axles, int)
                                or not 1 <= n_axles <= 100):
        return f"n_axles must be an integer in [1, 100], got {n_axles!r}"
    offsets = data.get("axle_offsets")
    if offsets is not None and not (
            isinstance(offsets, list) and len(offsets) == (n_axles or len(offsets))
            and all(isinstance(o, (int, float)) and not isinstance(o, bool) and math.isfinite(o)
                    and 0 <= o <= MAX_AXLE_OFFSET_M for o in offsets)):
        return (f"axle_offsets must be a list of n_axles = {n_axles} numbers of m in "
                f"[0, {MAX_AXLE_OFFSET_M:g}], got {offsets!r}")
    return None
