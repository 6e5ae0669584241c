"""A simulated test on a configured site: vehicles and pulses, the dynamic response, sensor errors.

The result is what a DAQ would export: a time vector and channels named as in the CSV format
(``w:<sensor>``, ``e:<sensor>``, ``F:<axle or pulse>``, ``x:<vehicle>``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import scipy.signal

from pipeline.core.config import SiteConfig, Vehicle, _Table
from pipeline.sim.dynamics import Response, simulate_response
from pipeline.sim.tracks import AxleTrack, random_load_factor, vehicle_tracks
from pipeline.structure.site_model import site_beam


@dataclass(frozen=True)
class SensorErrors:
    """Sensor model: reading = gain·r(t − lag) + offset + drift·t + noise.

    noise_std in the channel's unit; offset in the unit; drift in unit/s; lag in s.
    noise_corr_time (s) > 0 makes the noise coloured (AR(1) with that correlation time).
    """

    noise_std: float = 0.0
    offset: float = 0.0
    drift: float = 0.0
    gain: float = 1.0
    lag: float = 0.0
    noise_corr_time: float = 0.0


@dataclass(frozen=True)
class SimulationOptions:
    """How to simulate a test (the ``[simulation]`` table of a site file; SI units)."""

    EI: float | None = None  # true EI, N m²; default the design EI
    rate_hz: float = 200.0
    pre: float = 5.0  # s of quiet data before the first load
    tail: float | None = None  # s after the last load leaves; default 12 fundamental periods
    damping_ratio: float | None = None  # default the structure's
    noise_std: float = 0.0  # m (displacement), also used for strain scaled by strain_noise_std
    strain_noise_std: float = 0.0  # strain (1)
    force_noise_std: float = 0.0  # N
    load_rel_std: float = 0.0  # random dynamic axle load, relative std
    measure_axle_loads: bool = False  # write F:<axle> channels (instrumented truck, WIM)
    measure_positions: bool = False  # write x:<vehicle> channels
    pulse_peak: float = 20000.0  # N, half-sine hammer/drop-weight pulse
    pulse_duration: float = 0.02  # s
    pulse_time: float = 1.0  # s after `pre`
    seed: int = 0
    passages: int = 1  # repeat the site's vehicles this many times ...
    interval: float = 60.0  # ... this many s apart (streaming demo and simulate)
    pace: float | None = None  # simulated devices: × real time (None: as fast as possible)
    sensor_errors: dict = field(default_factory=dict)  # sensor id -> SensorErrors


def parse_simulation(table: dict, where: str) -> SimulationOptions:
    """Validate a ``[simulation]`` table."""
    t = _Table(table, where, "simulation")
    num = (int, float)
    opts = SimulationOptions(
        EI=t.get("EI", num, None, positive=True),
        rate_hz=t.get("rate_hz", num, 200.0, positive=True),
        pre=t.get("pre", num, 5.0, positive=True),
        tail=t.get("tail", num, None, positive=True),
        damping_ratio=t.get("damping_ratio", num, None, nonneg=True),
        noise_std=t.get("noise_std", num, 0.0, nonneg=True),
        strain_noise_std=t.get("strain_noise_std", num, 0.0, nonneg=True),
        force_noise_std=t.get("force_noise_std", num, 0.0, nonneg=True),
        load_rel_std=t.get("load_rel_std", num, 0.0, nonneg=True),
        measure_axle_loads=t.get("measure_axle_loads", bool, False),
        measure_positions=t.get("measure_positions", bool, False),
        pulse_peak=t.get("pulse_peak", num, 20000.0, positive=True),
        pulse_duration=t.get("pulse_duration", num, 0.02, positive=True),
        pulse_time=t.get("pulse_time", num, 1.0, nonneg=True),
        seed=t.get("seed", int, 0),
        passages=t.get("passages", int, 1, positive=True),
        interval=t.get("interval", num, 60.0, positive=True),
        pace=t.get("pace", num, None, positive=True),
    )
    t.done()
    return opts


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
    opts = opts or parse_simulation(site.simulation, site.path)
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
