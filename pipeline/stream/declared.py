"""Declared against measured in the streaming pipeline: what the axle detectors saw.

:meth:`PassagePipeline.passage_site <pipeline.stream.identifier.PassagePipeline.passage_site>`
replaces a declared vehicle's speed and entry time with those its axle detectors measured before
the passage is identified, so the identification itself never sees the declared values. Here
the two are compared, as ``pipeline/identification/findings.py`` compares a measured track with the
site file: a discrepancy beyond ``K_SIGMA`` standard uncertainties of the measured value and
beyond ``DECLARED_REL`` of the declared one is a finding.

- ``speed``: the vehicle event's speed (m/s) against the declared one; σ from the hits' timing
  (PassagePipeline.speed_uncertainty).
- ``axle_offset``: each axle's measured distance behind the first (the event's ``axle_offsets``,
  m) against its declared ``offset``; σ² = (v·σ_Δt)² + (offset·σ_v/v)², with the delay between
  two axles' hits averaged over the n_d detectors, σ_Δt = √2·σ_t/√n_d and σ_t = Δt/√12 (each
  hit timed to the nearest sample).
- ``axle_count``: the event's ``n_axles`` against the number of declared axles.

The entry time is not compared: a site file's ``entry_time`` is counted from the start of its
record (the first passage of a series), which a stream of passages does not have.
"""

from __future__ import annotations

import math

from pipeline.core.block import Event
from pipeline.core.site.config import Vehicle
from pipeline.identification.findings import DECLARED_REL, K_SIGMA, Finding


def match_vehicle_events(declared: tuple[Vehicle, ...], events: list[Event]) -> dict[str, Event]:
    """Declared vehicle id → its vehicle event. Events name vehicles by the tracker's count, not
    the site's ids: by id where the ids agree, else in order of arrival (declared entry_time
    against the event's entry_time_ns)."""
    by_id = {e.data.get("vehicle"): e for e in events}
    if any(v.id in by_id for v in declared):
        return {v.id: by_id[v.id] for v in declared if v.id in by_id}
    ordered = sorted(declared, key=lambda v: v.entry_time)
    return {v.id: e for v, e in zip(ordered, sorted(
        events, key=lambda e: int(e.data["entry_time_ns"])))}


def _significant(declared: float, measured: float, std: float) -> bool:
    diff = abs(measured - declared)
    return diff > K_SIGMA * std and diff > DECLARED_REL * max(abs(declared), 1e-12)


def detector_findings(declared: tuple[Vehicle, ...], matched: dict[str, Event],
                      speed_rel_std: float, rate_hz: float, n_detectors: int) -> list[Finding]:
    """Findings for every declared vehicle with a matched event (see the module docstring).
    speed_rel_std: the measured speed's relative standard uncertainty; rate_hz: the sample rate
    the hits were timed on, Hz; n_detectors: how many detectors timed each axle."""
    out: list[Finding] = []
    sigma_dt = math.sqrt(2.0) / (rate_hz * math.sqrt(12.0)) / math.sqrt(max(1, n_detectors))
    for v in declared:
        ev = matched.get(v.id)
        if ev is None:
            continue
        speed = float(ev.data["speed"])
        s_speed = speed * speed_rel_std
        if _significant(v.speed, speed, s_speed):
            out.append(Finding(
                "speed", v.id, v.speed, speed, s_speed, "m/s",
                f"vehicle {v.id}: speed {speed:.3f} ± {s_speed:.2g} m/s (axle detectors), "
                f"declared {v.speed:g} m/s"))
        n_axles = ev.data.get("n_axles")
        if n_axles is not None and n_axles != len(v.axles):
            out.append(Finding(
                "axle_count", v.id, float(len(v.axles)), float(n_axles), 0.0, "1",
                f"vehicle {v.id}: {n_axles} axles counted by the axle detectors, "
                f"{len(v.axles)} declared"))
            continue  # offsets of a different axle list are not comparable
        for a, measured in zip(v.axles[1:], (ev.data.get("axle_offsets") or [])[1:]):
            std = math.hypot(speed * sigma_dt, measured * speed_rel_std)
            if _significant(a.offset, measured, std):
                out.append(Finding(
                    "axle_offset", a.id, a.offset, float(measured), std, "m",
                    f"axle {a.id}: {measured:.3f} ± {std:.2g} m behind the first axle (axle "
                    f"detectors), declared {a.offset:g} m"))
    return out
