"""Residuals of a model against one passage (docs/method.md §7.2).

Three forms, all in units of their noise σ so they can be stacked and compared:

- W₀ per sensor: (measured − predicted) / σ_W₀ (σ_W₀ from the core's noise propagation);
- the low-passed time history: LP(measured − predicted) on a grid decimated to the filter's
  Nyquist spacing 1/(2 f_c), so the samples are nearly independent, divided by σ_td (the
  low-passed noise σ, estimated by filtering the quiet window's noise level, plus the stated
  model-error floor);
- the quiet windows: the same time-domain residual restricted to before the window start and
  after its end (where the structure is at rest, any structure in the residual is baseline).

Statistics: χ² and normalised RMS √(χ²/N) per sensor and per passage. The passage residual is
*significant* when χ² exceeds the upper ``SIGNIFICANCE`` quantile of χ²(N − k).

The W₀ and time-domain parts are not independent (W₀ integrates the same signal); stacking
counts W₀'s low-frequency information twice, which slightly narrows parameter σ. The time-domain
part dominates N, so χ² tests are nearly unaffected.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.stats

from pipeline.loop.forward import ForwardModel
from pipeline.loop.model_state import ModelState

#: One-sided level of the χ² test for a significant residual.
SIGNIFICANCE = 1e-3


@dataclass(frozen=True)
class SensorResidual:
    """One sensor: W₀ residual (σ units), time-domain χ² and normalised RMS over n samples,
    and the χ² of the quiet windows before/after the event."""

    id: str
    W0_residual: float
    chi2: float
    n: int
    nrms: float
    quiet_chi2: float
    quiet_n: int


@dataclass(frozen=True)
class Residuals:
    """Residual summary of one model on one passage."""

    per_sensor: list[SensorResidual]
    chi2: float
    n: int
    n_params: int
    nrms: float
    p_value: float
    significant: bool
    vector: np.ndarray

    @property
    def dof(self) -> int:
        return max(self.n - self.n_params, 1)

    def to_json(self) -> dict:
        return {"chi2": self.chi2, "n": self.n, "dof": self.dof, "nrms": self.nrms,
                "p_value": self.p_value, "significant": self.significant,
                "per_sensor": [{"id": s.id, "W0_residual_sigma": s.W0_residual,
                                "chi2": s.chi2, "n": s.n, "nrms": s.nrms,
                                "quiet_chi2": s.quiet_chi2, "quiet_n": s.quiet_n}
                               for s in self.per_sensor]}


def summarize(p: ForwardModel, vector: np.ndarray, n_params: int) -> Residuals:
    """Statistics of a stacked residual vector from :meth:`ForwardModel.residual_vector`."""
    n_s = p.n_sensors
    W = vector[:n_s]
    td = vector[n_s:].reshape(n_s, p.n_td)
    quiet = p.quiet_pre | p.quiet_post
    per = []
    for i, s in enumerate(p.sensors):
        c2 = float(W[i] ** 2 + td[i] @ td[i])
        n = 1 + p.n_td
        q = td[i][quiet]
        per.append(SensorResidual(s.id, float(W[i]), c2, n, float(np.sqrt(c2 / n)),
                                  float(q @ q), int(quiet.sum())))
    chi2 = float(vector @ vector)
    N = len(vector)
    dof = max(N - n_params, 1)
    pv = float(scipy.stats.chi2.sf(chi2, dof))
    return Residuals(per, chi2, N, n_params, float(np.sqrt(chi2 / N)), pv, pv < SIGNIFICANCE,
                     vector)


def residuals(p: ForwardModel, state: ModelState, n_params: int = 1) -> Residuals:
    """Residuals of the model state on the passage."""
    return summarize(p, p.residual_vector(state), n_params)


def shape_of(p: ForwardModel, state: ModelState, res: Residuals) -> dict:
    """Describe an unexplained residual: where it is largest and what it looks like.

    Projects each sensor's low-passed residual on three shapes — the prediction itself (a
    gain/scale error), its time derivative (a timing error) and a constant (an offset) — and
    reports the share of the residual's energy each explains.
    """
    n_s = p.n_sensors
    td = res.vector[n_s:].reshape(n_s, p.n_td)
    pred = p.lowpass_columns(p.predict(state))[p.td_index] / p.sigma_td[None, :]
    t_td = p.t[p.td_index]
    worst = int(np.argmax([s.chi2 for s in res.per_sensor]))
    r = td[worst]
    basis = {"scale": pred[:, worst], "timing": np.gradient(pred[:, worst], t_td),
             "offset": np.ones_like(r)}
    energy = float(r @ r) or 1.0
    shares = {}
    for k, b in basis.items():
        bb = float(b @ b)
        shares[k] = float((r @ b) ** 2 / bb / energy) if bb > 0 else 0.0
    i_max = int(np.argmax(np.abs(r)))
    return {"worst_sensor": p.sensors[worst].id, "nrms": res.nrms,
            "max_abs_sigma": float(np.abs(r[i_max])), "t_of_max": float(t_td[i_max]),
            "share_scale_like": shares["scale"], "share_timing_like": shares["timing"],
            "share_offset_like": shares["offset"],
            "W0_residual_sigma": {s.id: s.W0_residual for s in res.per_sensor}}
