"""The fundamental frequency measured in the free vibration after a passage (docs/method.md §7.2).

The loop's low-pass cut-off follows the lower of the model's f₁ and this measured one, so a
wrong measurement sets how much of the record the residual sees. It is therefore used only when
it is a real peak inside its search band: a maximum on the band's edge is the tail of something
outside the band (a quasi-static trend, too little free vibration), not the fundamental.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BAND = (0.4, 2.5)  # search band for the measured f₁, × the model's f₁
MIN_PERIODS = 3.0  # model periods of free vibration needed
PEAK_RATIO = 10.0  # the peak must stand this far above the band's median power


@dataclass(frozen=True)
class MeasuredF1:
    """hz: the measured fundamental (Hz), None when not used; note: why not (empty if used)."""

    hz: float | None
    note: str = ""


def measured_f1(t: np.ndarray, y: np.ndarray, t_left: float, t_end: float,
                f1_model: float) -> MeasuredF1:
    """Fundamental frequency (Hz) of the free vibration after the last load left (``t_left``,
    s) up to ``t_end`` (s): the peak of the summed power spectrum of the channels ``y``
    (n_t, n_s) in ``BAND``·f1_model. Not used (``hz`` None, with the reason) when the record
    after the load is shorter than ``MIN_PERIODS`` model periods, when the peak does not stand
    ``PEAK_RATIO``× above the median, or when it lies on an edge of the band."""
    sel = (t > t_left) & (t <= t_end)
    have = sel.sum() * (t[1] - t[0])
    if have < MIN_PERIODS / f1_model:
        return MeasuredF1(None, f"{have:.2f} s of free vibration after the load left, fewer "
                                f"than {MIN_PERIODS:g} model periods ({MIN_PERIODS / f1_model:.2f} s)")
    seg = y[sel] - y[sel].mean(axis=0)
    n = 8 * len(seg)
    spec = np.abs(np.fft.rfft(seg * np.hanning(len(seg))[:, None], n, axis=0)) ** 2
    f = np.fft.rfftfreq(n, t[1] - t[0])
    band = (f >= BAND[0] * f1_model) & (f <= BAND[1] * f1_model)
    power = spec.sum(axis=1)[band]
    if power.size < 3 or power.max() < PEAK_RATIO * np.median(power):
        return MeasuredF1(None, "no spectral peak in the free vibration")
    k = int(np.argmax(power))
    if k == 0 or k == power.size - 1:
        return MeasuredF1(None, f"the spectral maximum ({f[band][k]:.3g} Hz) is on the edge of "
                                f"the search band {BAND[0]:g}–{BAND[1]:g} × f1 of the model")
    return MeasuredF1(float(f[band][k]))
