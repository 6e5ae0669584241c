"""The sensors' calibration uncertainty in W₀ and EI (site key ``gain_std`` per sensor).

A gauge factor known to ±1 %, a laser's scale to ±0.5 %: the measured integral is g·W₀ with
g = 1 ± σ_g, so its standard uncertainty is

    σ_W,total = √(σ_W,noise² + (σ_g · W₀)²)

and EI, each sensor's EI and the deck's EI (pipeline/identification/deck.py) carry it through their
usual propagation. Unlike the noise, g is the same in every passage: it does not average out
over a series. So the EI's calibration component is reported apart, ``EI_std_calibration``, by
linear propagation through the closed-form estimate c = Σ wᵢAᵢWᵢ / Σ wᵢAᵢ² (c = 1/EI, weights
wᵢ = 1/(σ_Wᵢ² + c²σ_Aᵢ²) held fixed):

    σ_c,cal² = Σᵢ (wᵢAᵢ / Σ wⱼAⱼ² · σ_gᵢ Wᵢ)²,   σ_EI,cal = σ_c,cal / c²

and a series (pipeline/loop/series.py) fits its trend to the noise part and adds the
calibration part to its EI at the reference as a systematic term.
"""

from __future__ import annotations

import numpy as np


def with_calibration(W: np.ndarray, W_std: np.ndarray, gain_std: np.ndarray) -> np.ndarray:
    """σ of each W₀ with its sensor's calibration (same unit as W)."""
    return np.hypot(W_std, np.asarray(gain_std, float) * np.abs(W))


def ei_calibration_std(EI: float, A: np.ndarray, W: np.ndarray, W_std: np.ndarray,
                       A_std: np.ndarray, gain_std: np.ndarray) -> float:
    """The calibration component of σ_EI (N m²) of the closed-form estimate (module
    docstring); W_std: the σ the estimate weighted with (calibration included)."""
    gain_std = np.asarray(gain_std, float)
    if not np.any(gain_std > 0) or not EI:
        return 0.0
    c = 1.0 / EI
    var = np.asarray(W_std, float) ** 2 + c**2 * np.asarray(A_std, float) ** 2
    if not np.all(var > 0):
        return 0.0
    w = 1.0 / var
    dc_dW = w * A / float(np.sum(w * A * A))
    return float(np.sqrt(np.sum((dc_dW * gain_std * W) ** 2))) / c**2
