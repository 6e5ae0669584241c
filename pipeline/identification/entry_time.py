"""When the declared vehicles entered, from the response itself (no axle detector, no position
channel): the shift of their quasi-static response that best matches the measured one.

W₀, and so EI, do not depend on the entry time, but the time-domain shape does: a vehicle placed
at the response's onset (later than its entry) is still on the structure when the response has
decayed, and the closed loop would see the misplacement as a ``time_lag``.

The estimate is a matched filter, as a B-WIM system times a vehicle without axle detectors.
With the declared axle loads P_a, lateral factors η_a, speeds v_a and axle offsets d_a, the
quasi-static response of sensor j to vehicles entering at t = 0 is the template

    p_j(t) = Σ_a η_a P_a · G_j(v_a (t − τ_a) − d_a)      (G_j: influence line)

and the entry time T maximises Σ_j ⟨y_j, p_j(· − T)⟩² / (‖p_j‖² σ_j²): each sensor's amplitude
is free (a gauge's share, gain or a wrong EI do not bias the time) and each sensor is weighed by
its noise σ_j. The correlation is taken for every shift at once by FFT on block means of the
record at MATCH_RATE_HZ and refined by a parabola through the peak, over the entries that put
the vehicle on the structure at the onset.

The measured response is dynamic and the template is not: the free vibration set off at the
entry and the damping's lag would place the vehicle late. So, when the site declares its design
EI (which gives f₁), the record is low-passed at FC_RATIO·f₁ (zero-phase) before the match, and
the template carries the first-order damping correction of the closed loop's forward model
(:mod:`pipeline.loop.forward`)

    p_j(t) −= Σ_n ψ_jn (2ζ/ω_n³) ṗ_n(t)        (ψ_jn: sensor j's reading of mode n,
                                                 p_n = φ_nᵀ f(t): the modal load)

Without a design EI the plain template is matched. How close the estimate comes is measured in
``tests/test_entry_time.py``.
"""

from __future__ import annotations

import numpy as np
import scipy.signal
from scipy.fft import irfft, next_fast_len, rfft

from pipeline.core.site.config import SiteConfig
from pipeline.structure.beam import Beam, eigenmodes, path_response
from pipeline.structure.influence import (
    InfluenceLine,
    clamped_end_moment,
    influence_lines,
    sensor_load_vectors,
)
from pipeline.structure.site_model import site_beam

#: The match runs on block means of the record down to this rate at most (Hz): the template is
#: smooth on the scale of a sample there, and the parabola through the peak places the entry
#: between samples; the cost no longer grows with the DAQ's rate.
MATCH_RATE_HZ = 200.0

#: Low-pass cut-off of the record before the match, as a fraction of f₁ (the closed loop's).
FC_RATIO = 0.5
#: Butterworth order of that low-pass (applied forwards and backwards).
LP_ORDER = 4
#: Record filtered beyond the matched segment, each side: periods of the low-pass cut-off.
EDGE_PERIODS = 3.0
#: Modes in the template's damping correction.
N_MODES = 3

_TEMPLATES: dict[tuple[int, float, int],
                 tuple[SiteConfig, np.ndarray, list[str], float | None]] = {}


