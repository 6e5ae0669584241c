"""Vehicle speed, speed change, entry time and axle spacings from axle-detector hits recorded in
a file (``h:<detector>``).

A column ``h:<id>`` holds an ``[[axle_detectors]]`` detector's flag: a run of non-zero samples
is one axle passing it. The detector's ``fires`` says which sample a hit is stamped on:

* ``"at_or_after"`` (the default; a threshold trigger): the first sample at or after the axle's
  arrival, so the arrival lies in (t[i−1], t[i]] and its unbiased estimate is the midpoint
  t_hit = t[i] − Δt/2;
* ``"nearest"`` (a detector that timestamps its edge on the DAQ's clock): t_hit = t[i].

Either way σ_t = Δt/√12 (uniform over one sample interval Δt, s). The run's length (the tyre's
contact) does not matter. The simulated detectors (``pipeline/sim/streams.py``) stamp hits by
the same convention.

The geometry as field data is: axle k sits o_k (m) behind the front axle (o_0 = 0) and the
front axle moves as x(t) = v₀ (t − t₀) + ½ a (t − t₀)² (x = 0, the bridge entry, at t₀), so
axle k reaches detector d at x_d (m) at

    t_{d,k} = t₀ + τ(x_d + o_k),    τ(u) = 2u / (v₀ + √(v₀² + 2 a u))

Unknowns t₀, v₀, a and o_1 … o_{n−1}; data: every hit (σ_t) and the declared offsets, each with
the vehicle's ``spacing_std`` (m; a tape or a weighing sheet, tyres that are not points).
Weighted least squares (Gauss–Newton; the problem is nearly linear). With one detector the
speed change is not separable from the spacings and a = 0. With two or more, a is kept only
when the hits resolve it (|a| > ``K_ACCEL`` σ_a): an unresolved speed change extrapolated over
the bridge would add its σ to every load position, for nothing. So within the physical
tolerance the hits win: the passage is identified on the measured spacings and speed profile,
and a finding says where they differ from the declared ones.

σ: the axles of one vehicle cross the sample grid at nearly the same phase (their spacing is
nearly a whole number of samples more often than not), so their quantisation errors are not
independent: the covariance is scaled by max(n axles, χ²/dof) (Birge for larger scatter), σ
that of a single axle's hits.

**What cannot be the declared vehicle is refused**: a detector that counts another number of
hits, or the spacing of two consecutive axles off the declared one by more than ``SPACING_LIMIT_M``
or ``SPACING_LIMIT_REL`` of it, whichever is larger (a different lorry, not a tape's error), as
the hits give it alone (two detectors) or the declared spacings scaled to the hits (one).
With one detector and two axles there is nothing to check (the spacing is the scale of the
speed): the result says so.

Hits are matched to the site's vehicles in the order of their declared entry times: the first
n₁ hits at every detector are the first vehicle's n₁ axles, and so on; every detector must count
exactly as many hits as the vehicles have axles. Positions are in the site's x (m, bridge entry
at x = 0, detectors before it at x < 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from pipeline.core.errors import DataError
from pipeline.core.site.config import SPEED_RANGE, AxleDetector, SiteConfig, Vehicle
from pipeline.identification.findings import DECLARED_REL, K_SIGMA, Finding

PREFIX = "h:"
SPACING_LIMIT_M = 0.5  # m: beyond it (and SPACING_LIMIT_REL) a spacing is another vehicle's
SPACING_LIMIT_REL = 0.10
K_ACCEL = 3.0  # a speed change is kept when the hits resolve it beyond this many σ
_GN_ITER = 20


@dataclass(frozen=True)
class HitFit:
    """A least-squares fit of hit times (:func:`fit_geometry`).

    Attributes
    ----------
    entry_time, entry_time_std : float
        t₀, the front axle at x = 0, and its σ, s.
    speed, speed_std : float
        v₀ at t₀ and its σ, m/s.
    residual_rms, residual_max : float
        The RMS and largest hit-time residual, s.
    spacings : tuple of float
        Each axle's offset behind the front axle, m (0 first).
    dof : int
        Degrees of freedom.
    acceleration, acceleration_std : float
        a and its σ, m/s² (a = 0 when not fitted).
    spacings_std : tuple of float
        The offsets' σ, m.
    accelerates : bool
        a was kept (resolved by the hits).
    speed_acceleration_cov : float
        cov(v₀, a), m²/s³.
    """

    entry_time: float
    entry_time_std: float
    speed: float
    speed_std: float
    residual_rms: float
    residual_max: float
    spacings: tuple[float, ...]
    dof: int
    acceleration: float = 0.0
    acceleration_std: float = 0.0
    spacings_std: tuple[float, ...] = ()
    accelerates: bool = False  # a was kept (resolved by the hits)
    speed_acceleration_cov: float = 0.0  # m²/s³, cov(v₀, a)

    def crossing_rel_std(self, length: float) -> float:
        """The relative standard uncertainty of the time the front axle takes over the first
        ``length`` m of the bridge, from the σ of v₀ and of a (also when a was not resolved
        and 0 is used). W₀ ∝ that time for declared loads, so it is EI's share too.

        Parameters
        ----------
        length : float
            m.

        Returns
        -------
        float
            Relative (dimensionless).
        """
        tau, R = _travel(np.array([length]), self.speed, self.acceleration)
        g = np.array([-tau[0] / R[0], -0.5 * tau[0] ** 2 / R[0]])
        # An unresolved speed change (a = 0 kept) still counts with its σ: the hits allow it.
        c = np.array([[self.speed_std**2, self.speed_acceleration_cov],
                      [self.speed_acceleration_cov, self.acceleration_std**2]])
        return float(math.sqrt(max(float(g @ c @ g), 0.0)) / tau[0])


@dataclass(frozen=True)
class VehicleFromHits:
    """One vehicle as its axle hits measured it, with what the site file declared.

    Attributes
    ----------
    vehicle : str
        The vehicle's id.
    detectors : tuple of str
        The detectors' ids, in order of x.
    method : str
        ``"two detectors"`` (or ``"N detectors"``), or ``"one detector and the declared axle
        spacings"``.
    fit : HitFit
    declared_speed : float
        m/s.
    declared_entry_time : float
        s.
    declared_spacings : tuple of float
        The declared offsets behind the front axle, m, sorted.
    sample_interval : float
        Δt of the hits, s.
    notes : tuple of str
    spacing_std : float
        The declared spacings' standard uncertainty used, m (0: the declared ones were fixed).
    """

    vehicle: str
    detectors: tuple[str, ...]
    method: str  # "two detectors" | "one detector and the declared axle spacings"
    fit: HitFit
    declared_speed: float
    declared_entry_time: float
    declared_spacings: tuple[float, ...]
    sample_interval: float  # s
    notes: tuple[str, ...] = ()
    spacing_std: float = 0.0  # m, the declared spacings' standard uncertainty

    @property
    def speed_differs(self) -> bool:
        """The measured speed differs from the declared one beyond K_SIGMA σ and the declared
        precision (:mod:`pipeline.identification.findings`)."""
        return _differs(self.declared_speed, self.fit.speed, self.fit.speed_std, DECLARED_REL
                        * self.declared_speed)

    @property
    def entry_differs(self) -> bool:
        """The measured entry time differs from the declared one beyond K_SIGMA σ and half a
        sample interval."""
        return _differs(self.declared_entry_time, self.fit.entry_time, self.fit.entry_time_std,
                        0.5 * self.sample_interval)

    @property
    def spacing_differences(self) -> list[int]:
        """Axles (index from the front) whose measured offset differs from the declared one by
        more than K_SIGMA σ of the measurement and the declared spacing_std."""
        f = self.fit
        stds = f.spacings_std or (0.0,) * len(f.spacings)
        return [k for k in range(1, len(f.spacings))
                if _differs(self.declared_spacings[k], f.spacings[k], stds[k], self.spacing_std)]

    def text(self) -> str:
        """The measurement in one line, as ``bridgeid identify`` prints it (residuals in ms)."""
        f = self.fit
        dets = ", ".join(PREFIX + d for d in self.detectors)
        acc = (f", acceleration {f.acceleration:+.3f} ± {f.acceleration_std:.2g} m/s²"
               if f.accelerates else "")
        sp = ", ".join(f"{o:.3f}" for o in f.spacings[1:])
        decl = ", ".join(f"{o:.3f}" for o in self.declared_spacings[1:])
        geometry = f"; spacings {sp} m (declared {decl} m)" if sp else ""
        return (f"vehicle {self.vehicle}: speed {f.speed:.4f} ± {f.speed_std:.2g} m/s{acc}, "
                f"entry {f.entry_time:.4f} ± {f.entry_time_std:.2g} s from axle hits ({dets}; "
                f"{self.method}; residual {f.residual_rms * 1e3:.2f} ms RMS, "
                f"{f.residual_max * 1e3:.2f} ms max){geometry}; declared "
                f"{self.declared_speed:g} m/s, {self.declared_entry_time:g} s: the measured "
                "values are used")

    def findings(self) -> list[Finding]:
        """Declared against measured, as :mod:`pipeline.identification.findings` reports a
        track.

        Returns
        -------
        list of Finding
            Speed (m/s), entry time (s), acceleration (m/s²) and axle spacings (m) that
            differ from the declared ones.
        """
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
        if f.accelerates:
            out.append(Finding("acceleration", self.vehicle, 0.0, f.acceleration,
                               f.acceleration_std, "m/s^2",
                               f"vehicle {self.vehicle}: acceleration {f.acceleration:+.3f} ± "
                               f"{f.acceleration_std:.2g} m/s² from axle hits ({src}); the site "
                               "file declares a constant speed: the measured speed profile is "
                               "used"))
        for k in self.spacing_differences:
            sd = f.spacings_std[k] if f.spacings_std else 0.0
            out.append(Finding("axle_spacing", f"{self.vehicle} axle {k + 1}",
                               self.declared_spacings[k], f.spacings[k], sd, "m",
                               f"vehicle {self.vehicle}: axle {k + 1} is {f.spacings[k]:.3f} ± "
                               f"{sd:.2g} m behind the front axle from axle hits ({src}), "
                               f"declared {self.declared_spacings[k]:g} ± {self.spacing_std:g} "
                               "m: the measured spacing is used"))
        return out

    def to_json(self) -> dict:
        """The measurement for the JSON report (SI units: m/s, m/s², s, m)."""
        f = self.fit
        return {"vehicle": self.vehicle, "detectors": list(self.detectors),
                "method": self.method, "speed": f.speed, "speed_std": f.speed_std,
                "acceleration": f.acceleration, "acceleration_std": f.acceleration_std,
                "acceleration_fitted": f.accelerates,
                "entry_time": f.entry_time, "entry_time_std": f.entry_time_std,
                "residual_rms": f.residual_rms, "residual_max": f.residual_max,
                "residual_unit": "s", "dof": f.dof, "spacings": list(f.spacings),
                "spacings_std": list(f.spacings_std),
                "declared": {"speed": self.declared_speed,
                             "entry_time": self.declared_entry_time,
                             "spacings": list(self.declared_spacings),
                             "spacing_std": self.spacing_std},
                "speed_differs": self.speed_differs, "entry_time_differs": self.entry_differs,
                "sample_interval": self.sample_interval, "notes": list(self.notes)}


@dataclass(frozen=True)
class AxleHitMeasurement:
    """Every vehicle measured from a record's hits (:func:`measure_vehicles`).

    Attributes
    ----------
    site : SiteConfig
        The site with those vehicles placed on their measured geometry.
    vehicles : tuple of VehicleFromHits
        In the order of their declared entry times.
    """

    site: SiteConfig
    vehicles: tuple[VehicleFromHits, ...]

    def to_json(self) -> list[dict]:
        """Every vehicle's :meth:`VehicleFromHits.to_json`."""
        return [v.to_json() for v in self.vehicles]

    def findings(self) -> list[Finding]:
        """Every vehicle's :meth:`VehicleFromHits.findings`."""
        return [f for v in self.vehicles for f in v.findings()]

    def lines(self) -> list[str]:
        """The lines ``bridgeid identify`` prints: one per vehicle, then the notes."""
        return [f"axle hits: {v.text()}" for v in self.vehicles] + [
            f"note: {n}" for v in self.vehicles for n in v.notes]

    def timing(self) -> dict[str, dict[str, float]]:
        """The standard uncertainties the hits leave on each vehicle's timing: within them the
        response may not call a speed or timing error a missing effect
        (:mod:`pipeline.loop.effects`).

        Returns
        -------
        dict of str to dict of str to float
            Per vehicle id: ``entry_time_std`` (s) and ``crossing_rel_std`` (relative, the
            time over the bridge).
        """
        L = self.site.structure.length
        return {v.vehicle: {"entry_time_std": v.fit.entry_time_std,
                            "crossing_rel_std": v.fit.crossing_rel_std(L)}
                for v in self.vehicles}

    def EI_rel_std(self, length: float) -> float:
        """The relative standard uncertainty of EI from the vehicles' measured timing: the
        largest over the vehicles of the crossing time's (:meth:`HitFit.crossing_rel_std`).

        Parameters
        ----------
        length : float
            The bridge's length, m.

        Returns
        -------
        float
            Relative (dimensionless).
        """
        return max(v.fit.crossing_rel_std(length) for v in self.vehicles)


