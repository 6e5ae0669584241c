"""The zero-phase low-pass of the diagnosis, with its initial conditions computed once.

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


def noise_gain(sos: np.ndarray, n: int = 4096) -> float:
    """Σ h² of the zero-phase filter: white noise of variance σ² comes out with σ²·gain."""
    x = np.zeros(n)
    x[n // 2] = 1.0
    h = filtfilt(sos, x)
    return float(h @ h)


def filtfilt_rows(sos: np.ndarray, n: int, index: np.ndarray) -> np.ndarray:
    """Rows ``index`` of the (n, n) matrix A of :func:`filtfilt` on series of length ``n``:
    ``filtfilt_rows(sos, n, idx) @ x == filtfilt(sos, x)[idx]`` to rounding, for any x (n, ...).

    filtfilt is linear in x: A = C·R·F·R·F·E, with E the odd extension, F one ``sosfilt`` pass
    started from the state zi·(its first sample), R the time reversal and C the crop. A pass is
    F = L + z e₀ᵀ (L the filter's lower-triangular Toeplitz matrix, z its zero-input response from
    zi), so Aᵀ = Eᵀ·Fᵀ·R·Fᵀ·R·Cᵀ with Fᵀu = R·L·R·u + e₀ (z·u): the rows cost two filter passes
    over len(index) unit vectors instead of n passes over A's columns.
    """
    index = np.asarray(index, dtype=int)
    zi, edge = _initial_state(sos)
    if n <= edge:
        return filtfilt(sos, np.eye(n))[index]  # scipy's ValueError: too short to pad
    m = n + 2 * edge
    z, _ = scipy.signal.sosfilt(sos, np.zeros(m), zi=zi)

    def pass_t(u: np.ndarray) -> np.ndarray:  # Fᵀ u, u (m, k)
        out = scipy.signal.sosfilt(sos, u[::-1], axis=0)[::-1]
        out[0] += z @ u
        return out

    u = np.zeros((m, len(index)))
    u[edge + index, np.arange(len(index))] = 1.0  # Cᵀ, then R is folded into the next line
    d = pass_t(pass_t(u[::-1])[::-1])
    # Eᵀ: ext[k] = 2x₀ − x[edge − k] and ext[edge + n + k] = 2x_{n−1} − x[n − 2 − k], k < edge.
    x = d[edge:edge + n].copy()
    x[0] += 2.0 * d[:edge].sum(axis=0)
    x[edge:0:-1] -= d[:edge]
    x[-1] += 2.0 * d[edge + n:].sum(axis=0)
    x[n - 2:n - 2 - edge:-1] -= d[edge + n:]
    return np.ascontiguousarray(x.T)
