"""Vehicle speed and entry time from axle-detector hits recorded in a file (``h:<detector>``).

A column ``h:<id>`` holds an ``[[axle_detectors]]`` detector's flag: a run of non-zero samples
is one axle passing it. A detector triggers when the axle reaches it (the leading edge), which is
also how the simulated CAN node reports a hit (at the first sample at or after the axle's
arrival, ``pipeline/sim/streams.py``). So the arrival lies between the last low sample and the
first high one, and its unbiased estimate is the midpoint:

    t_hit = t[i_first] − Δt/2,        σ_t = Δt/√12   (uniform over one sample interval, Δt s)

The run's length (the tyre's contact) does not matter. Axle k of a vehicle whose front axle is at
x = 0 at the entry time t₀, moving at constant speed v (slowness p = 1/v), reaches detector d at
x_d (m) at

    t_{d,k} = t₀ + p (x_d + o_k)                                      (o_k: axle k's offset, m)

Two or more detectors measure v without the declared axle spacings, as the live tracker
(``acquire/axle_detector.py``) does: the per-axle lines of x_d against t_{d,k} share one slope,

    t_{d,k} = τ_k + p x_d          (least squares in τ_0 … τ_{n−1}, p)

so v = 1/p, the entry time is τ_0 (front axle at x = 0) and the measured spacings are
o_k = (τ_k − τ_0)/p. One detector needs the declared spacings: t_k = t₀ + p o_k, fitted by least
squares in (t₀, p) (at least two axles at different offsets).

Both fits give σ from σ_t, or from the residual scatter when that is larger (Birge). The axles
of one vehicle cross the sample grid at nearly the same phase (their spacing is nearly a whole
number of samples more often than not), so their quantisation errors are not independent:
σ_t² is counted once per vehicle, not once per axle (the σ_t part of the covariance is multiplied
by the number of axles), which makes σ that of a single axle's hits.
**The declared axles must match the hits**: the model with the declared spacings (second form,
on every detector) is fitted and a residual beyond one sample interval Δt is an error. Sampling
alone moves a hit by at most Δt/2, and a least-squares fit of such errors leaves residuals within
about Δt; a larger one means the axles are not where the site file says (a different vehicle) or
the vehicle changed speed between the detectors. At 100 Hz and 15 m/s, Δt = 10 ms is 0.15 m of
axle spacing. With one detector and two axles there is nothing to check (the spacing is the
scale of the speed): the result says so.

Hits are matched to the site's vehicles in the order of their declared entry times: the first
n₁ hits at every detector are the first vehicle's n₁ axles, and so on; every detector must count
exactly as many hits as the vehicles have axles. Positions are in the site's x (m, bridge entry
at x = 0, detectors before it at x < 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg

from pipeline.core.errors import DataError
from pipeline.core.site.config import SPEED_RANGE, AxleDetector, SiteConfig, Vehicle
from pipeline.identification.findings import DECLARED_REL, K_SIGMA, Finding

PREFIX = "h:"


@dataclass(frozen=True)
class HitFit:
    """A least-squares fit of hit times: entry time t₀ (s, front axle at x = 0), speed v (m/s),
    their σ, the RMS and largest residual (s) and the spacings it implies (m, from the front)."""

    entry_time: float
    entry_time_std: float
    speed: float
    speed_std: float
    residual_rms: float
    residual_max: float
    spacings: tuple[float, ...]
    dof: int


@dataclass(frozen=True)
class VehicleFromHits:
    """One vehicle as its axle hits measured it, with what the site file declared."""

    vehicle: str
    detectors: tuple[str, ...]
    method: str  # "two detectors" | "one detector and the declared axle spacings"
    fit: HitFit
    declared_speed: float
    declared_entry_time: float
    declared_spacings: tuple[float, ...]
    sample_interval: float  # s
    notes: tuple[str, ...] = ()

    @property
    def speed_differs(self) -> bool:
        return _differs(self.declared_speed, self.fit.speed, self.fit.speed_std, DECLARED_REL
                        * self.declared_speed)

    @property
    def entry_differs(self) -> bool:
        return _differs(self.declared_entry_time, self.fit.entry_time, self.fit.entry_time_std,
                        0.5 * self.sample_interval)

    def text(self) -> str:
        f = self.fit
        dets = ", ".join(PREFIX + d for d in self.detectors)
        return (f"vehicle {self.vehicle}: speed {f.speed:.4f} ± {f.speed_std:.2g} m/s, entry "
                f"{f.entry_time:.4f} ± {f.entry_time_std:.2g} s from axle hits ({dets}; "
                f"{self.method}; residual {f.residual_rms * 1e3:.2f} ms RMS, "
                f"{f.residual_max * 1e3:.2f} ms max); declared {self.declared_speed:g} m/s, "
                f"{self.declared_entry_time:g} s: the measured values are used")

    def findings(self) -> list[Finding]:
        """Declared against measured, as :mod:`pipeline.identification.findings` reports a track."""
        f, out = self.fit, []
        src = ", ".join(PREFIX + d for d in self.detectors)
        if self.speed_differs:
            out.append(Finding("speed", self.vehicle, self.declared_speed, f.speed, f.speed_std,
                               "m/s", f"vehicle {self.vehicle}: speed {f.speed:.3f} ± "
                               f"{f.speed_std:.2g} m/s from axle hits ({src}), declared "
                               f"{self.declared_speed:g} m/s"))
        if self.entry_differs:
            out.append(Finding("entry_time", self.vehicle, self.declared_entry_time,
                               f.entry_time, f.entry_time_std, "s",
                               f"vehicle {self.vehicle}: entered at {f.entry_time:.3f} ± "
                               f"{f.entry_time_std:.2g} s from axle hits ({src}), declared "
                               f"entry_time {self.declared_entry_time:g} s"))
        return out

    def to_json(self) -> dict:
        f = self.fit
        return {"vehicle": self.vehicle, "detectors": list(self.detectors),
                "method": self.method, "speed": f.speed, "speed_std": f.speed_std,
                "entry_time": f.entry_time, "entry_time_std": f.entry_time_std,
                "residual_rms": f.residual_rms, "residual_max": f.residual_max,
                "residual_unit": "s", "dof": f.dof, "spacings": list(f.spacings),
                "declared": {"speed": self.declared_speed,
                             "entry_time": self.declared_entry_time,
                             "spacings": list(self.declared_spacings)},
                "speed_differs": self.speed_differs, "entry_time_differs": self.entry_differs,
                "sample_interval": self.sample_interval, "notes": list(self.notes)}


@dataclass(frozen=True)
class AxleHitMeasurement:
    """Every vehicle measured from a record's hits, and the site with those vehicles placed."""

    site: SiteConfig
    vehicles: tuple[VehicleFromHits, ...]

    def to_json(self) -> list[dict]:
        return [v.to_json() for v in self.vehicles]

    def findings(self) -> list[Finding]:
        return [f for v in self.vehicles for f in v.findings()]

    def lines(self) -> list[str]:
        return [f"axle hits: {v.text()}" for v in self.vehicles] + [
            f"note: {n}" for v in self.vehicles for n in v.notes]


