"""Axle tracks: position s_k(t) (m) and load P_k(t) (N) of every axle, sampled on a time grid."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.signal

from pipeline.core.site.config import Vehicle


@dataclass(frozen=True)
class AxleTrack:
    """One load path: position s (m) and load P (N) at the sample times t (s), simulated or
    reconstructed from a record (the loop's forward model; a pulse is a track at rest).

    eta: lateral factor, the share of P carried by the modelled girder (the beam sees η·P; a load
    cell or WIM channel measures P).
    """

    id: str
    vehicle: str
    s: np.ndarray
    P: np.ndarray
    eta: float = 1.0
    offset: float = 0.0  # m behind the vehicle's front axle


def constant_speed_position(t: np.ndarray, vehicle: Vehicle) -> np.ndarray:
    """Front-axle position (m): v·(t − entry_time), plus ½ a (t − entry_time)² for a vehicle
    with an acceleration (:meth:`Vehicle.position`)."""
    return vehicle.position(t)


def braking_position(t: np.ndarray, vehicle: Vehicle, t_brake: float, decel: float,
                     v_min: float) -> np.ndarray:
    """Front-axle position (m) for a vehicle that decelerates at ``decel`` (m/s²) from t_brake
    (s) until its speed reaches v_min (m/s), then holds v_min."""
    v0 = vehicle.speed
    t_rel = t - vehicle.entry_time
    tb = t_brake - vehicle.entry_time
    t_stop = tb + (v0 - v_min) / decel
    s = v0 * t_rel
    in_brake = (t_rel > tb) & (t_rel <= t_stop)
    dtb = t_rel - tb
    s = np.where(in_brake, v0 * tb + v0 * dtb - 0.5 * decel * dtb**2, s)
    s_stop = v0 * tb + v0 * (t_stop - tb) - 0.5 * decel * (t_stop - tb) ** 2
    return np.where(t_rel > t_stop, s_stop + v_min * (t_rel - t_stop), s)


def random_load_factor(n: int, rate_hz: float, rel_std: float, band: tuple[float, float],
                       rng: np.random.Generator) -> np.ndarray:
    """Band-limited Gaussian load fluctuation P_s/P₀ (seed §4), zero mean, std ≈ rel_std.

    White noise through a 4th-order Butterworth band-pass (band in Hz, e.g. body bounce and axle
    hop, 1.5–20 Hz), applied forwards and backwards, then scaled to rel_std.
    """
    if rel_std == 0 or n == 0:
        return np.zeros(n)
    hi = min(band[1], 0.45 * rate_hz)
    sos = scipy.signal.butter(4, [band[0], hi], btype="bandpass", fs=rate_hz, output="sos")
    x = scipy.signal.sosfiltfilt(sos, rng.standard_normal(n + 2000))[1000:-1000]
    return rel_std * x / x.std()


def vehicle_tracks(t: np.ndarray, vehicle: Vehicle, *, position=None, load_rel_std: float = 0.0,
                   load_band=(1.5, 20.0), rng: np.random.Generator | None = None,
                   ) -> list[AxleTrack]:
    """Tracks of every axle of a vehicle on the time grid t (s).

    position: front-axle position array (m) on t; default constant declared speed.
    load_rel_std: relative std of each axle's random dynamic load (independent per axle).
    """
    s_front = constant_speed_position(t, vehicle) if position is None else position
    rate = 1.0 / (t[1] - t[0])
    out = []
    for axle in vehicle.axles:
        P = np.full(t.shape, axle.load)
        if load_rel_std:
            P = P * (1.0 + random_load_factor(len(t), rate, load_rel_std, load_band, rng))
        out.append(AxleTrack(axle.id, vehicle.id, s_front - axle.offset, P,
                             vehicle.lateral_factor))
    return out
