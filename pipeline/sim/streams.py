"""Signals for the simulated devices: a series of passages over a site, as device channels.

The site's vehicles cross ``passages`` times, ``interval`` s apart; the response channels come
from :func:`~pipeline.sim.scenario.simulate_site`, and every axle-detector channel
(``axle:<name>``) gets the detector number at the sample where an axle crosses it (−1 elsewhere),
which is how the simulated CAN node sends axle hits.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from pipeline.core.site.config import SiteConfig, Vehicle
from pipeline.sim.scenario import Recording, SimulationOptions, simulate_site
from pipeline.sim.tracks import AxleTrack


@dataclass(frozen=True)
class PassageSeries:
    """Signals for the devices (channel → SI values at the simulation rate) and the truth."""

    signals: dict[str, np.ndarray]
    rate_hz: float
    vehicles: list[Vehicle]
    recording: Recording


def repeated_vehicles(site: SiteConfig, passages: int, interval: float) -> list[Vehicle]:
    """The site's vehicles, repeated ``passages`` times ``interval`` s apart (new ids)."""
    out = []
    for k in range(passages):
        for v in site.vehicles:
            axles = tuple(replace(a, id=f"{a.id}.{k + 1}") for a in v.axles)
            out.append(replace(v, id=f"{v.id}.{k + 1}", entry_time=v.entry_time + k * interval,
                               axles=axles))
    return out


def passage_series(site: SiteConfig, opts: SimulationOptions | None = None) -> PassageSeries:
    """Simulate the series and build every device channel the site's devices ask for."""
    opts = opts or site.simulation
    vehicles = repeated_vehicles(site, opts.passages, opts.interval)
    rec = simulate_site(site, opts, vehicles=vehicles)
    signals = dict(rec.channels)
    detector_channels = [ch.name for dev in site.devices for ch in dev.channels
                         if ch.name.startswith("axle:")]
    for name in detector_channels:
        hits = np.full(len(rec.t), -1.0)
        for v in vehicles:
            for a in v.axles:
                for d in site.axle_detectors:
                    t_hit = v.entry_time + (d.x + a.offset) / v.speed
                    # The sample nearest the arrival: a detector timestamps its edge on the
                    # DAQ's clock, unbiased within ±Δt/2 (σ Δt/√12). "The first sample at or
                    # after" would be late by Δt/2 on average, and by a whole sample when the
                    # arrival falls on the grid and rounding puts it a hair after a sample.
                    i = int(np.rint((t_hit - rec.t[0]) * rec.rate_hz))
                    if 0 <= i < len(hits):
                        hits[i] = float(d.id)
        signals[name] = hits
    return PassageSeries(signals, rec.rate_hz, vehicles, rec)


def axle_hit_flags(t: np.ndarray, tracks: list[AxleTrack], detector_x: float,
                   contact: float = 0.3) -> np.ndarray:
    """A detector's ``h:`` column on the grid t (s): 1 from the first sample at or after an
    axle reaches ``detector_x`` (m) while the axle is within ``contact`` m past it (at least
    that one sample: the trigger), 0 elsewhere: a leading edge at the first sample at or after the
    arrival (the file reader takes Δt/2 off it). tracks: the axles' simulated positions s(t), m."""
    flags = np.zeros(len(t))
    for tr in tracks:
        if not tr.vehicle:
            continue  # a pulse, not an axle
        reached = np.flatnonzero(tr.s >= detector_x)
        if reached.size == 0:
            continue
        i0 = int(reached[0])
        past = np.flatnonzero(tr.s >= detector_x + contact)
        i1 = max(i0 + 1, int(past[0]) if past.size else len(t))
        flags[i0:i1] = 1.0
    return flags
