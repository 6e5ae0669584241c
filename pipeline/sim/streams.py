"""Signals for the simulated devices: a series of passages over a site, as device channels.

The site's vehicles cross ``passages`` times, ``interval`` s apart; the response channels come
from :func:`~pipeline.sim.scenario.simulate_site`, and every axle-detector channel
(``axle:<name>``) gets the detector number at the sample a hit is stamped on (−1 elsewhere), by
the detector's ``fires`` convention (:func:`hit_sample`), which is how the simulated CAN node
sends axle hits.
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
                    t_hit = v.time_at(d.x + a.offset)
                    i = hit_sample((t_hit - rec.t[0]) * rec.rate_hz, d.fires)
                    if 0 <= i < len(hits):
                        hits[i] = float(d.id)
        signals[name] = hits
    return PassageSeries(signals, rec.rate_hz, vehicles, rec)


# An arrival within this share of a sample after a grid point is on it: the arrival computed as
# entry + x/v carries rounding, and "at or after" must not turn it into the next sample.
_ON_GRID = 1e-6


def hit_sample(k: float, fires: str = "at_or_after") -> int:
    """The sample index a detector stamps a hit on, for an arrival at fractional sample index
    k: the first sample at or after it (``"at_or_after"``) or the nearest (``"nearest"``)."""
    if fires == "nearest":
        return int(np.rint(k))
    return int(np.ceil(k - _ON_GRID))


def axle_hit_flags(t: np.ndarray, tracks: list[AxleTrack], detector_x: float,
                   contact: float = 0.3, fires: str = "at_or_after") -> np.ndarray:
    """A detector's ``h:`` column on the grid t (s): 1 from the sample a hit is stamped on
    (:func:`hit_sample`, the arrival interpolated between samples) while the axle is within
    ``contact`` m past ``detector_x`` (m; at least that one sample: the trigger), 0 elsewhere
    (the file reader undoes the convention, ``pipeline.identification.axle_hits``).
    tracks: the axles' simulated positions s(t), m."""
    flags = np.zeros(len(t))
    for tr in tracks:
        if not tr.vehicle:
            continue  # a pulse, not an axle
        reached = np.flatnonzero(tr.s >= detector_x)
        if reached.size == 0:
            continue
        i0 = int(reached[0])
        if i0 > 0:
            # the arrival between samples i0 − 1 and i0, as a fractional index
            s0, s1 = tr.s[i0 - 1], tr.s[i0]
            i0 = hit_sample(i0 - 1 + (detector_x - s0) / (s1 - s0), fires)
        past = np.flatnonzero(tr.s >= detector_x + contact)
        i1 = max(i0 + 1, int(past[0]) if past.size else len(t))
        flags[i0:i1] = 1.0
    return flags


def hit_columns(site: SiteConfig, rec: Recording) -> tuple[dict[str, np.ndarray], list[str]]:
    """The ``h:<id>`` column of every ``[[axle_detectors]]`` detector for a simulated record
    (by the detector's ``fires``), and a note for each one left out because an axle reached it
    before the record starts or after it ends."""
    cols, notes = {}, []
    n_axles = sum(1 for tr in rec.tracks if tr.vehicle)
    for d in site.axle_detectors:
        flags = axle_hit_flags(rec.t, rec.tracks, d.x, fires=d.fires)
        on = flags != 0
        n = int(np.count_nonzero(on[1:] & ~on[:-1]))
        if on[0] or n != n_axles:
            notes.append(f"axle detector {d.id} (x = {d.x:g} m): {n_axles} axles, {n} hits "
                         f"inside the record ({rec.t[0]:g} … {rec.t[-1]:g} s): column h:{d.id} "
                         "left out (a longer [simulation] pre would hold them)")
            continue
        cols[f"h:{d.id}"] = flags
    return cols, notes