def _differs(declared: float, measured: float, std: float, precision: float) -> bool:
    """As :mod:`pipeline.identification.findings`: beyond K_SIGMA σ and the declared precision."""
    d = abs(measured - declared)
    return d > K_SIGMA * std and d > precision


def hit_times(t: np.ndarray, flags: np.ndarray, channel: str) -> np.ndarray:
    """Arrival times (s) of the runs of non-zero samples in ``flags``: the leading edge's
    midpoint t[i_first] − Δt/2 (module docstring)."""
    on = np.asarray(flags) != 0
    if on.size and on[0]:
        raise DataError(f"channel {channel}: a hit is on at the record's first sample "
                        f"(t = {float(t[0]):.6g} s): its arrival is not in the record")
    starts = np.flatnonzero(on[1:] & ~on[:-1]) + 1
    dt = float(t[1] - t[0])
    return np.asarray(t, dtype=float)[starts] - 0.5 * dt


def _lstsq(A: np.ndarray, y: np.ndarray, sigma_t: float, n_axles: int):
    """(coefficients, covariance, residuals, dof) with σ² = max(n_axles σ_t², residual
    scatter²): quantisation counted once per vehicle (module docstring)."""
    coef, *_ = scipy.linalg.lstsq(A, y)
    r = y - A @ coef
    dof = len(y) - A.shape[1]
    scatter = math.sqrt(float(r @ r) / dof) if dof > 0 else 0.0
    s = max(sigma_t * math.sqrt(n_axles), scatter)
    cov = s**2 * np.linalg.inv(A.T @ A)
    return coef, cov, r, dof