def _differs(declared: float, measured: float, std: float, precision: float) -> bool:
    """As :mod:`pipeline.identification.findings`: beyond K_SIGMA σ and the declared precision."""
    d = abs(measured - declared)
    return d > K_SIGMA * std and d > precision


def hit_times(t: np.ndarray, flags: np.ndarray, channel: str,
              fires: str = "at_or_after") -> np.ndarray:
    """The arrival times of the runs of non-zero samples in a detector's flags.

    Parameters
    ----------
    t : numpy.ndarray
        Sample times, s, uniform.
    flags : numpy.ndarray
        The ``h:`` column on ``t``.
    channel : str
        Named in errors.
    fires : {"at_or_after", "nearest"}
        The detector's stamping (module docstring).

    Returns
    -------
    numpy.ndarray
        Per run, the leading edge's sample t[i], s, less Δt/2 for ``"at_or_after"``.

    Raises
    ------
    DataError
        A hit is on at the record's first sample.
    """
    on = np.asarray(flags) != 0
    if on.size and on[0]:
        raise DataError(f"channel {channel}: a hit is on at the record's first sample "
                        f"(t = {float(t[0]):.6g} s): its arrival is not in the record")
    starts = np.flatnonzero(on[1:] & ~on[:-1]) + 1
    dt = float(t[1] - t[0])
    shift = 0.5 * dt if fires == "at_or_after" else 0.0
    return np.asarray(t, dtype=float)[starts] - shift


