"""When the declared vehicles entered, from the response itself (no axle detector, no position
channel): the shift of their quasi-static response that best matches the measured one.

Why: a stream without axle detectors knows from the data only when the response rose above the
noise (the onset), which is later than the entry by however long the vehicle took to move the
sensors that far — half a second for a lorry on a short span. W₀, and so EI, do not depend on
the entry time, but the time-domain shape does: placed at the onset, the vehicle is still on the
structure when the response has decayed (the identification refuses the window), and the
closed loop sees the misplacement as a ``time_lag``.

The estimate (a matched filter, as a B-WIM system times a vehicle without axle detectors): with
the declared axle loads P_a, lateral factors η, speeds v and relative entry times, the
quasi-static response of sensor j to vehicles entering at t = 0 is the template

    p_j(t) = Σ_a η_a P_a · G_j(v_a (t − τ_a) − d_a)      (G_j: influence line, d_a: axle offset)

and the entry time T maximises Σ_j ⟨y_j, p_j(· − T)⟩² / (‖p_j‖² σ_j²): each sensor's amplitude
is fitted freely (least squares, so a gauge's own share, gain or a wrong EI do not bias the
time), the correlation weighs each sensor by its noise σ_j. Computed for every sample shift at
once by FFT correlation, refined between samples by a parabola through the peak. The search
runs over the entries that put the vehicle on the structure at the onset.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import correlate

from pipeline.core.config import SiteConfig
from pipeline.structure.influence import influence_lines
from pipeline.structure.site_model import site_beam


def _template(site: SiteConfig, rate_hz: float) -> tuple[np.ndarray, list[str]]:
    """(n_sensors, K) quasi-static response on the sample grid to the declared vehicles
    entering at t = 0 (the first declared one; the others at their declared delays), and the
    channel name of each row."""
    beam = site_beam(site, 1.0)
    lines = influence_lines(beam, list(site.sensors))
    L = site.structure.length
    first = min(v.entry_time for v in site.vehicles)
    end = max(v.entry_time - first + (L + v.length) / v.speed for v in site.vehicles)
    t = np.arange(int(np.ceil(end * rate_hz)) + 1) / rate_hz
    P = np.zeros((len(lines), t.size))
    for v in site.vehicles:
        for a in v.axles:
            s = v.speed * (t - (v.entry_time - first)) - a.offset
            on = (s >= 0.0) & (s <= L)
            if not on.any():
                continue
            for j, line in enumerate(lines):
                P[j, on] += v.lateral_factor * a.load * line(beam, s[on])
    names = [("w:" if s.quantity == "displacement" else "e:") + s.id for s in site.sensors]
    return P, names


def entry_from_response(site: SiteConfig, rate_hz: float, channels: dict[str, np.ndarray],
                        n_pre: int, onset: int) -> float | None:
    """Entry time of the first declared vehicle, s from the first sample of ``channels``
    (response arrays, one rate; ``n_pre`` quiet samples before the window, the onset at sample
    ``onset``); None when no sensor's template and record overlap (nothing to match)."""
    if not site.vehicles:
        return None
    P, names = _template(site, rate_hz)
    K = P.shape[1]
    lo, hi = onset - (K - 1), onset  # the vehicle is on the structure at the onset
    score, used = None, 0
    for p, name in zip(P, names):
        y = channels.get(name)
        energy = float(p @ p)
        if y is None or not energy > 0.0:
            continue
        quiet = y[:n_pre] if n_pre >= 8 else y[:1]
        sigma = float(np.std(quiet)) if quiet.size >= 8 else 0.0
        # full correlation: index i is the shift k = i − (K − 1) of the template's start
        c = correlate(y - np.median(quiet), p, mode="full", method="fft")
        e = _overlap_energy(p, y.size)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(e > 0.0, c**2 / e, 0.0) / (sigma**2 if sigma > 0 else 1.0)
        score = s if score is None else score + s
        used += 1
    if not used:
        return None
    k = np.arange(score.size) - (K - 1)
    inside = (k >= lo) & (k <= hi)
    if not inside.any():
        return None
    i = int(np.flatnonzero(inside)[np.argmax(score[inside])])
    delta = 0.0
    if 0 < i < score.size - 1 and inside[i - 1] and inside[i + 1]:
        a, b, c2 = score[i - 1], score[i], score[i + 1]
        den = a - 2.0 * b + c2
        if den < 0.0:
            delta = float(np.clip(0.5 * (a - c2) / den, -0.5, 0.5))
    return (k[i] + delta) / rate_hz


def _overlap_energy(p: np.ndarray, n: int) -> np.ndarray:
    """Σ p[m]² over the template samples that fall on the record (0 ≤ k + m < n), for each
    shift k = i − (K − 1) of the full correlation."""
    K = p.size
    cs = np.concatenate([[0.0], np.cumsum(p**2)])
    k = np.arange(n + K - 1) - (K - 1)
    first = np.clip(-k, 0, K)
    last = np.clip(n - k, 0, K)
    return cs[last] - cs[np.minimum(first, last)]
