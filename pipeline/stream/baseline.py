"""Baseline (offset, drift) and noise model from quiet data, for the integral W (docs/method.md §5.1).

What is implemented
-------------------
- Least-squares fit of ``y ≈ a + b (t − t_ref)`` to the quiet window before the event, and
  optionally a quiet window after it (needed to see drift; without it the drift is fixed at 0).
- Noise σ: the residual standard deviation (ddof = number of fitted parameters).
- Long-run variance rate S of the noise by batch means: the residual of each quiet window is cut
  into non-overlapping sub-windows of τ = m·Δt, each is integrated (rectangle rule), and
  ``S = Σ I_j² / ((n_b − p) τ)``. The integral of noise over a window T then has
  ``std ≈ sqrt(S·T)`` whatever the noise colour, as long as τ exceeds its correlation time; for white
  noise S = σ²Δt, so this reduces to ``σ·sqrt(T·Δt)`` (docs/method.md §5.2).
- Covariance of (a, b): ``(XᵀX)⁻¹ · S/Δt``. For white noise S/Δt = σ², the ordinary LS covariance;
  for coloured noise it is the long-run (HAC-style) covariance, exact for the offset of a flat
  low-frequency spectrum and a fair approximation for the drift.
- :func:`integral_std`: ``Var W = S·T + T² Var a + M² Var b + 2 T M Cov(a,b)`` with
  ``M = ∫(t − t_ref) dt`` over the integration window (T²/2 when the window starts at t_ref).

Units: times in integer ns (``t_ref``), the rate in Hz, offset in units of y, drift in units of y
per s, ``rate_var`` S in (unit of y)²·s, ``cov`` in the units of (offset, drift).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.core.errors import DataError


@dataclass(frozen=True)
class Baseline:
    """Baseline a + b (t − t_ref) and noise model of one channel, fitted on quiet data.

    offset a (unit of y), drift b (unit/s), t_ref (int ns), sigma (residual std, unit of y),
    rate_var S (long-run variance rate, unit²·s), cov (2×2 covariance of (a, b); the drift row and
    column are zero when the drift was not fitted). n_quiet: quiet samples used; tau: batch-means
    sub-window, s; n_batches: number of sub-windows.
    """

    offset: float
    drift: float
    t_ref: int
    sigma: float
    rate_var: float
    cov: np.ndarray
    n_quiet: int = 0
    tau: float = 0.0
    n_batches: int = 0

    def at(self, t_ns: np.ndarray | int) -> np.ndarray | float:
        """Baseline value at time(s) ``t_ns`` (int ns)."""
        dt = (np.asarray(t_ns, dtype=np.int64) - self.t_ref) * 1e-9
        return self.offset + self.drift * dt


def _times_rel(t0_ns: int, rate_hz: float, n: int, t_ref_ns: int) -> np.ndarray:
    """Sample times relative to t_ref, s; the integer part in ns first, so no epoch round-off."""
    return (int(t0_ns) - int(t_ref_ns)) * 1e-9 + np.arange(n) / rate_hz


def batch_means_rate(residual: np.ndarray, rate_hz: float, m: int) -> tuple[float, int]:
    """Σ I_j² and the number of complete sub-windows of ``m`` samples (I_j = Δt·Σ residual)."""
    nb = residual.shape[0] // m
    if nb == 0:
        return 0.0, 0
    integrals = residual[: nb * m].reshape(nb, m).sum(axis=1) / rate_hz
    return float(np.dot(integrals, integrals)), nb


def fit_baseline(
    t0_ns: int,
    rate_hz: float,
    pre: np.ndarray,
    *,
    post: np.ndarray | None = None,
    post_t0_ns: int | None = None,
    t_ref_ns: int | None = None,
    fit_drift: bool | None = None,
    tau_s: float | None = None,
    channel: str = "",
) -> Baseline:
    """Fit the baseline and noise model of one channel from quiet data.

    t0_ns: time of ``pre[0]``; rate_hz: sample rate, Hz; pre: quiet samples before the event.
    post / post_t0_ns: optional quiet samples after the event and the time of ``post[0]``.
    t_ref_ns: reference time of the drift term; default the end of the pre window (one sample
    after its last sample), i.e. where a passage recorded right after it starts.
    fit_drift: default True when ``post`` is given, else False (drift extrapolated from the pre
    window alone is not trusted). tau_s: batch-means sub-window, s; choose it longer than the
    noise correlation time; default a tenth of the pre window.
    Raises DataError (naming ``channel``) when there are too few quiet samples.
    """
    name = f"channel {channel!r}: " if channel else ""
    pre = np.asarray(pre, dtype=np.float64)
    if pre.ndim != 1:
        raise DataError(f"{name}quiet window must be 1-D, got shape {pre.shape}")
    if not np.all(np.isfinite(pre)):
        raise DataError(f"{name}quiet window contains non-finite samples")
    n_pre = pre.shape[0]
    if t_ref_ns is None:
        t_ref_ns = int(t0_ns) + round(n_pre * 1e9 / rate_hz)
    parts = [(pre, _times_rel(t0_ns, rate_hz, n_pre, t_ref_ns))]
    if post is not None:
        if post_t0_ns is None:
            raise DataError(f"{name}post window given without post_t0_ns")
        post = np.asarray(post, dtype=np.float64)
        if post.ndim != 1 or not np.all(np.isfinite(post)):
            raise DataError(f"{name}post quiet window must be 1-D and finite")
        parts.append((post, _times_rel(post_t0_ns, rate_hz, post.shape[0], t_ref_ns)))
    if fit_drift is None:
        fit_drift = post is not None
    p = 2 if fit_drift else 1

    y = np.concatenate([q for q, _ in parts])
    t = np.concatenate([tt for _, tt in parts])
    n = y.shape[0]
    m = max(1, round(tau_s * rate_hz)) if tau_s is not None else max(1, n_pre // 10)
    nb_total = sum(q.shape[0] // m for q, _ in parts)
    if nb_total < p + 2:
        raise DataError(
            f"{name}quiet data of {n} samples gives {nb_total} batch-means sub-windows of {m} "
            f"samples; need at least {p + 2} (longer quiet window or shorter tau)")

    x = np.ones((n, p))
    if fit_drift:
        x[:, 1] = t
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    resid = y - x @ coef
    sigma = math.sqrt(float(np.dot(resid, resid)) / (n - p))

    sq_sum, off = 0.0, 0
    for q, _ in parts:
        s, _nb = batch_means_rate(resid[off:off + q.shape[0]], rate_hz, m)
        sq_sum += s
        off += q.shape[0]
    tau = m / rate_hz
    rate_var = sq_sum / ((nb_total - p) * tau)

    xtx_inv = np.linalg.inv(x.T @ x)
    cov = np.zeros((2, 2))
    cov[:p, :p] = xtx_inv * (rate_var * rate_hz)
    return Baseline(
        offset=float(coef[0]),
        drift=float(coef[1]) if fit_drift else 0.0,
        t_ref=int(t_ref_ns),
        sigma=sigma,
        rate_var=rate_var,
        cov=cov,
        n_quiet=n,
        tau=tau,
        n_batches=nb_total,
    )


def integral_std(baseline: Baseline, T: float, m1: float | None = None) -> float:
    """Standard uncertainty of W = ∫(y − baseline) dt over a window of duration T (s).

    m1: ∫(t − t_ref) dt over the window, s² (``IntegralResult.moment(baseline.t_ref)``); default
    T²/2, i.e. a window starting at ``t_ref``. Noise term S·T plus the baseline parameters' term.
    Units: (unit of y)·s.
    """
    if T < 0:
        raise ValueError(f"T must be >= 0, got {T}")
    if m1 is None:
        m1 = 0.5 * T * T
    c = baseline.cov
    var = (baseline.rate_var * T + T * T * c[0, 0] + m1 * m1 * c[1, 1]
           + 2.0 * T * m1 * c[0, 1])
    return math.sqrt(max(var, 0.0))