def _travel(u: np.ndarray, v0: float, a: float) -> tuple[np.ndarray, np.ndarray]:
    """Time τ (s) to travel u (m) from speed v₀ (m/s) at acceleration a (m/s²), and the speed
    there R = √(v₀² + 2 a u) (m/s); a stable form of the root of u = v₀τ + ½aτ²."""
    R = np.sqrt(np.maximum(v0 * v0 + 2.0 * a * u, (0.05 * v0) ** 2))
    return 2.0 * u / (v0 + R), R


def fit_geometry(x: np.ndarray, times: np.ndarray, declared: np.ndarray, spacing_std: float,
                 sigma_t: float, *, accelerate: bool) -> HitFit:
    """Fit t₀, v₀, a and the axle offsets to a vehicle's hit times by weighted least squares
    (Gauss–Newton; the model of the module docstring, docs/method.md §2.8).

    Parameters
    ----------
    x : numpy.ndarray
        The detectors' positions, m (D, increasing).
    times : numpy.ndarray
        Hit times, s, D detectors × n axles.
    declared : numpy.ndarray
        The declared offsets behind the front axle, m (n, from 0).
    spacing_std : float
        Their standard uncertainty, m; 0: the offsets are the declared ones; inf: the hits
        alone give them (two detectors or more).
    sigma_t : float
        A hit time's standard uncertainty, s.
    accelerate : bool
        Fit the acceleration a (else a = 0).

    Returns
    -------
    HitFit

    Raises
    ------
    DataError
        The hits do not advance along the vehicle's axles (detector positions not increasing
        in the direction of travel).
    """
    D, n = times.shape
    free_o = n > 1 and spacing_std > 0
    # Start: constant speed through the mean hit time per detector (front to rear).
    u0 = (x[:, None] + declared[None, :]).reshape(-1)
    y = times.reshape(-1)
    A = np.column_stack([np.ones_like(u0), u0])
    (c0, p0), *_ = np.linalg.lstsq(A, y, rcond=None)
    if not p0 > 0:
        raise DataError("axle hits: the hits do not advance along the vehicle's declared axles "
                        f"(hit times {[round(float(v), 4) for v in y]} s): check the detector "
                        "positions, which must increase in the direction of travel")
    theta = np.concatenate([[c0, 1.0 / p0, 0.0], declared[1:] if free_o else []])
    n_o = n - 1 if free_o else 0
    cols = [0, 1] + ([2] if accelerate else []) + list(range(3, 3 + n_o))

    def unpack(th):
        o = np.concatenate([[0.0], th[3:]]) if free_o else declared
        return th[0], th[1], th[2], o

    def residual_and_jacobian(th):
        t0, v0, a, o = unpack(th)
        u = (x[:, None] + o[None, :]).reshape(-1)
        tau, R = _travel(u, v0, a)
        r_hit = (t0 + tau - y) / sigma_t
        J_hit = np.zeros((D * n, 3 + n_o))
        J_hit[:, 0] = 1.0
        J_hit[:, 1] = -tau / R
        J_hit[:, 2] = -0.5 * tau**2 / R
        if free_o:
            k_of = np.tile(np.arange(n), D)
            for k in range(1, n):
                J_hit[k_of == k, 2 + k] = 1.0 / R[k_of == k]
        J_hit /= sigma_t
        if not free_o or math.isinf(spacing_std):
            return r_hit, J_hit
        r_pri = (o[1:] - declared[1:]) / spacing_std
        J_pri = np.zeros((n_o, 3 + n_o))
        J_pri[:, 3:] = np.eye(n_o) / spacing_std
        return np.concatenate([r_hit, r_pri]), np.vstack([J_hit, J_pri])

    for _ in range(_GN_ITER):
        r, J = residual_and_jacobian(theta)
        step, *_ = np.linalg.lstsq(J[:, cols], -r, rcond=None)
        theta[cols] += step
        if np.all(np.abs(step) <= 1e-12 * (1.0 + np.abs(theta[cols]))):
            break
    r, J = residual_and_jacobian(theta)
    t0, v0, a, o = unpack(theta)
    if not v0 > 0:
        raise DataError("axle hits: the hits do not advance along the vehicle's declared axles "
                        f"(hit times {[round(float(v), 4) for v in y]} s)")
    Jc = J[:, cols]
    dof = len(r) - len(cols)
    chi2 = float(r @ r)
    scale = max(float(n), chi2 / dof if dof > 0 else 0.0)
    cov_c = scale * np.linalg.pinv(Jc.T @ Jc)
    cov = np.zeros((3 + n_o, 3 + n_o))
    cov[np.ix_(cols, cols)] = cov_c
    r_hit = r[:D * n] * sigma_t
    o_std = tuple([0.0] + [math.sqrt(cov[2 + k, 2 + k]) for k in range(1, n)]) if free_o \
        else (0.0,) * n
    return HitFit(float(t0), math.sqrt(cov[0, 0]), float(v0), math.sqrt(cov[1, 1]),
                  float(np.sqrt(np.mean(r_hit**2))), float(np.max(np.abs(r_hit))),
                  tuple(float(v) for v in o), dof, float(a), math.sqrt(cov[2, 2]), o_std,
                  accelerate, float(cov[1, 2]))


