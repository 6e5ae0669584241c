"""The uncertainty of the load integral R₀ from measured forces: the noise floor of a force channel
(Welch PSD near Nyquist), the support of a pulse, and σ of the influence-weighted integral.
docs/method.md §2.2, §5.3."""

from __future__ import annotations

import numpy as np
import scipy.ndimage
import scipy.signal

from pipeline.identification.integrals import (
    fit_baseline,
)


def load_uncertainty(beam, lines, histories, pulse_std, w, t, quiet, channels) -> np.ndarray:
    """σ of each sensor's load integral A from the noise of measured force channels.

    Pulses: σ(F₀)·|g(x, x_p)|. Measured axle loads: Var = σ_n²·Σ(cⱼ η g(sⱼ))², σ_n the
    measurement noise of the load channel. A load cell on a moving truck reads its static load,
    the dynamic load (the road's excitation, tens of % at a few Hz, the whole time) and noise:
    the dynamic load is measured, it is load, not uncertainty. σ_n is therefore the white noise
    floor of the channel in the quiet window, from its spectrum above the dynamic load's band:
    σ_n² = (fs/2)·mean(PSD(f)) over f in [0.6, 0.95]·fs/2 (Welch, one-sided density), not the
    scatter around the static level, which counts the dynamic load as noise. (A dynamic load
    reaching that band would be counted as noise: conservative.)
    """
    var = np.zeros(len(lines))
    dt = float(np.median(np.diff(t)))
    for x_p, sd in pulse_std.values():
        for i, ln in enumerate(lines):
            var[i] += (sd * ln(beam, np.array([x_p]))[0]) ** 2

    for h in histories:
        if h.s is None or not h.load_source.startswith("channel"):
            continue
        sigma_n = white_noise_floor(np.asarray(channels[h.load_source.split(" ", 1)[1]],
                                               float)[quiet], 1.0 / dt)
        for i, ln in enumerate(lines):
            g = ln(beam, h.s) * w * h.eta
            var[i] += sigma_n**2 * float(g @ g)
    return np.sqrt(var)


def pulse_support(t: np.ndarray, F: np.ndarray, quiet: np.ndarray) -> np.ndarray:
    """0/1 mask of the samples where a pulse's force acts: |F − baseline| above 5 σ (baseline
    and σ from the quiet window), each run widened by its own length either side (the rise and
    fall below the threshold). A hammer's or drop weight's force is zero outside its pulse, so
    it is integrated there only: over the whole window the baseline's error times the window
    length alone was ≈ 7 % of ∫F dt for a 40 ms pulse in a 14 s window."""
    base = fit_baseline(t[quiet], F[quiet], t[quiet][0], channel="pulse")
    dev = np.abs(np.asarray(F, float) - base.offset)
    on = dev > max(5.0 * base.sigma, 1e-3 * float(dev.max()))
    mask = np.zeros(len(t))
    idx = np.flatnonzero(on)
    if idx.size == 0:
        return mask
    breaks = np.flatnonzero(np.diff(idx) > 1)
    starts = np.concatenate(([idx[0]], idx[breaks + 1]))
    ends = np.concatenate((idx[breaks], [idx[-1]]))
    for a, b in zip(starts, ends):
        pad = b - a + 1
        mask[max(a - pad, 0):min(b + pad + 1, len(t))] = 1.0
    return mask


def white_noise_floor(y: np.ndarray, fs: float) -> float:
    """σ of the white noise in ``y`` sampled at ``fs`` Hz, from the upper part of its spectrum:
    sqrt((fs/2)·mean PSD) over [0.6, 0.95]·fs/2 (Welch, one-sided density, linear detrend)."""
    nper = int(min(256, max(16, y.size // 4)))
    f, psd = scipy.signal.welch(y, fs=fs, nperseg=nper, detrend="linear")
    band = (f >= 0.6 * fs / 2) & (f <= 0.95 * fs / 2)
    if not band.any():
        return float(np.std(np.diff(y))) / np.sqrt(2.0)
    return float(np.sqrt(fs / 2 * np.mean(psd[band])))
