"""The diagnosis of a long record on a time and memory budget.

The closed loop (:mod:`pipeline.loop.diagnose`) works on the whole record: its forward model
holds several (n_t, n_s) arrays and refits them for every candidate effect, so its cost grows
with the number of samples n_t. A five-million-row export (50 s at 100 kHz) kept it busy for
more than 300 s and 1.7 GB. The loop only looks at the response below its low-pass cut-off
``f_c = FC_RATIO · f₁`` (docs/method.md §7.2, a few hertz), so a record sampled far above that
carries nothing more for it: it is averaged over blocks of ``q`` samples first,

    t'_k = mean(t[kq : (k+1)q]),   x'_k = mean(x[kq : (k+1)q])   for every channel,

with ``q = ceil(n_t / MAX_SAMPLES)``. Block means keep the time integral W₀ = ∫w dt (up to the
last partial block, which is dropped) and the long-run noise variance rate S = σ²Δt (σ² falls by
q as Δt grows by q), which is what the loop's χ² is scaled by. The identification itself
(EI, σ) is always computed on the full record; only the diagnosis sees the averaged one.

When the averaged rate would be below ``MIN_RATE_PER_F1`` × f₁ (a record of hours at a low rate),
the loop is not run at all and the note says why: ``identify`` reports the identification
alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["MAX_SAMPLES", "MIN_RATE_PER_F1", "DiagnosisRecord", "diagnosis_record"]

#: Samples the loop is given at most (measured: ≈ 6 s for the loop on 20 000 samples × 2
#: sensors on this 2-core machine; see README "Reliability and security").
MAX_SAMPLES = 20_000
#: The averaged record must still resolve the first mode well: at least this many samples per
#: period of f₁ (the loop's low-pass is at a fraction of f₁).
MIN_RATE_PER_F1 = 20.0


@dataclass(frozen=True)
class DiagnosisRecord:
    """The record the loop is given: ``t`` (s) and ``channels`` (block means of ``factor``
    samples; the record itself when factor is 1), or ``refused`` with the reason in ``note``
    (``note`` also says when the record was averaged; ``""`` when untouched)."""

    t: np.ndarray
    channels: dict[str, np.ndarray]
    factor: int
    note: str
    refused: bool = False


def _block_mean(x: np.ndarray, q: int, m: int) -> np.ndarray:
    return np.asarray(x[:m * q], dtype=float).reshape(m, q).mean(axis=1)


def diagnosis_record(t: np.ndarray, channels: dict[str, np.ndarray], f1_hz: float,
                     max_samples: int = MAX_SAMPLES) -> DiagnosisRecord:
    """The record for the loop within ``max_samples`` samples (module doc); f1_hz: the model's
    first natural frequency, Hz."""
    n = len(t)
    if n <= max_samples:
        return DiagnosisRecord(t, channels, 1, "")
    q = math.ceil(n / max_samples)
    rate = 1.0 / float(t[1] - t[0])
    if rate / q < MIN_RATE_PER_F1 * f1_hz:
        return DiagnosisRecord(t, channels, q, (
            f"diagnosis not run: the record has {n} samples; within the loop's budget of "
            f"{max_samples} they would be averaged to {rate / q:.3g} Hz, under "
            f"{MIN_RATE_PER_F1:g} × f1 = {MIN_RATE_PER_F1 * f1_hz:.3g} Hz (cut the record to "
            "the passage)"), refused=True)
    m = n // q
    averaged = {name: _block_mean(x, q, m) for name, x in channels.items()}
    return DiagnosisRecord(_block_mean(t, q, m), averaged, q, (
        f"diagnosis on block means of {q} samples ({n} samples at {rate:.6g} Hz → {m} at "
        f"{rate / q:.6g} Hz, the loop's budget is {max_samples}); EI before the loop is from "
        "every sample"))