def measure_vehicle(vehicle: Vehicle, detectors: list[AxleDetector], times: np.ndarray,
                    dt: float) -> VehicleFromHits:
    """Measure one vehicle from its hits (module docstring).

    Parameters
    ----------
    vehicle : Vehicle
        As declared.
    detectors : list of AxleDetector
        Sorted by x.
    times : numpy.ndarray
        Hit times, s: one row per detector, one column per axle (in the order of the declared
        offsets).
    dt : float
        The hits' sample interval, s (σ_t = Δt/√12).

    Returns
    -------
    VehicleFromHits

    Raises
    ------
    DataError
        One detector and no two axles at different offsets; spacings that cannot be the
        declared vehicle's (beyond ``SPACING_LIMIT_M``/``SPACING_LIMIT_REL``); hits that do
        not advance; a speed outside ``SPEED_RANGE``. Errors name the numbers that disagree.
    """
    x = np.array([d.x for d in detectors])
    order = sorted(vehicle.axles, key=lambda a: a.offset)
    offsets = np.array([a.offset for a in order])
    sigma_t = dt / math.sqrt(12.0)
    notes: list[str] = []
    n = len(offsets)
    if len(detectors) >= 2:
        method = "two detectors" if len(detectors) == 2 else f"{len(detectors)} detectors"
    elif n >= 2 and np.ptp(offsets) > 0:
        method = "one detector and the declared axle spacings"
        if n == 2:
            notes.append(f"vehicle {vehicle.id}: one detector and {n} axles: the "
                         "speed follows from the declared spacing with nothing to check it "
                         "against (a second detector would)")
    else:
        raise DataError(f"vehicle {vehicle.id}: one axle detector ({PREFIX}{detectors[0].id}) "
                        "and no two axles at different offsets: the speed cannot be measured "
                        "(add a second [[axle_detectors]] or declare the axles)")
    # Is it the declared vehicle? The spacings the hits give on their own (two detectors), or
    # the declared ones scaled to the hits (one): the declared spacings' σ is a tape's, not a
    # different lorry's, so they must not pull the answer to this question.
    if len(detectors) >= 2:
        alone = fit_geometry(x, times, offsets, math.inf, sigma_t, accelerate=False).spacings
    else:
        scaled = fit_geometry(x, times, offsets, 0.0, sigma_t, accelerate=False)
        alone = tuple(float(scaled.speed * (times[0, k] - times[0, 0])) for k in range(n))
    # A spacing is the gap from one axle to the next, as a weighing sheet lists them.
    gaps_m, gaps_d = np.diff(alone), np.diff(offsets)
    off = [abs(m - d) > max(SPACING_LIMIT_M, SPACING_LIMIT_REL * d)
           for m, d in zip(gaps_m, gaps_d)]
    if any(off):
        k = off.index(True)
        meas = ", ".join(f"{s:.2f}" for s in alone[1:])
        decl = ", ".join(f"{o:.2f}" for o in offsets[1:])
        raise DataError(
            f"vehicle {vehicle.id}: the axle hits do not match its declared axles: spacings "
            f"from the front axle {meas} m measured, {decl} m declared (hits "
            f"{', '.join(PREFIX + d.id for d in detectors)}; the spacing of axles {k + 1} and "
            f"{k + 2} is {gaps_m[k]:.2f} m measured, {gaps_d[k]:.2f} m declared, more than the "
            f"max({SPACING_LIMIT_M:g} m, {SPACING_LIMIT_REL:.0%}) a tape and tyres can "
            "explain): is it the declared vehicle?")
    # One detector with two axles: the spacing is the speed's scale, nothing to fit it from.
    std = vehicle.spacing_std if (len(detectors) >= 2 or n > 2) else 0.0
    fit = fit_geometry(x, times, offsets, std, sigma_t, accelerate=False)
    if len(detectors) >= 2 and n >= 2:
        acc = fit_geometry(x, times, offsets, std, sigma_t, accelerate=True)
        # kept when resolved; otherwise its σ says what the hits allow (the loop's tolerance)
        fit = acc if abs(acc.acceleration) > K_ACCEL * acc.acceleration_std else \
            replace(fit, acceleration_std=acc.acceleration_std)
    lo, hi = SPEED_RANGE
    if not lo <= fit.speed <= hi:
        raise DataError(f"vehicle {vehicle.id}: speed from the axle hits {fit.speed:.4g} m/s is "
                        f"outside [{lo}, {hi}] m/s: check the detector positions")
    return VehicleFromHits(vehicle.id, tuple(d.id for d in detectors), method, fit,
                           vehicle.speed, vehicle.entry_time, tuple(float(o) for o in offsets),
                           dt, tuple(notes), std)


