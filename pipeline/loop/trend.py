"""Effects across passages: the environmental trend of EI and the linearity check
(docs/method.md §8).

``environmental_trend``: over a series of passages EI moves with temperature (asphalt, bearings,
composite action). With a temperature per passage (°C, e.g. the mean of a ``T:<id>`` channel)

    EI_i = EI_ref + β (T_i − T_ref)

is fitted by weighted least squares (σ_i from each identification, inflated by the Birge ratio
when the scatter exceeds them) and reported as EI at the stated reference temperature T_ref
(default 20 °C). Without a temperature, the daily cycle of time of day h (hours) is used instead:

    EI_i = EI_0 + a cos(2π h_i/24) + b sin(2π h_i/24),   EI reported as the daily mean EI_0,

with the second harmonic (a₂ cos(4π h_i/24) + b₂ sin(4π h_i/24)) added when a nested F-test at
``TREND_LEVEL`` asks for it (≥ 8 passages).

The trend is kept when an F-test on the weighted fit rejects a constant EI at level
``TREND_LEVEL``: F = ((χ²₀ − χ²₁)/(k₁ − 1)) / (χ²₁/(n − k₁)) against F(k₁ − 1, n − k₁). The test
is scale-free, so σ_i that are too small (the usual case: they omit what varies between
passages) cannot make a trend out of noise, as a ΔBIC on χ² with those σ_i did (it reported a
trend whose corrected scatter was larger than the raw one). ΔBIC is still reported.

The scatter before and after is the weighted residual standard deviation of each model,
s = √(χ²/(n − k) · n/Σwᵢ) (wᵢ = 1/σᵢ²; the sample standard deviation for equal σ), relative to
|EI_ref|: never negative, and F > 1 exactly when the corrected scatter is the smaller, so a kept
trend always reduces it.

``linearity_check``: W₀ must scale with the load across passages of different weights; a
quadratic term significant at level 10⁻³ (χ² test on Δχ², one degree of freedom) exposes an
effect outside any linear library (a bearing that stiffens with load, a settling support).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.stats

from pipeline.loop.diagnose import DELTA_BIC

T_REF_DEFAULT = 20.0  # °C
LINEARITY_LEVEL = 1e-3
TREND_LEVEL = 1e-3  # F-test level at which a trend is kept


@dataclass(frozen=True)
class TrendFit:
    """Environmental trend over a series (SI units; temperature in °C, time of day in h)."""

    covariate: str  # "temperature" or "time_of_day"
    reference: float  # T_ref (°C); for time of day the daily mean is reported (reference nan)
    EI_ref: float
    EI_ref_std: float
    coefficients: dict[str, float]  # slope (N m²/°C) or cos/sin amplitudes (N m²)
    coefficients_std: dict[str, float]
    delta_bic: float
    significant: bool
    scatter_raw: float  # relative weighted std of the EIs about a constant (≥ 0)
    scatter_corrected: float  # ... of the EIs corrected to the reference (≥ 0)
    corrected: np.ndarray  # EI_i corrected to the reference (raw when not significant)
    f_stat: float = float("nan")
    p_value: float = float("nan")

    def to_json(self) -> dict:
        return {"name": "environmental_trend", "covariate": self.covariate,
                "reference": None if math.isnan(self.reference) else self.reference,
                "EI_ref": self.EI_ref, "EI_ref_std": self.EI_ref_std,
                "params": self.coefficients, "params_std": self.coefficients_std,
                "criterion": {"name": "F", "F": _finite(self.f_stat),
                              "p_value": self.p_value, "level": TREND_LEVEL,
                              "delta_bic": self.delta_bic, "bic_threshold": DELTA_BIC},
                "significant": self.significant, "scatter_raw": self.scatter_raw,
                "scatter_corrected": self.scatter_corrected}


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _wls(X: np.ndarray, y: np.ndarray, s: np.ndarray):
    A = X / s[:, None]
    b = y / s
    coef, *_ = np.linalg.lstsq(A, b, rcond=None)
    r = b - A @ coef
    chi2 = float(r @ r)
    dof = max(len(y) - X.shape[1], 1)
    cov = np.linalg.inv(A.T @ A) * max(1.0, chi2 / dof)
    return coef, cov, chi2


def fit_environmental_trend(EI, EI_std, *, temperature=None, hours=None,
                            T_ref: float = T_REF_DEFAULT) -> TrendFit:
    """Fit the trend of EI (N m², per passage, with σ) against temperature (°C) or, when no
    temperature is given, time of day (h). Needs ≥ 4 passages."""
    EI = np.asarray(EI, float)
    s = np.asarray(EI_std, float)
    if len(EI) < 4:
        raise ValueError(f"a trend needs ≥ 4 passages, got {len(EI)}")
    s = np.where(s > 0, s, np.max(s) if np.any(s > 0) else 1e-6 * np.abs(EI).mean())
    n = len(EI)
    X0 = np.ones((n, 1))
    _, _, chi2_0 = _wls(X0, EI, s)
    if temperature is not None:
        T = np.asarray(temperature, float)
        X = np.column_stack([np.ones(n), T - T_ref])
        names, ref, cov_name = ["slope"], float(T_ref), "temperature"
    elif hours is not None:
        h = 2 * np.pi * np.asarray(hours, float) / 24.0
        X = np.column_stack([np.ones(n), np.cos(h), np.sin(h)])
        names, ref, cov_name = ["cos", "sin"], float("nan"), "time_of_day"
    else:
        raise ValueError("give temperature (°C) or hours (time of day) per passage")
    coef, cov, chi2 = _wls(X, EI, s)
    if cov_name == "time_of_day" and n - 5 >= 3:
        # A deck's daily cycle is not a pure sinusoid (it warms fast in the morning and cools
        # slowly): the second harmonic is kept when a nested F-test asks for it.
        X2 = np.column_stack([X, np.cos(2 * h), np.sin(2 * h)])
        coef2, cov2, chi2_2 = _wls(X2, EI, s)
        if chi2_2 > 0 and scipy.stats.f.sf((chi2 - chi2_2) / 2 / (chi2_2 / (n - 5)), 2,
                                           n - 5) < TREND_LEVEL:
            X, coef, cov, chi2 = X2, coef2, cov2, chi2_2
            names = names + ["cos2", "sin2"]
    k = X.shape[1]
    dbic = (chi2_0 + 1 * math.log(n)) - (chi2 + k * math.log(n))
    f_stat, p_value = _f_test(chi2_0, chi2, k, n)
    significant = p_value < TREND_LEVEL
    corrected = EI - X[:, 1:] @ coef[1:] if significant else EI.copy()
    c0, cov0, _ = _wls(X0, EI, s)
    if not significant:
        EI_ref, EI_ref_std = float(c0[0]), float(math.sqrt(cov0[0, 0]))
    else:
        EI_ref, EI_ref_std = float(coef[0]), float(math.sqrt(cov[0, 0]))
    sd = np.sqrt(np.diag(cov))
    sum_w = float(np.sum(1.0 / s**2))
    raw = math.sqrt(chi2_0 / (n - 1) * n / sum_w)
    after = math.sqrt(chi2 / (n - k) * n / sum_w) if significant else raw
    scale = abs(EI_ref) if EI_ref else 1.0
    return TrendFit(cov_name, ref, EI_ref, EI_ref_std,
                    {k: float(v) for k, v in zip(names, coef[1:])},
                    {k: float(v) for k, v in zip(names, sd[1:])}, float(dbic), bool(significant),
                    raw / scale, after / scale, corrected, f_stat, p_value)


def _f_test(chi2_0: float, chi2_1: float, k: int, n: int) -> tuple[float, float]:
    """(F, p) of the weighted fit with k parameters against a constant (module docstring)."""
    d1, d2 = k - 1, n - k
    if d2 <= 0:
        return float("nan"), 1.0
    if chi2_1 <= 0:
        return (float("inf"), 0.0) if chi2_0 > 0 else (float("nan"), 1.0)
    f = max(chi2_0 - chi2_1, 0.0) / d1 / (chi2_1 / d2)
    return float(f), float(scipy.stats.f.sf(f, d1, d2))


@dataclass(frozen=True)
class LinearityCheck:
    """W₀ against load over passages: slope through the origin, the quadratic coefficient
    relative to it (1/N·…), Δχ², p-value and the verdict."""

    slope: float
    curvature: float
    delta_chi2: float
    p_value: float
    linear: bool

    def to_json(self) -> dict:
        return {"slope": self.slope, "relative_curvature": self.curvature,
                "delta_chi2": self.delta_chi2, "p_value": self.p_value, "linear": self.linear}


def linearity_check(load, W0, W0_std) -> LinearityCheck:
    """Test W₀ = c·load against W₀ = c·load + c₂·load² (weighted; load e.g. the passages'
    load integrals A at EI = 1 or total axle loads, W₀ in m s with σ). Needs ≥ 3 passages
    of at least two different loads."""
    x = np.asarray(load, float)
    y = np.asarray(W0, float)
    s = np.asarray(W0_std, float)
    if len(x) < 3 or np.ptp(x) <= 0:
        raise ValueError("the linearity check needs ≥ 3 passages of different loads")
    c1, _, chi2_1 = _wls(x[:, None], y, s)
    c2, _, chi2_2 = _wls(np.column_stack([x, x**2]), y, s)
    # Scale-free test: Δχ² of the extra term, relative to the remaining scatter when the
    # σ are too small to explain it (Birge), with one degree of freedom.
    dof = max(len(x) - 2, 1)
    scale = max(1.0, chi2_2 / dof)
    d = max(chi2_1 - chi2_2, 0.0) / scale
    pv = float(scipy.stats.chi2.sf(d, 1))
    return LinearityCheck(float(c1[0]), float(c2[1] / c2[0]) if c2[0] else float("nan"),
                          float(d), pv, pv >= LINEARITY_LEVEL)