def fit_detectors(x: np.ndarray, times: np.ndarray, sigma_t: float) -> HitFit:
    """Two or more detectors at x (m, shape D) and hit times (s, shape D × n axles):
    t_{d,k} = τ_k + p x_d (module docstring); no declared spacing is used."""
    D, n = times.shape
    A = np.zeros((D * n, n + 1))
    for k in range(n):
        A[k * D:(k + 1) * D, k] = 1.0
        A[k * D:(k + 1) * D, n] = x
    y = times.T.reshape(-1)
    coef, cov, r, dof = _lstsq(A, y, sigma_t, n)
    p = float(coef[n])
    if not p > 0:
        raise DataError(f"axle hits: the hits run backwards (detector x {list(x)} m hit at "
                        f"{[round(float(v), 4) for v in times[:, 0]]} s): check the detector "
                        "positions, which must increase in the direction of travel")
    spacings = tuple(float((coef[k] - coef[0]) / p) for k in range(n))
    return HitFit(float(coef[0]), math.sqrt(cov[0, 0]), 1.0 / p, math.sqrt(cov[n, n]) / p**2,
                  float(np.sqrt(np.mean(r**2))), float(np.max(np.abs(r))), spacings, dof)


def fit_with_spacings(x: np.ndarray, times: np.ndarray, offsets: np.ndarray,
                      sigma_t: float) -> HitFit:
    """Hit times (s, D × n) at detectors x (m) of axles at the declared offsets (m):
    t_{d,k} = t₀ + p (x_d + o_k), least squares in (t₀, p)."""
    u = (x[:, None] + offsets[None, :]).reshape(-1)
    y = times.reshape(-1)
    A = np.column_stack([np.ones_like(u), u])
    coef, cov, r, dof = _lstsq(A, y, sigma_t, times.shape[1])
    p = float(coef[1])
    if not p > 0:
        raise DataError("axle hits: the hits do not advance along the vehicle's declared axles "
                        f"(hit times {[round(float(v), 4) for v in y]} s)")
    measured = tuple(float((times[:, k].mean() - times[:, 0].mean()) / p)
                     for k in range(times.shape[1]))
    return HitFit(float(coef[0]), math.sqrt(cov[0, 0]), 1.0 / p, math.sqrt(cov[1, 1]) / p**2,
                  float(np.sqrt(np.mean(r**2))), float(np.max(np.abs(r))), measured, dof)


