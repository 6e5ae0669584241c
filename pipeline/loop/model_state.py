"""The model state the loop's effects change, and a prediction split into its terms
(pipeline/loop/forward.py evaluates them)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from pipeline.sim.tracks import AxleTrack


@dataclass
class ModelState:
    """Everything an effect may change, built fresh from the passage for each evaluation.

    EI: reference flexural rigidity, N m² (the sound stiffness); el_factor: per-element factor on
    the relative EI (stiffness loss); k_v, k_r: per support, N/m and N m/rad (None: rigid
    vertically / free to rotate; k_r = ∞: clamped); tracks: load paths; lag (s) per sensor;
    drift_free: fit a linear drift per sensor besides the offset (effect baseline_drift);
    share: per-sensor factor on the response, the sensor's share of the load relative to its
    gauge line (effect load_distribution; None = 1).
    """

    EI: float
    el_factor: np.ndarray
    k_v: list
    k_r: list
    tracks: list[AxleTrack]
    lag: np.ndarray
    drift_free: bool = False
    share: np.ndarray | None = None


class PredictionParts(NamedTuple):
    """A prediction (n_t, n_s) and its terms: total = quasi_static + inertia + damping."""

    total: np.ndarray
    quasi_static: np.ndarray
    inertia: np.ndarray
    damping: np.ndarray
