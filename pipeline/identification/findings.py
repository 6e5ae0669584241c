"""Declared against measured: where a passage's own measurements contradict the site file.

The identification uses a measured track ``x:<vehicle>`` or a measured axle load ``F:<axle>``
wherever one exists, so a wrong declared speed or load does not bias EI; but the user must learn
that the site file was wrong (a truck that braked, a lorry heavier than its weighbridge ticket).
Each comparison below is a *finding* when the discrepancy exceeds ``K_SIGMA`` standard
uncertainties of the measured value *and* the declared value's own precision (``DECLARED_REL``
of it: site files give speeds and loads to two or three digits).

What is measured (SI units)
---------------------------
Track ``x:<vehicle>`` (front-axle position, m; on the structure while 0 ≤ x ≤ L + vehicle length):

* entry and exit times t_in, t_out: where x crosses 0 and L + length (linear interpolation);
  σ_t = σ_x / v at the crossing;
* speed at entry and at exit, v_in and v_out: least-squares slope of x(t) over the first and the
  last ``END_FRACTION`` of the crossing (≥ 5 samples), σ from the fit's residual scatter;
* mean speed v̄ = (L + length) / (t_out − t_in), σ from σ_t of both crossings;
* mean acceleration ā = (v_out − v_in) / (t_mid,out − t_mid,in) between the two end fits.

The position noise σ_x is the residual scatter of the end fits, floored at ``SIGMA_X_FLOOR``
(a simulated track is exact; no position sensor is).

Findings: ``speed`` (v̄ against the declared speed), ``acceleration`` (ā against 0: the site file
declares a constant speed; the entry and exit speeds are given), ``entry_time`` (t_in against the
declared entry_time).

Axle load ``F:<axle>`` (N): its mean over the vehicle's crossing against the declared static
load, σ of the mean from the scatter with the effective number of independent samples of an AR(1)
process, n_eff = n (1 − ρ₁) / (1 + ρ₁) (the dynamic load is correlated over many samples).
Finding ``axle_load``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.site.config import SiteConfig

K_SIGMA = 3.0
"""A discrepancy is a finding beyond this many standard uncertainties of the measured value."""
DECLARED_REL = 0.005
"""... and beyond this fraction of the declared value (its own precision in a site file)."""
END_FRACTION = 0.1
"""Share of the crossing at each end over which the entry and exit speeds are fitted."""
SIGMA_X_FLOOR = 1e-3
"""m: the smallest position noise assumed for a track."""


@dataclass(frozen=True)
class Finding:
    """A declared value the measurements contradict: ``kind`` of ``subject`` (vehicle or axle
    id), the declared and measured values with the measured value's standard uncertainty, in
    ``unit``; ``text`` says it in one line."""

    kind: str
    subject: str
    declared: float
    measured: float
    std: float
    unit: str
    text: str

    def to_json(self) -> dict:
        return {"kind": self.kind, "subject": self.subject, "declared": self.declared,
                "measured": self.measured, "std": self.std, "unit": self.unit,
                "text": self.text}


def _significant(declared: float, measured: float, std: float) -> bool:
    diff = abs(measured - declared)
    return diff > K_SIGMA * std and diff > DECLARED_REL * max(abs(declared), 1e-12)


def _crossing(t: np.ndarray, x: np.ndarray, level: float) -> float | None:
    """First time x(t) reaches ``level`` going up (linear interpolation), or None."""
    above = np.flatnonzero(x >= level)
    if above.size == 0 or above[0] == 0:
        return None
    i = int(above[0])
    return float(t[i - 1] + (level - x[i - 1]) * (t[i] - t[i - 1]) / (x[i] - x[i - 1]))


def _slope(t: np.ndarray, x: np.ndarray) -> tuple[float, float, float, float]:
    """(slope, its σ, residual σ, mean t) of a straight-line least-squares fit."""
    tm = float(t.mean())
    A = np.column_stack([np.ones_like(t), t - tm])
    coef, *_ = np.linalg.lstsq(A, x, rcond=None)
    res = x - A @ coef
    s_x = max(float(np.sqrt(res @ res / max(len(t) - 2, 1))), SIGMA_X_FLOOR)
    s_slope = s_x / float(np.sqrt(np.sum((t - tm) ** 2)))
    return float(coef[1]), s_slope, s_x, tm


def track_findings(site: SiteConfig, t: np.ndarray, channels: dict[str, np.ndarray],
                   crossing: dict[str, tuple[float, float]]) -> list[Finding]:
    """Findings from every vehicle's measured track (see the module docstring); ``crossing``
    as :func:`crossing_times` gives it."""
    out: list[Finding] = []
    L = site.structure.length
    for v in site.vehicles:
        x = channels.get(f"x:{v.id}")
        if x is None or v.id not in crossing:
            continue  # no track, or it does not hold the whole crossing: nothing to compare
        x = np.asarray(x, dtype=float)
        on = np.flatnonzero((x >= 0) & (x <= L + v.length))
        t_in, t_out = crossing[v.id]
        if on.size < 10:
            continue
        k = max(5, int(END_FRACTION * on.size))
        v_in, s_in, sx_in, tm_in = _slope(t[on[:k]], x[on[:k]])
        v_out, s_out, sx_out, tm_out = _slope(t[on[-k:]], x[on[-k:]])
        s_x = max(sx_in, sx_out)
        duration = t_out - t_in
        mean_v = (L + v.length) / duration
        s_tin, s_tout = s_x / max(v_in, 1e-9), s_x / max(v_out, 1e-9)
        s_mean_v = mean_v / duration * float(np.hypot(s_tin, s_tout))
        if _significant(v.speed, mean_v, s_mean_v):
            out.append(Finding(
                "speed", v.id, v.speed, mean_v, s_mean_v, "m/s",
                f"vehicle {v.id}: mean speed on the structure {mean_v:.3f} ± {s_mean_v:.2g} m/s "
                f"(channel x:{v.id}), declared {v.speed:g} m/s"))
        accel = (v_out - v_in) / (tm_out - tm_in)
        s_accel = float(np.hypot(s_in, s_out)) / (tm_out - tm_in)
        if _significant(0.0, accel, s_accel) and abs(v_out - v_in) > DECLARED_REL * mean_v:
            verb = "braked" if accel < 0 else "accelerated"
            out.append(Finding(
                "acceleration", v.id, 0.0, accel, s_accel, "m/s^2",
                f"vehicle {v.id} {verb} on the structure: {v_in:.2f} → {v_out:.2f} m/s (first and "
                f"last tenth of the crossing), mean "
                f"acceleration {accel:+.3f} ± {s_accel:.2g} m/s² (channel x:{v.id}); the site "
                f"file declares a constant {v.speed:g} m/s"))
        if abs(t_in - v.entry_time) > K_SIGMA * s_tin and \
                abs(t_in - v.entry_time) > 0.5 * float(np.median(np.diff(t))):
            out.append(Finding(
                "entry_time", v.id, v.entry_time, t_in, s_tin, "s",
                f"vehicle {v.id}: entered at {t_in:.3f} ± {s_tin:.2g} s (channel x:{v.id}), "
                f"declared entry_time {v.entry_time:g} s"))
    return out


def load_findings(site: SiteConfig, t: np.ndarray, channels: dict[str, np.ndarray],
                  crossing: dict[str, tuple[float, float]]) -> list[Finding]:
    """Findings from measured axle loads; ``crossing``: vehicle id → (t_in, t_out), s."""
    out: list[Finding] = []
    for v in site.vehicles:
        span = crossing.get(v.id)
        if span is None:
            continue
        on = (t >= span[0]) & (t <= span[1])
        for a in v.axles:
            F = channels.get(f"F:{a.id}")
            if F is None or on.sum() < 10:
                continue
            f = np.asarray(F, dtype=float)[on]
            mean, d = float(f.mean()), f - f.mean()
            var = float(d @ d) / (f.size - 1)
            rho = float(d[:-1] @ d[1:]) / float(d @ d) if var > 0 else 0.0
            rho = min(max(rho, 0.0), 0.999)
            n_eff = f.size * (1 - rho) / (1 + rho)
            std = float(np.sqrt(var / max(n_eff, 1.0)))
            if _significant(a.load, mean, std):
                out.append(Finding(
                    "axle_load", a.id, a.load, mean, std, "N",
                    f"axle {a.id}: mean measured load on the structure {mean:.4g} ± {std:.2g} N "
                    f"(channel F:{a.id}), declared {a.load:g} N ({mean / a.load - 1:+.1%})"))
    return out


def crossing_times(site: SiteConfig, t: np.ndarray,
                   channels: dict[str, np.ndarray]) -> dict[str, tuple[float, float]]:
    """vehicle id → (t_in, t_out), s: from its track when measured (absent when the track does
    not hold the whole crossing), else as declared."""
    L = site.structure.length
    out = {}
    for v in site.vehicles:
        x = channels.get(f"x:{v.id}")
        if x is not None:
            x = np.asarray(x, dtype=float)
            t_in, t_out = _crossing(t, x, 0.0), _crossing(t, x, L + v.length)
            if t_in is not None and t_out is not None:
                out[v.id] = (t_in, t_out)
            continue
        out[v.id] = (v.entry_time, v.entry_time + (L + v.length) / v.speed)
    return out


def findings(site: SiteConfig, t: np.ndarray, channels: dict[str, np.ndarray]) -> list[Finding]:
    """Every finding of a passage (tracks, then axle loads)."""
    t = np.asarray(t, dtype=float)
    crossing = crossing_times(site, t, channels)
    return track_findings(site, t, channels, crossing) + load_findings(site, t, channels, crossing)