def _template(site: SiteConfig, rate_hz: float, q: int
              ) -> tuple[np.ndarray, list[str], float | None]:
    """(n_sensors, K) response to the declared vehicles entering at t = 0 (the first declared
    one; the others at their declared delays), at the centres of blocks of ``q`` samples at
    ``rate_hz``, the channel name of each row, and f₁ (Hz) of the design structure (None
    without a design EI: then the response is the quasi-static one alone). Cached per site and
    rate: it depends on nothing the passage measured."""
    key = (id(site), float(rate_hz), q)
    hit = _TEMPLATES.get(key)
    if hit is not None and hit[0] is site:
        return hit[1], hit[2], hit[3]
    designed = site.structure.EI_design is not None
    beam = site_beam(site)  # at the design EI (1 without one: the shape is the same)
    lines = influence_lines(beam, list(site.sensors))
    U = np.stack([ln.u for ln in lines], axis=1)
    L = site.structure.length
    first = min(v.entry_time for v in site.vehicles)
    end = max(v.entry_time - first + (L + v.length) / v.speed for v in site.vehicles)
    t = (np.arange(int(np.ceil(end * rate_hz / q)) + 1) * q + 0.5 * (q - 1)) / rate_hz
    P = np.zeros((len(lines), t.size))
    modes = eigenmodes(beam, min(N_MODES, beam.n_dof - 2)) if designed else None
    pm = np.zeros((t.size, 0 if modes is None else modes.omega.size))
    for v in site.vehicles:
        for a in v.axles:
            s = v.speed * (t - (v.entry_time - first)) - a.offset
            on = np.flatnonzero((s >= 0.0) & (s <= L))
            if not on.size:
                continue
            load = v.lateral_factor * a.load
            P[:, on] += load * path_response(beam, s[on], np.ones(on.size), U).T
            _add_gauge_terms(P, beam, lines, s[on], on, load)
            if modes is not None:
                pm[on] += load * path_response(beam, s[on], np.ones(on.size), modes.shapes)
    f1 = None
    if modes is not None:
        Q, _ = sensor_load_vectors(beam, list(site.sensors))
        psi = Q.T @ modes.shapes  # (n_sensors, n_modes): each sensor's reading of each mode
        zeta = site.structure.damping_ratio
        # (t has two samples at least: the crossing takes a time > 0)
        P -= (np.gradient(pm, q / rate_hz, axis=0)
              @ ((2.0 * zeta / modes.omega**3)[:, None] * psi.T)).T
        f1 = float(modes.omega[0] / (2.0 * np.pi))
    names = [s.channel for s in site.sensors]
    if len(_TEMPLATES) > 16:
        _TEMPLATES.clear()
    _TEMPLATES[key] = (site, P, names, f1)
    return P, names, f1


def _add_gauge_terms(P: np.ndarray, beam: Beam, lines: list[InfluenceLine], s: np.ndarray,
                     on: np.ndarray, load: float) -> None:
    """A strain gauge's local term (pipeline/structure/influence.py) at samples ``on``."""
    for j, line in enumerate(lines):
        if line.corr_scale:
            P[j, on] += load * line.corr_scale * clamped_end_moment(beam, line.element,
                                                                    line.end, s)


def _lowpass(f1_hz: float | None, rate_hz: float, y: np.ndarray) -> np.ndarray:
    """``y`` (rows) low-passed at FC_RATIO·f₁, zero-phase; as it is when f₁ is unknown, the
    cut-off is not below the match rate's Nyquist band or ``y`` is too short to pad."""
    if f1_hz is None or not FC_RATIO * f1_hz < 0.45 * rate_hz:
        return y
    sos = scipy.signal.butter(LP_ORDER, FC_RATIO * f1_hz, fs=rate_hz, output="sos")
    if y.shape[-1] <= 3 * (2 * sos.shape[0] + 1):
        return y
    return scipy.signal.sosfiltfilt(sos, y, axis=-1)


def _block_means(y: np.ndarray, q: int) -> np.ndarray:
    """Means of consecutive blocks of q samples (the last partial block dropped)."""
    n = y.size // q
    return y[:n * q].reshape(n, q).mean(axis=1) if q > 1 else y


