"""The diagnosis's time grid and the signal operations on it (docs/method.md §7.2): how far the
record is decimated for the model, the zero-phase low-pass of measurement and prediction, its
noise gain, and the time derivative.

:func:`filtfilt` is ``scipy.signal.sosfiltfilt(sos, x, axis=0)`` (odd extension of 3·n_taps
samples each side, forward and backward ``sosfilt`` started from the steady state ``zi·x₀``),
written with the same operations in the same order, so its output is bit-identical. The
diagnosis filters the prediction once per model evaluation, thousands of times per passage with
the same ``sos``; scipy recomputes ``sosfilt_zi`` (a linear solve per section) on every call,
which was a third of the filter's cost. Here ``zi`` is cached per ``sos``.
"""

from __future__ import annotations

import numpy as np
import scipy.signal

#: Order of the Butterworth low-pass (applied forwards and backwards: twice the attenuation).
LP_ORDER = 4
#: Samples of the model's time grid per cut-off period 1/f_c (the record is decimated to it).
MODEL_RATE_RATIO = 24.0

_ZI: dict[bytes, tuple[np.ndarray, int]] = {}


def _initial_state(sos: np.ndarray) -> tuple[np.ndarray, int]:
    """(zi of shape (n_sections, 2), pad length) of ``sos``, computed once per filter."""
    key = sos.tobytes()
    hit = _ZI.get(key)
    if hit is None:
        n_sections = sos.shape[0]
        ntaps = 2 * n_sections + 1
        ntaps -= min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
        hit = (scipy.signal.sosfilt_zi(sos), 3 * ntaps)
        if len(_ZI) < 64:
            _ZI[key] = hit
    return hit


def filtfilt(sos: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Zero-phase filter of ``x`` along axis 0 (same result as scipy's sosfiltfilt)."""
    x = np.asarray(x, dtype=float)
    zi, edge = _initial_state(sos)
    if x.shape[0] <= edge:
        # Too short to pad: scipy raises its own clear ValueError for this case.
        return scipy.signal.sosfiltfilt(sos, x, axis=0)
    # Odd extension (scipy.signal._arraytools.odd_ext along axis 0).
    left_end, right_end = x[:1], x[-1:]
    ext = np.concatenate((2 * left_end - x[edge:0:-1], x,
                          2 * right_end - x[-2:-(edge + 2):-1]), axis=0)
    zi = zi.reshape((zi.shape[0], 2) + (1,) * (x.ndim - 1))
    y, _ = scipy.signal.sosfilt(sos, ext, axis=0, zi=zi * ext[:1])
    y, _ = scipy.signal.sosfilt(sos, y[::-1], axis=0, zi=zi * y[-1:])
    return y[::-1][edge:-edge]


def model_decimation(rate_hz: float, f_c: float, pulses: bool) -> int:
    """How many record samples make one sample of the model's grid: the grid keeps
    MODEL_RATE_RATIO samples per cut-off period (the residual is low-passed at f_c and sampled at
    2 f_c, so content above ~10 f_c cannot reach it). A pulse test keeps the record's rate (its
    force has content far above f_c)."""
    if pulses:
        return 1
    return max(1, int(np.floor(rate_hz / (MODEL_RATE_RATIO * f_c))))


def lowpass_sos(f_c: float, rate_hz: float) -> np.ndarray:
    """Butterworth low-pass (second-order sections), cut-off f_c (Hz)."""
    return scipy.signal.butter(LP_ORDER, min(f_c, 0.45 * rate_hz), btype="lowpass",
                               fs=rate_hz, output="sos")


def lowpass(sos: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Zero-phase filter along axis 0 (applied to measurement and prediction alike)."""
    return filtfilt(sos, x)


def gradient(f: np.ndarray, dx: float) -> np.ndarray:
    """``numpy.gradient(f, dx, axis=0)`` (central differences, one-sided first-order at the
    ends), with numpy's own operations, without its per-call axis handling."""
    out = np.empty_like(f)
    out[1:-1] = (f[2:] - f[:-2]) / (2.0 * dx)
    out[0] = (f[1] - f[0]) / dx
    out[-1] = (f[-1] - f[-2]) / dx
    return out


def noise_gain(sos: np.ndarray, n: int = 4096) -> float:
    """Σ h² of the zero-phase filter: white noise of variance σ² comes out with σ²·gain."""
    x = np.zeros(n)
    x[n // 2] = 1.0
    h = filtfilt(sos, x)
    return float(h @ h)
