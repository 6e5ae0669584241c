"""A campaign's series of passages: the environmental trend of EI, combined and per sensor
(docs/method.md §8).

Each passage contributes its EI with σ (after the loop where it was closed), its time (hour of
day, UTC) and, when known, its temperature (°C), and every sensor's own EI with σ. The trend
(:func:`pipeline.loop.trend.fit_environmental_trend`) is fitted against temperature when every
passage has one, else against the time of day; the same covariate for the combined EI and every
sensor, so their results compare. Failed passages are counted, not fitted.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from pipeline.loop.trend import T_REF_DEFAULT, TrendFit, fit_environmental_trend

MIN_PASSAGES = 4  # the trend's own minimum


@dataclass(frozen=True)
class SeriesPoint:
    """One identified passage: EI and σ (N m²), hour of day (h, UTC), temperature (°C or
    None), and each sensor's EI and σ (N m²) by sensor id."""

    EI: float
    EI_std: float
    hour: float
    T: float | None = None
    per_sensor: dict[str, tuple[float, float]] = field(default_factory=dict)
    EI_std_calibration: float = 0.0  # N m², the sensors' calibration share of EI_std


@dataclass(frozen=True)
class SeriesFit:
    """The series: the covariate used, the combined trend, each sensor's trend (sensors with
    an EI in at least MIN_PASSAGES passages), and notes (why a fit was not made)."""

    n_points: int
    covariate: str | None
    combined: TrendFit | None
    per_sensor: dict[str, TrendFit]
    notes: tuple[str, ...] = ()

    def to_json(self) -> dict:
        return {"n_identified": self.n_points, "covariate": self.covariate,
                "combined": None if self.combined is None else _trend_json(self.combined),
                "per_sensor": {k: _trend_json(v) for k, v in self.per_sensor.items()},
                "notes": list(self.notes)}


def _trend_json(fit: TrendFit) -> dict:
    out = fit.to_json()
    out["corrected"] = [float(x) for x in fit.corrected]
    return out


def fit_series(points: list[SeriesPoint], *, T_ref: float = T_REF_DEFAULT) -> SeriesFit:
    """The environmental trend of the series (module docstring). Fewer than MIN_PASSAGES
    points give no fit and a note saying so."""
    n = len(points)
    if n < MIN_PASSAGES:
        return SeriesFit(n, None, None, {}, ((f"{n} passage(s) identified: a trend needs at "
                                             f"least {MIN_PASSAGES}"),))
    notes = []
    use_T = all(p.T is not None for p in points)
    if not use_T:
        missing = sum(p.T is None for p in points)
        notes.append(f"{missing} of {n} passages have no temperature (no T in the manifest, "
                     "no T: channel): the trend is fitted against the time of day")
    covariate = "temperature" if use_T else "time_of_day"

    def fit(EI, sd, idx) -> TrendFit:
        sel = [points[i] for i in idx]
        if use_T:
            return fit_environmental_trend(EI, sd, temperature=[p.T for p in sel], T_ref=T_ref)
        return fit_environmental_trend(EI, sd, hours=[p.hour for p in sel])

    # The sensors' calibration is the same in every passage: the trend is fitted to the
    # noise part of each σ, and the calibration part added to EI_ref as a systematic term
    # (pipeline/identification/calibration.py), not divided by √n.
    sd = np.array([p.EI_std for p in points])
    cal = np.array([p.EI_std_calibration for p in points])
    combined = fit(np.array([p.EI for p in points]),
                   np.sqrt(np.maximum(sd**2 - cal**2, (1e-3 * sd) ** 2)), range(n))
    if np.any(cal > 0):
        rel = float(np.mean(cal / np.array([p.EI for p in points])))
        combined = replace(combined, EI_ref_std=float(np.hypot(combined.EI_ref_std,
                                                               rel * combined.EI_ref)))
        notes.append(f"EI_ref's σ includes the sensors' calibration, {rel:.3%} of EI, as a "
                     "systematic term (the same in every passage)")
    per_sensor = {}
    sensors = sorted({s for p in points for s in p.per_sensor})
    for sid in sensors:
        idx = [i for i, p in enumerate(points) if sid in p.per_sensor]
        if len(idx) < MIN_PASSAGES:
            notes.append(f"sensor {sid}: in {len(idx)} passage(s), no trend fitted")
            continue
        per_sensor[sid] = fit(np.array([points[i].per_sensor[sid][0] for i in idx]),
                              np.array([points[i].per_sensor[sid][1] for i in idx]), idx)
    return SeriesFit(n, covariate, combined, per_sensor, tuple(notes))
