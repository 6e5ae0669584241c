"""A simulated test on a configured site: vehicles and pulses, the dynamic response, sensor errors.

The result is what a DAQ would export: a time vector and channels named as in the CSV format
(``w:<sensor>``, ``e:<sensor>``, ``F:<axle or pulse>``, ``x:<vehicle>``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.signal

from pipeline.core.errors import ConfigError
from pipeline.core.site.config import SiteConfig, Vehicle
from pipeline.core.site.simulation import SensorErrors, SimulationOptions, parse_simulation
from pipeline.sim.dynamics import Response, simulate_response
from pipeline.sim.tracks import AxleTrack, random_load_factor, vehicle_tracks
from pipeline.structure.site_model import site_beam


@dataclass(frozen=True)
class Recording:
    """Simulated record: t (s, uniform) and channels; ``truth`` holds what produced it."""

    t: np.ndarray
    channels: dict[str, np.ndarray]
    response: Response
    tracks: list[AxleTrack]
    EI: float

    @property
    def rate_hz(self) -> float:
        return 1.0 / float(self.t[1] - self.t[0])


#: Longest simulated record, samples per channel: 80 MB a channel (a passage at 200 Hz is
#: about 10^4). 10^7 Hz made `simulate` ask for 7.27 GiB before this bound.
MAX_SIM_SAMPLES = 10**7


def half_sine_pulse(t: np.ndarray, t0: float, duration: float, peak: float) -> np.ndarray:
    """Force (N) of a half-sine pulse starting at t0 (s); ∫F dt = 2·peak·duration/π."""
    tau = (t - t0) / duration
    return np.where((tau >= 0) & (tau <= 1), peak * np.sin(np.pi * np.clip(tau, 0, 1)), 0.0)


def apply_sensor_errors(t: np.ndarray, r: np.ndarray, err: SensorErrors,
                        rng: np.random.Generator) -> np.ndarray:
    """reading = gain·r(t − lag) + offset + drift·t + noise (white or AR(1) coloured)."""
    if err.lag:
        r = np.interp(t - err.lag, t, r, left=0.0)
    out = err.gain * r + err.offset + err.drift * (t - t[0])
    if err.noise_std:
        e = rng.standard_normal(len(t))
        if err.noise_corr_time > 0:
            rho = np.exp(-(t[1] - t[0]) / err.noise_corr_time)
            e = scipy.signal.lfilter([np.sqrt(1 - rho**2)], [1.0, -rho], e)
        out = out + err.noise_std * e
    return out


def simulate_site(site: SiteConfig, opts: SimulationOptions | None = None, *,
                  vehicles: list[Vehicle] | None = None, positions: dict | None = None,
                  modes=None) -> Recording:
    """Simulate the site's vehicles (or the given ones) and pulses.

    positions: optional vehicle id -> callable(t) -> front-axle position (m), for varying speed.
    """
    opts = opts or site.simulation
    rng = np.random.default_rng(opts.seed)
    EI = opts.EI or site.structure.EI_design or 1.0
    beam = site_beam(site, EI)
    zeta = site.structure.damping_ratio if opts.damping_ratio is None else opts.damping_ratio
    vehicles = list(site.vehicles if vehicles is None else vehicles)
    L = site.structure.length
    # Duration: until the last axle leaves, plus a tail long enough for the response to decay.
    t_end = opts.pulse_time if site.pulses else 0.0
    for v in vehicles:
        t_end = max(t_end, v.entry_time + (L + v.length) / v.speed)
    m_total = site.structure.mass_per_length
    f1_est = (np.pi / (2 * max(site.structure.spans) ** 2)) * np.sqrt(EI / m_total)
    tail = opts.tail if opts.tail is not None else 12.0 / max(f1_est, 1e-3) + 6.0 / max(
        zeta * 2 * np.pi * f1_est, 1e-3) * (zeta > 0)
    n = (opts.pre + t_end + tail) * opts.rate_hz
    if not n <= MAX_SIM_SAMPLES:  # checked before the arrays are made
        raise ConfigError(f"{site.path}: simulation: a record of {n:.3g} samples per channel "
                          f"(simulation.pre = {opts.pre:g} s + {t_end + tail:.4g} s of passage "
                          f"and tail, at simulation.rate_hz = {opts.rate_hz:g} Hz); at most "
                          f"{MAX_SIM_SAMPLES}")
    t = np.arange(-opts.pre, t_end + tail, 1.0 / opts.rate_hz)
    tracks: list[AxleTrack] = []
    for v in vehicles:
        pos = positions.get(v.id)(t) if positions and v.id in positions else None
        tracks += vehicle_tracks(t, v, position=pos, load_rel_std=opts.load_rel_std, rng=rng)
    for p in site.pulses:
        F = half_sine_pulse(t, opts.pulse_time, opts.pulse_duration, opts.pulse_peak)
        tracks.append(AxleTrack(p.id, "", np.full(len(t), p.x), F, 1.0))
    response = simulate_response(beam, list(site.sensors), t, tracks, damping_ratio=zeta,
                                 modes=modes)
    channels: dict[str, np.ndarray] = {}
    for s in site.sensors:
        prefix, std = ("w", opts.noise_std) if s.quantity == "displacement" else (
            "e", opts.strain_noise_std)
        err = opts.sensor_errors.get(s.id, SensorErrors())
        if err.noise_std == 0 and std:
            err = replace(err, noise_std=std)
        channels[f"{prefix}:{s.id}"] = apply_sensor_errors(t, response.values[s.id], err, rng)
    for tr in tracks:
        if tr.vehicle == "" or opts.measure_axle_loads:
            noise = opts.force_noise_std * rng.standard_normal(len(t)) if opts.force_noise_std \
                else 0.0
            # An instrumented truck's load cell reads its axle load all the time, on and off
            # the bridge; a hammer's load cell reads zero outside its pulse.
            channels[f"F:{tr.id}"] = tr.P + noise
    if opts.measure_positions:
        for v in vehicles:
            front = next(tr for tr in tracks if tr.vehicle == v.id)
            channels[f"x:{v.id}"] = front.s + v.axles[0].offset
    return Recording(t, channels, response, tracks, EI)


__all__ = [
    "Recording",
    "SensorErrors",
    "SimulationOptions",
    "half_sine_pulse",
    "parse_simulation",
    "random_load_factor",
    "simulate_site",
]
