"""Time integrals of measured channels over a passage, with baseline and uncertainty.

docs/method.md §5.1: the passage integral of a channel is

    W = Σⱼ cⱼ (yⱼ − a − b (tⱼ − t_ref))

with cⱼ the trapezoidal weights of the window [start, end] times a tail kernel k(t) that is 1 until
end − τ and falls linearly to 0 at end: W is then the running integral averaged over the last τ
seconds, which cancels most of the oscillation the truncation leaves (a whole number of
fundamental periods cancels that mode exactly). The baseline a + b(t − t_ref) is fitted on the
quiet data before the event (and after it, for drift, when the record has it).

Uncertainty: Var W = S·Σcⱼ²/Δt + [C₀ C₁] Cov(a, b) [C₀ C₁]ᵀ, with S the long-run variance rate of
the noise (σ²Δt for white noise; from the lag-1 autocorrelation, or batch means of
quiet-window integrals, when the noise is coloured), C₀ = Σcⱼ and C₁ = Σcⱼ(tⱼ − t_ref).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.errors import DataError


@dataclass(frozen=True)
class Window:
    """Integration window.

    Attributes
    ----------
    start, end : float
        The window, s on the record's time axis.
    tail : float
        The last ``tail`` s over which the running integral is averaged (the tail kernel), s.
    timed_out : bool
        The response did not decay within the record or ``identify.max_duration``: the window
        was cut.
    """

    start: float
    end: float
    tail: float = 0.0
    timed_out: bool = False

    @property
    def duration(self) -> float:
        """``end − start``, s."""
        return self.end - self.start


@dataclass(frozen=True)
class Baseline:
    """Quiet-data baseline a + b (t − t_ref) of one channel; calling it evaluates it at t (s).

    Attributes
    ----------
    offset, drift : float
        a in the channel's unit and b in unit/s (0 when not fitted).
    t_ref : float
        The reference time, s.
    sigma : float
        The residual noise's standard deviation, channel's unit.
    rate_var : float
        S, the long-run variance rate of the noise, unit²·s.
    cov : numpy.ndarray
        The 2×2 covariance of (a, b).
    n : int
        Quiet samples fitted.
    coloured : bool
        S exceeded the white-noise value σ²Δt significantly.
    """

    offset: float
    drift: float
    t_ref: float
    sigma: float
    rate_var: float
    cov: np.ndarray
    n: int
    coloured: bool = False

    def __call__(self, t) -> np.ndarray:
        return self.offset + self.drift * (np.asarray(t) - self.t_ref)


def fit_baseline(t: np.ndarray, y: np.ndarray, t_ref: float, *, drift: bool = False,
                 channel: str = "") -> Baseline:
    """Least-squares baseline on quiet samples and the noise statistics of its residual
    (docs/method.md §5.1).

    Parameters
    ----------
    t : numpy.ndarray
        Times of the quiet samples, s.
    y : numpy.ndarray
        Their values, in the channel's unit.
    t_ref : float
        The reference time of the drift term, s.
    drift : bool
        Fit the drift b too (else b = 0).
    channel : str
        Named in errors.

    Returns
    -------
    Baseline

    Raises
    ------
    DataError
        Fewer than 20 quiet samples.
    """
    n = len(t)
    if n < 20:
        raise DataError(f"channel {channel}: only {n} quiet samples before the event; need ≥ 20 "
                        "(start recording earlier or shorten identify.pre_window)")
    X = np.ones((n, 2 if drift else 1))
    if drift:
        X[:, 1] = t - t_ref
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    resid = y - X @ coef
    dof = max(n - X.shape[1], 1)
    sigma = float(np.sqrt(resid @ resid / dof))
    dt = float(np.median(np.diff(t)))
    S_white = sigma**2 * dt
    S = S_white
    coloured = False
    # Correlated noise, two estimates of the long-run variance rate S:
    # (1) AR(1): S = σ²Δt (1+ρ)/(1−ρ) with ρ the lag-1 autocorrelation — exact for first-order
    #     noise and free of the batch-means bias when the correlation time nears the batch length;
    # (2) batch means: var of the integrals over 16 stretches / their length — for noise that
    #     is not first-order (1/f wander), biased low once correlations outlast a batch.
    # The larger estimate that is significant wins; white noise keeps S = σ²Δt.
    rho = float(resid[1:] @ resid[:-1] / (resid @ resid)) if sigma > 0 else 0.0
    if rho > 3.0 / np.sqrt(n):
        # The lag-1 estimate of a short record whose mean was fitted is biased low,
        # E[ρ̂] ≈ ρ − (1 + 3ρ)/n (Marriott & Pope 1954), and (1+ρ)/(1−ρ) magnifies that near
        # ρ = 1: with 4 s of quiet data and τ = 0.3 s it left S 25 % low. Undo the bias.
        rho = min((n * rho + 1.0) / (n - 3.0), 0.999)
        S, coloured = S_white * (1 + rho) / (1 - rho), True
    n_b = 16
    m = n // n_b
    if m >= 10:
        seg = resid[: m * n_b].reshape(n_b, m)
        S_bm = float(np.var(seg.sum(axis=1) * dt, ddof=1) / (m * dt))
        # Only when it exceeds the white value beyond chance (a variance from n_b batches has
        # relative spread √(2/(n_b − 1))).
        if S_bm > max(S, S_white * (1.0 + 3.0 * np.sqrt(2.0 / (n_b - 1)))):
            S, coloured = S_bm, True
    # Covariance of the coefficients, inflated by S/S_white for correlated noise.
    cov_small = np.linalg.inv(X.T @ X) * sigma**2 * (S / S_white if S_white > 0 else 1.0)
    cov = np.zeros((2, 2))
    cov[: X.shape[1], : X.shape[1]] = cov_small
    return Baseline(float(coef[0]), float(coef[1]) if drift else 0.0, t_ref, sigma, S, cov, n,
                    coloured)


def window_weights(t: np.ndarray, window: Window) -> np.ndarray:
    """The weights cⱼ on the samples: trapezoid over [start, end] times the tail kernel
    (docs/method.md §5.1).

    Samples outside the window get 0. The window is snapped to the sample grid.

    Parameters
    ----------
    t : numpy.ndarray
        Sample times, s, increasing.
    window : Window

    Returns
    -------
    numpy.ndarray
        cⱼ, s, one per sample.

    Raises
    ------
    DataError
        The window holds fewer than 2 samples.
    """
    c = np.zeros(len(t))
    i0 = int(np.searchsorted(t, window.start - 1e-9))
    i1 = int(np.searchsorted(t, window.end + 1e-9))
    if i1 - i0 < 2:
        raise DataError(f"window [{window.start}, {window.end}] s holds fewer than 2 samples")
    dt = np.diff(t[i0:i1])
    c[i0:i1 - 1] += dt / 2
    c[i0 + 1:i1] += dt / 2
    if window.tail > 0:
        t_end = t[i1 - 1]
        k = np.clip((t_end - t[i0:i1]) / window.tail, 0.0, 1.0)
        c[i0:i1] *= k
    return c


@dataclass(frozen=True)
class ChannelIntegral:
    """Passage integral of one channel.

    Attributes
    ----------
    channel : str
    W, W_std : float
        The integral and its standard uncertainty, channel's unit·s (m·s for ``w:``).
    baseline : Baseline or None
        The baseline subtracted (None: none).
    """

    channel: str
    W: float
    W_std: float
    baseline: Baseline | None


def integrate_channel(t: np.ndarray, y: np.ndarray, weights: np.ndarray, window: Window,
                      quiet_mask: np.ndarray | None, *, channel: str = "",
                      drift: bool = False) -> ChannelIntegral:
    """The passage integral W = Σ cⱼ (yⱼ − a − b (tⱼ − t_ref)) with the baseline fitted on
    the quiet samples, and its standard uncertainty (docs/method.md §5.1).

    Parameters
    ----------
    t : numpy.ndarray
        Sample times, s.
    y : numpy.ndarray
        The channel's samples, in its unit.
    weights : numpy.ndarray
        cⱼ, s (:func:`window_weights`).
    window : Window
        Its start is the baseline's reference time t_ref.
    quiet_mask : numpy.ndarray or None
        Boolean mask of the quiet samples; None: no baseline (e.g. an axle-load channel that
        reads absolute load) and W_std 0.
    channel : str
        Named in the result and in errors.
    drift : bool
        Fit a baseline drift.

    Returns
    -------
    ChannelIntegral
        W and W_std in the channel's unit·s.

    Raises
    ------
    DataError
        Fewer than 20 quiet samples (:func:`fit_baseline`).
    """
    if quiet_mask is None:
        return ChannelIntegral(channel, float(weights @ y), 0.0, None)
    base = fit_baseline(t[quiet_mask], y[quiet_mask], window.start, drift=drift, channel=channel)
    C0 = float(weights.sum())
    C1 = float(weights @ (t - window.start))
    W = float(weights @ y) - base.offset * C0 - base.drift * C1
    # Sample interval from the quiet stretch (uniform sampling is checked on input): a median
    # over the whole record would cost more than the integral itself.
    dt = float(np.median(np.diff(t[quiet_mask])))
    C = np.array([C0, C1])
    var = base.rate_var * float(weights @ weights) / dt + float(C @ base.cov @ C)
    return ChannelIntegral(channel, W, float(np.sqrt(var)), base)
