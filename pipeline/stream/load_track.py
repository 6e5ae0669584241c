"""The declared axle loads on the bridge over time, from the vehicle events: what the live view
plots as the load and its running integral where no force is measured.

A vehicle event (``data``: ``vehicle``, ``speed`` in m/s, ``entry_time_ns`` of the front axle at
x = 0) puts each declared axle a (load P_a in N, offset o_a in m behind the front axle) on the
bridge of length L from ``t_e + o_a/v`` to ``t_e + (o_a + L)/v``. Then

    F(t)      = Σ_a P_a · [axle a on the bridge at t]                        (N)
    ∫F dt (t) = Σ_a P_a · clip(t − t_e − o_a/v, 0, L/v)    since the entry    (N s)

(exact for the moving-load model of docs/method.md §2; the lateral factor is not applied: these
are the truck's loads). Only the vehicles of recent events are kept.

Vehicle events name vehicles by the tracker's count (``V1``, ``V2``, ...), not the site's ids:
as the streaming identifier does, an event is matched by id where the ids agree, else to the
declared vehicles in order of arrival within one group of crossings (an event that enters more
than a crossing time after the previous one starts a new group).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from pipeline.core.block import Event
from pipeline.core.site.config import SiteConfig

KEEP_VEHICLES = 16


@dataclass(frozen=True)
class LoadAt:
    """F (N) on the bridge at one time, and ∫F dt (N s) since the latest vehicle's entry."""

    force: float
    integral: float


@dataclass(frozen=True)
class _Crossing:
    entry_ns: int
    speed: float  # m/s
    axles: tuple[tuple[float, float], ...]  # (load N, offset m)


class LoadTrack:
    """Declared loads of the vehicles announced by vehicle events: ``add(event)``, ``at(t_ns)``."""

    def __init__(self, site: SiteConfig) -> None:
        self.length = site.structure.length
        declared = sorted(site.vehicles, key=lambda v: v.entry_time)
        self._axles = {v.id: tuple((a.load, a.offset) for a in v.axles) for v in declared}
        self._order = [v.id for v in declared]
        self._longest = max((v.length for v in declared), default=0.0)
        self._crossings: deque[_Crossing] = deque(maxlen=KEEP_VEHICLES)
        self._in_group = 0  # events matched by order in the current group

    def add(self, event: Event) -> bool:
        """Take a vehicle event (matched to a declared vehicle); False (ignored) for any other
        event, or when the site declares no vehicle."""
        data = event.data
        if event.kind != "vehicle" or not self._order:
            return False
        try:
            entry, speed = int(data["entry_time_ns"]), float(data["speed"])
        except (KeyError, TypeError, ValueError):
            return False
        if not speed > 0:
            return False
        axles = self._axles.get(data.get("vehicle"))
        if axles is None:
            last = self._crossings[-1] if self._crossings else None
            crossing_ns = (self.length + self._longest) / speed * 1e9
            if last is None or entry - last.entry_ns > crossing_ns:
                self._in_group = 0
            axles = self._axles[self._order[self._in_group % len(self._order)]]
            self._in_group += 1
        self._crossings.append(_Crossing(entry, speed, axles))
        return True

    def at(self, t_ns: int) -> LoadAt | None:
        """F and ∫F dt at ``t_ns``; None before any vehicle event. The integral is that of the
        latest vehicle entered by ``t_ns`` (it restarts with each crossing)."""
        entered = [c for c in self._crossings if c.entry_ns <= t_ns]
        if not entered:
            return None
        force = 0.0
        for c in entered:
            dt = (t_ns - c.entry_ns) * 1e-9
            force += sum(p for p, o in c.axles if 0.0 <= c.speed * dt - o <= self.length)
        last = entered[-1]
        dt = (t_ns - last.entry_ns) * 1e-9
        on = self.length / last.speed
        integral = sum(p * min(max(dt - o / last.speed, 0.0), on) for p, o in last.axles)
        return LoadAt(force, integral)
