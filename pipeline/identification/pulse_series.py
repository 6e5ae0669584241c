"""A hammer series: several pulses on one force channel in one record, each identified on its
own and combined by inverse variance.

A hammer or drop-weight test repeats the blow: the record holds pulses k = 1 … n of the same
pulse (site ``[[pulses]]``: one position x, one force channel), each followed by the structure's
free vibration, which must have decayed before the next blow. Each pulse is found on the force
channel (|F − baseline| above 5σ of the record's first quiet stretch, runs closer than
``MIN_GAP_S`` merged), the record is cut ``pre_window`` + ``CUT_MARGIN_S`` before each blow
after the first (so each piece holds its blow's quiet data, and the free vibration of the
previous blow up to there), and every piece is identified by :func:`~pipeline.identification.record.identify_passage` (its own window, baseline
and noise, the force integrated over the pulse's own support). The EIs are combined as

    EI = Σ wₖ EIₖ / Σ wₖ,  wₖ = 1/σₖ²,  σ_EI = (Σ wₖ)^(-1/2),

with χ² = Σ wₖ (EIₖ − EI)² on n − 1 degrees of freedom as the consistency check of the blows
(docs/method.md §3.2 for one pulse).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from pipeline.core.errors import BridgeidError, DataError
from pipeline.core.site.config import SiteConfig
from pipeline.identification.estimate import combine
from pipeline.identification.integrals import fit_baseline
from pipeline.identification.record import MIN_QUIET, Identification, identify_passage

MIN_GAP_S = 1.0
"""s: force runs closer than this belong to one blow (a hammer's bounce)."""
CUT_MARGIN_S = 1.0
"""s before a blow's quiet window (pre_window before it) where the previous piece ends."""


@dataclass(frozen=True)
class PulseSeries:
    """The combined EI (N m²) and its standard uncertainty, χ² of the blows about it (n − 1
    degrees of freedom), the pulse times (s, peak of |F − baseline|) and each blow's own
    identification."""

    EI: float
    EI_std: float
    chi2: float
    dof: int
    pulse_times: list[float]
    pulses: list[Identification] = field(default_factory=list)

    def to_json(self) -> dict:
        return {"EI": self.EI, "EI_std": self.EI_std, "EI_unit": "N m^2", "chi2": self.chi2,
                "dof": self.dof, "pulse_times": self.pulse_times,
                "pulses": [p.to_json() for p in self.pulses]}


def pulse_peaks(t: np.ndarray, F: np.ndarray, *, channel: str = "") -> list[int]:
    """Sample index of each blow's peak |F − baseline| (baseline and σ from the record's first
    MIN_QUIET … 5 % of samples, which must be quiet)."""
    n_quiet = max(MIN_QUIET, len(t) // 20)
    base = fit_baseline(t[:n_quiet], F[:n_quiet], float(t[0]), channel=channel)
    dev = np.abs(np.asarray(F, float) - base.offset)
    on = np.flatnonzero(dev > max(5.0 * base.sigma, 1e-3 * float(dev.max())))
    if on.size == 0:
        raise DataError(f"channel {channel}: no pulse above 5σ of its quiet start")
    dt = float(t[1] - t[0])
    runs = np.split(on, np.flatnonzero(np.diff(on) * dt > MIN_GAP_S) + 1)
    return [int(r[np.argmax(dev[r])]) for r in runs]


def identify_pulse_series(site: SiteConfig, t: np.ndarray,
                          channels: dict[str, np.ndarray]) -> PulseSeries:
    """Identify every blow of the site's one pulse in the record (t in s; channels as for
    identify_passage) and combine them by inverse variance (module docstring)."""
    if len(site.pulses) != 1 or site.vehicles:
        raise DataError("a pulse series needs a site with exactly one [[pulses]] entry and no "
                        f"vehicles (got {len(site.pulses)} pulses, {len(site.vehicles)} "
                        "vehicles)")
    t = np.asarray(t, dtype=float)
    channel = site.pulses[0].channel
    if channel not in channels:
        raise DataError(f"pulse {site.pulses[0].id}: its force channel {channel} is not in "
                        "the data")
    peaks = pulse_peaks(t, channels[channel], channel=channel)
    lead = site.identify.pre_window + CUT_MARGIN_S
    cuts = [0, *(int(np.searchsorted(t, t[i] - lead)) for i in peaks[1:]), len(t)]
    if any(t[b] - t[a] <= lead for a, b in itertools.pairwise(peaks)):
        raise DataError(f"channel {channel}: blows at {', '.join(f'{t[i]:.3f}' for i in peaks)} "
                        f"s; each needs {lead:g} s (pre_window + {CUT_MARGIN_S:g} s) after "
                        "the previous one's")
    results = []
    for k, (a, b) in enumerate(itertools.pairwise(cuts)):
        try:
            results.append(identify_passage(site, t[a:b], {c: y[a:b] for c, y in
                                                           channels.items()}, modal_terms=()))
        except BridgeidError as exc:
            raise type(exc)(f"pulse {k + 1} of {len(peaks)} (at {t[peaks[k]]:.3f} s): "
                            f"{exc}") from exc
    EI_k = np.array([r.EI for r in results])
    sd_k = np.array([r.EI_std for r in results])
    EI, EI_std = combine(EI_k, sd_k)
    chi2 = float(np.sum((EI_k - EI) ** 2 / sd_k**2)) if np.all(sd_k > 0) else 0.0
    return PulseSeries(EI, EI_std, chi2, len(results) - 1, [float(t[i]) for i in peaks],
                       results)