def placed_vehicle(vehicle: Vehicle, m: VehicleFromHits) -> Vehicle:
    """The vehicle on its measured geometry.

    Parameters
    ----------
    vehicle : Vehicle
        As declared.
    m : VehicleFromHits
        Its measurement.

    Returns
    -------
    Vehicle
        With the measured speed (m/s), entry time (s), acceleration (m/s²) and axle offsets
        (m).
    """
    by_offset = sorted(range(len(vehicle.axles)), key=lambda k: vehicle.axles[k].offset)
    axles = list(vehicle.axles)
    for rank, k in enumerate(by_offset):
        axles[k] = replace(axles[k], offset=m.fit.spacings[rank])
    return replace(vehicle, speed=m.fit.speed, entry_time=m.fit.entry_time,
                   acceleration=m.fit.acceleration, axles=tuple(axles))


def measure_vehicles(site: SiteConfig, t: np.ndarray, channels: dict[str, np.ndarray],
                     hits: dict[str, tuple[np.ndarray, float]] | None = None
                     ) -> AxleHitMeasurement | None:
    """The site's vehicles measured from the record's ``h:`` columns (None without any), and
    the site with those vehicles on their measured geometry (:func:`placed_vehicle`).

    ``hits``: channel → (arrival times in s on t, the detector's own sample interval in s),
    for a detector recorded on a finer grid than t (:mod:`pipeline.core.daqfiles.merge`, which
    places each leading edge as a detector firing at or after the arrival); its flags in
    ``channels`` are then not used, and Δt of the fit is the coarsest detector's.

    Parameters
    ----------
    site : SiteConfig
    t : numpy.ndarray
        Sample times, s, uniform.
    channels : dict of str to numpy.ndarray
        The record's columns; the ``h:`` ones are read.
    hits : dict of str to (numpy.ndarray, float), optional
        As above.

    Returns
    -------
    AxleHitMeasurement or None
        None when the record has no ``h:`` column.

    Raises
    ------
    DataError
        An ``h:`` channel with no ``[[axle_detectors]]`` of its id, hits without a declared
        vehicle, a detector counting another number of hits than the vehicles have axles, or
        as :func:`measure_vehicle`.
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

    def arrivals(d) -> np.ndarray:
        if PREFIX + d.id not in given:
            return hit_times(t, channels[PREFIX + d.id], PREFIX + d.id, d.fires)
        times, own_dt = given[PREFIX + d.id]
        # the merge placed the edges as at_or_after (t[i] − Δt/2): a nearest-sample detector's
        # arrival is the edge's own sample
        return np.asarray(times, dtype=float) + (0.5 * own_dt if d.fires == "nearest" else 0.0)

    hits = {d.id: arrivals(d)
            for d in detectors}
    vehicles = sorted(site.vehicles, key=lambda v: v.entry_time)
    n_axles = sum(len(v.axles) for v in vehicles)
    for d in detectors:
        if len(hits[d.id]) != n_axles:
            who = ", ".join(f"{v.id} ({len(v.axles)})" for v in vehicles)
            # A campaign's site file declares every lorry: one record is one of them.
            one = ("; a record of one of them: identify --vehicle ID"
                   if len(vehicles) > 1 else "")
            raise DataError(f"channel {PREFIX}{d.id}: {len(hits[d.id])} axle hits, but the "
                            f"site's vehicles have {n_axles} axles in all: {who}{one}")
    measured, placed, first = [], {}, 0
    for v in vehicles:
        n = len(v.axles)
        times = np.array([hits[d.id][first:first + n] for d in detectors])
        first += n
        m = measure_vehicle(v, detectors, times, dt)
        measured.append(m)
        placed[v.id] = placed_vehicle(v, m)
    site = replace(site, vehicles=tuple(placed[v.id] for v in site.vehicles))
    return AxleHitMeasurement(site, tuple(measured))