def measure_vehicle(vehicle: Vehicle, detectors: list[AxleDetector], times: np.ndarray,
                    dt: float) -> VehicleFromHits:
    """One vehicle from its hits: ``times`` s, one row per detector (sorted by x), one column
    per axle (in the order of the declared offsets). Errors name the numbers that disagree."""
    x = np.array([d.x for d in detectors])
    order = sorted(vehicle.axles, key=lambda a: a.offset)
    offsets = np.array([a.offset for a in order])
    sigma_t = dt / math.sqrt(12.0)
    notes: list[str] = []
    check = None
    if len(offsets) >= 2 and np.ptp(offsets) > 0:
        check = fit_with_spacings(x, times, offsets, sigma_t)
    if len(detectors) >= 2:
        fit = fit_detectors(x, times, sigma_t)
        method = "two detectors" if len(detectors) == 2 else f"{len(detectors)} detectors"
    elif check is not None:
        fit, method = check, "one detector and the declared axle spacings"
        if check.dof == 0:
            notes.append(f"vehicle {vehicle.id}: one detector and {len(offsets)} axles: the "
                         "speed follows from the declared spacing with nothing to check it "
                         "against (a second detector would)")
    else:
        raise DataError(f"vehicle {vehicle.id}: one axle detector ({PREFIX}{detectors[0].id}) "
                        "and no two axles at different offsets: the speed cannot be measured "
                        "(add a second [[axle_detectors]] or declare the axles)")
    if check is not None and check.residual_max > dt:
        meas = ", ".join(f"{s:.2f}" for s in fit.spacings[1:])
        decl = ", ".join(f"{o:.2f}" for o in offsets[1:])
        raise DataError(
            f"vehicle {vehicle.id}: the axle hits do not match its declared axles: spacings "
            f"from the front axle {meas} m measured, {decl} m declared (hits "
            f"{', '.join(PREFIX + d.id for d in detectors)}; largest residual "
            f"{check.residual_max * 1e3:.1f} ms > the sample interval {dt * 1e3:.3g} ms that "
            "sampling can explain): is it the declared vehicle, at a "
            "constant speed?")
    lo, hi = SPEED_RANGE
    if not lo <= fit.speed <= hi:
        raise DataError(f"vehicle {vehicle.id}: speed from the axle hits {fit.speed:.4g} m/s is "
                        f"outside [{lo}, {hi}] m/s: check the detector positions")
    return VehicleFromHits(vehicle.id, tuple(d.id for d in detectors), method, fit,
                           vehicle.speed, vehicle.entry_time, tuple(float(o) for o in offsets),
                           dt, tuple(notes))


def measure_vehicles(site: SiteConfig, t: np.ndarray, channels: dict[str, np.ndarray],
                     hits: dict[str, tuple[np.ndarray, float]] | None = None
                     ) -> AxleHitMeasurement | None:
    """The site's vehicles measured from the record's ``h:`` columns (None without any), and
    the site with their speeds and entry times replaced by the measured ones.

    ``hits``: channel → (arrival times in s on t, the detector's own sample interval in s),
    for a detector recorded on a finer grid than t (:mod:`pipeline.core.daqfiles.merge`);
    its flags in ``channels`` are then not used, and Δt of the fit is the coarsest detector's.
    """
    names = sorted(ch for ch in channels if ch.startswith(PREFIX))
    if not names:
        return None
    by_id = {d.id: d for d in site.axle_detectors}
    for ch in names:
        if ch[len(PREFIX):] not in by_id:
            known = ", ".join(sorted(by_id)) or "none"
            raise DataError(f"channel {ch}: no [[axle_detectors]] with id "
                            f"{ch[len(PREFIX):]!r} in the site file (declared: {known})")
    if not site.vehicles:
        raise DataError(f"channels {', '.join(names)}: axle hits, but the site declares no "
                        "vehicle to give them to")
    t = np.asarray(t, dtype=float)
    dt = float(t[1] - t[0])
    detectors = sorted((by_id[ch[len(PREFIX):]] for ch in names), key=lambda d: d.x)
    given = hits or {}
    if given:
        dt = max(given[PREFIX + d.id][1] if PREFIX + d.id in given else dt for d in detectors)
    hits = {d.id: (np.asarray(given[PREFIX + d.id][0], dtype=float) if PREFIX + d.id in given
                   else hit_times(t, channels[PREFIX + d.id], PREFIX + d.id))
            for d in detectors}
    vehicles = sorted(site.vehicles, key=lambda v: v.entry_time)
    n_axles = sum(len(v.axles) for v in vehicles)
    for d in detectors:
        if len(hits[d.id]) != n_axles:
            who = ", ".join(f"{v.id} ({len(v.axles)})" for v in vehicles)
            raise DataError(f"channel {PREFIX}{d.id}: {len(hits[d.id])} axle hits, but the "
                            f"site's vehicles have {n_axles} axles in all: {who}")
    measured, placed, first = [], {}, 0
    for v in vehicles:
        n = len(v.axles)
        times = np.array([hits[d.id][first:first + n] for d in detectors])
        first += n
        m = measure_vehicle(v, detectors, times, dt)
        measured.append(m)
        placed[v.id] = replace(v, speed=m.fit.speed, entry_time=m.fit.entry_time)
    site = replace(site, vehicles=tuple(placed[v.id] for v in site.vehicles))
    return AxleHitMeasurement(site, tuple(measured))
