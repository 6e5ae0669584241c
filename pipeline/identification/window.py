"""The batch integration window of a recorded passage or pulse test (docs/method.md §6.1):
the response channels of the configured sensors, the times the loads are on the structure, and
the window from just before the first load to the end of the free vibration's decay."""

from __future__ import annotations

import numpy as np
import scipy.ndimage

from pipeline.core.errors import DataError
from pipeline.core.site.config import SiteConfig
from pipeline.identification.integrals import Window, fit_baseline

MIN_QUIET = 20  # samples of quiet record before the load, for the baseline and the noise

__all__ = ["MIN_QUIET", "find_window", "load_times", "response_channels"]


def response_channels(site: SiteConfig, channels: dict[str, np.ndarray]) -> list[tuple]:
    """(sensor, channel name) for every configured sensor that has a channel in the data."""
    out = []
    for s in site.sensors:
        if s.channel in channels:
            out.append((s, s.channel))
    if not out:
        expected = ", ".join(s.channel for s in site.sensors)
        raise DataError(f"no response channel of a configured sensor in the data (expected one "
                        f"of {expected}; got {', '.join(sorted(channels))})")
    return out


def load_times(site: SiteConfig, t: np.ndarray, channels: dict[str, np.ndarray]) -> tuple:
    """(first time a load can be on the structure, time the last load has left), s."""
    L = site.structure.length
    first, last = np.inf, -np.inf
    for v in site.vehicles:
        pos = channels.get(f"x:{v.id}")
        if pos is None:
            # a vehicle that a deceleration stops on the structure stays on it (inf)
            t_in, t_out = v.entry_time, v.time_at(L + v.length)
        else:
            on = (pos >= 0) & (pos - v.length <= L)
            if not np.any(on):
                raise DataError(f"channel x:{v.id}: the vehicle is never on the structure")
            t_in, t_out = t[np.argmax(on)], t[len(on) - 1 - np.argmax(on[::-1])]
        first, last = min(first, t_in), max(last, t_out)
    for p in site.pulses:
        F = channels.get(p.channel)
        if F is None:
            raise DataError(f"pulse {p.id}: its force channel {p.channel} is not in the data")
        dev = np.abs(F - np.median(F[: max(20, len(F) // 20)]))
        thr = 0.05 * dev.max()
        hit = np.nonzero(dev > thr)[0]
        first, last = min(first, t[hit[0]]), max(last, t[hit[-1]])
    if not np.isfinite(first):
        raise DataError("the site declares no vehicle and no pulse: nothing loads the structure")
    if first >= t[-1] or last <= t[0]:
        raise DataError(f"the loads are on the structure from {first:.6g} s to {last:.6g} s, "
                        f"outside the record ({t[0]:.6g} … {t[-1]:.6g} s): check the vehicles' "
                        "entry_time (s from the record's time origin) and speed")
    return float(first), float(last)


def find_window(site: SiteConfig, t: np.ndarray, channels: dict[str, np.ndarray],
                f1_hz: float) -> Window:
    """Batch window: from just before the first load to the end of a hold of ``hold_periods``
    fundamental periods during which every response channel's oscillation stays within
    decay_k·σ and its mean level within decay_k standard errors of the baseline, searched from
    the time the last load left (docs/method.md §6.1)."""
    opts = site.identify
    first, last = load_times(site, t, channels)
    period = 1.0 / f1_hz
    # The baseline comes from whatever quiet data the record has before the load (up to
    # pre_window): a B-WIM record holds a few tenths of a second, and the baseline's
    # uncertainty from so few samples is carried into σ_W₀ (docs/method.md §5.1).
    margin = min(0.5, 0.1 * opts.pre_window, 0.5 * max(first - t[0], 0.0))
    start = first - margin
    quiet = (t >= start - opts.pre_window) & (t < start)
    if quiet.sum() < MIN_QUIET:
        raise DataError(f"the record starts at {t[0]:.3f} s, too close to the first load at "
                        f"{first:.3f} s: {int(quiet.sum())} quiet samples before it, the "
                        f"baseline needs ≥ {MIN_QUIET}")
    dt = float(t[1] - t[0])
    hold = opts.hold_periods * period
    n_hold = max(2, round(hold / dt))
    decayed = np.ones(len(t), bool)
    for _, name in response_channels(site, channels):
        decayed &= _decayed(t, channels[name], quiet, start, period, n_hold, opts.decay_k,
                            channel=name)
    i_last = int(np.searchsorted(t, last))
    # decayed[i]: the n_hold samples up to i all passed the oscillation test and their mean the
    # level test; the first such i after the last load left ends the window.
    for i in np.flatnonzero(decayed[i_last + n_hold - 1:]) + i_last + n_hold - 1:
        end = t[i]
        if end - start > opts.max_duration:
            break
        return Window(float(start), float(end), float(t[i] - t[i - n_hold + 1]))
    end = min(t[-1], start + opts.max_duration)
    return Window(float(start), float(end), float(min(hold, end - last)) if end > last else 0.0,
                  timed_out=True)


def _decayed(t: np.ndarray, y: np.ndarray, quiet: np.ndarray, start: float, period: float,
             n_hold: int, decay_k: float, *, channel: str) -> np.ndarray:
    """Per sample i: has the channel decayed over the n_hold samples ending at i?

    Two tests, so that the end chosen does not depend on the noise that W₀ integrates:

    - oscillation: the RMS over half a period of h = (y − a) − (y − a)ₚ, the deviation minus
      its moving mean over one fundamental period T, below decay_k·σₕ (σₕ: the RMS of h on the
      quiet data) at every sample of the hold. h keeps the free vibration (f ≥ f₁ passes a
      one-period mean almost unchanged) and drops the noise's slow part, which is what
      dominates ∫w dt: h is (nearly) uncorrelated with the window integral, hence for
      Gaussian noise independent of it, and a long window no longer means one that holds a
      large noise excursion (with AR(1) noise of τ = 0.3 s, σ_EI/spread was 0.90 and ±2σ
      coverage 91 % because of it; docs/method.md §6.1);
    - level: the mean of y − a over the hold within decay_k·√(S/hold + σ_a²) (S the long-run
      variance rate, σ_a the baseline's uncertainty): a response that has not returned to the
      baseline (creep, a settled support) is not taken for decayed. On noise alone it fails
      with probability ≈ 0.3 %, too rarely to select the noise.

    Noise-free records: thresholds relative to the peak (10⁻⁴) instead of σ = 0.
    """
    dt = float(t[1] - t[0])
    base = fit_baseline(t[quiet], y[quiet], start, channel=channel)
    dev = y - base.offset
    n_period = max(1, round(period / dt))
    h = dev - scipy.ndimage.uniform_filter1d(dev, size=n_period, mode="nearest")
    dq = dev[quiet]
    h_quiet = dq - scipy.ndimage.uniform_filter1d(dq, size=n_period, mode="nearest")
    sigma_h = float(np.sqrt(np.mean(h_quiet**2)))
    scale = max(sigma_h * decay_k, 1e-4 * float(np.abs(dev).max()), 1e-300)
    # RMS over half a period (zero crossings do not count), trailing, as the streaming
    # detector's: a running max would never settle on a noisy record (the largest of n
    # Gaussian samples is ≈ σ·√(2 ln n)).
    size = max(1, int(0.5 * period / dt))
    env = np.sqrt(np.maximum(scipy.ndimage.uniform_filter1d(
        (h / scale) ** 2, size=size, origin=(size - 1) // 2), 0.0))
    below = (env < 1.0).astype(float)
    # Trailing sums over the hold (origin puts sample i at the window's end).
    origin = (n_hold - 1) // 2
    calm = scipy.ndimage.uniform_filter1d(below, size=n_hold, origin=origin) > 1.0 - 0.5 / n_hold
    level = scipy.ndimage.uniform_filter1d(dev, size=n_hold, origin=origin)
    hold_s = n_hold * dt
    level_limit = max(decay_k * np.sqrt(base.rate_var / hold_s + base.cov[0, 0]),
                      1e-4 * float(np.abs(dev).max()), 1e-300)
    out = calm & (np.abs(level) < level_limit)
    out[: n_hold - 1] = False  # no whole hold yet
    return out
