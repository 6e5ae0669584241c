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