def entry_from_response(site: SiteConfig, rate_hz: float, channels: dict[str, np.ndarray],
                        n_pre: int, onset: int) -> float | None:
    """The entry time of the first declared vehicle, matched from the response.

    Parameters
    ----------
    site : SiteConfig
        The site with its declared vehicles (loads, speeds, lanes).
    rate_hz : float
        The sample rate of ``channels``, Hz.
    channels : dict of str to ndarray
        Response channels (``w:``/``e:``, SI units), one rate.
    n_pre : int
        Quiet samples before the passage (the noise σ of each sensor is taken there).
    onset : int
        The sample at which the response rose above the noise.

    Returns
    -------
    float or None
        s from the first sample of ``channels``; None when no sensor's template and the
        record overlap (nothing to match).
    """
    if not site.vehicles:
        return None
    q = max(1, int(rate_hz // MATCH_RATE_HZ))
    P, names, f1 = _template(site, rate_hz, q)
    K = P.shape[1]
    onset_c = onset // q  # the block holding the onset
    lo, hi = onset_c - (K - 1), onset_c  # the vehicle is on the structure at the onset
    used = [(p, channels[name]) for p, name in zip(P, names)
            if name in channels and float(p @ p) > 0.0]
    if not used:
        return None
    n = min(y.size for _, y in used) // q
    # Only the record the template can cover at the shifts searched enters the match.
    a, b = max(0, lo), min(n, hi + K)
    if b <= a:
        return None
    # The low-pass runs over a margin of record either side (what there is of it), so that its
    # edges, where it is not zero-phase, stay off the segment matched.
    margin = 0 if f1 is None else int(np.ceil(EDGE_PERIODS / (FC_RATIO * f1) * rate_hz / q))
    a2, b2 = max(0, a - margin), min(n, b + margin)
    rows, segments, sigmas = [], [], []
    for p, y in used:
        quiet = y[:n_pre] if n_pre >= 8 else y[:1]
        quiet_c = _block_means(quiet, q)  # σ of a block mean: the noise the match sees
        sigmas.append(float(np.std(quiet_c)) if quiet_c.size >= 8 else 0.0)
        segments.append(_block_means(y[a2 * q:b2 * q], q) - np.median(quiet))
        rows.append(p)
    Y = _lowpass(f1, rate_hz / q, np.stack(segments))[:, a - a2:b - a2]
    T = np.stack(rows)
    m = next_fast_len(Y.shape[1] + K - 1, real=True)
    # Full correlation of the segment with each template (a convolution with it reversed):
    # index i is the shift a + i − (K − 1) on the whole record.
    c = irfft(rfft(Y, m, axis=1) * rfft(T[:, ::-1], m, axis=1), m, axis=1)[:, :Y.shape[1] + K - 1]
    e = np.stack([_overlap_energy(t, b - a) for t in T])
    w = np.array([1.0 / sg**2 if sg > 0 else 1.0 for sg in sigmas])[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        score = np.sum(np.where(e > 0.0, c**2 / e, 0.0) * w, axis=0)
    K_eff = K - a  # so that k below is the shift on the whole record
    k = np.arange(score.size) - (K_eff - 1)
    inside = (k >= lo) & (k <= hi)
    if not inside.any():
        return None
    i = int(np.flatnonzero(inside)[np.argmax(score[inside])])
    delta = 0.0
    if 0 < i < score.size - 1 and inside[i - 1] and inside[i + 1]:
        s0, s1, s2 = score[i - 1], score[i], score[i + 1]
        den = s0 - 2.0 * s1 + s2
        if den < 0.0:
            delta = float(np.clip(0.5 * (s0 - s2) / den, -0.5, 0.5))
    return (k[i] + delta) * q / rate_hz


def _overlap_energy(p: np.ndarray, n: int) -> np.ndarray:
    """Σ p[m]² over the template samples that fall on the record (0 ≤ k + m < n), for each
    shift k = i − (K − 1) of the full correlation."""
    K = p.size
    cs = np.concatenate([[0.0], np.cumsum(p**2)])
    k = np.arange(n + K - 1) - (K - 1)
    first = np.clip(-k, 0, K)
    last = np.clip(n - k, 0, K)
    return cs[last] - cs[np.minimum(first, last)]
