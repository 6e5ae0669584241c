"""Each sensor's influence line measured from a calibration passage (docs/method.md §7.5).

A passage with known axles at known positions (declared speed, axle hits or an ``x:`` track)
gives, quasi-statically, r_i(t) = Σ_k η P_k(t) I_i(s_k(t)) — the B-WIM matrix method read the
other way round: the loads are known and the influence line I_i is the unknown. On a grid
x_j over the structure with linear interpolation, I_i(s) = Σ_j I_ij φ_j(s), so

    y_i = A I_i + a_i + e,   A[t, j] = Σ_k η P_k(t) φ_j(s_k(t)),

on the loop's low-passed, decimated time grid (the same low-pass applied to A's columns, so the
dynamic part the quasi-static line cannot carry is filtered alike), with a_i the sensor's offset
and e the low-passed noise (σ_td). The problem is ill-posed at wavelengths shorter than the
axle spacing allows, so it is solved with a second-difference (Tikhonov) penalty,

    min ‖(A I + a − y)/σ‖² + λ ‖D₂ I‖²,   λ by generalised cross-validation,

and reported with the posterior σ, √diag((AᵀA/σ² + λD₂ᵀD₂)⁻¹) (the regularisation's bias is
not in it). Shown against the model's influence line (the identified EI and effects), the picture
shows at a glance where the model's shape is wrong: partial fixity (the measured line narrower,
negative near the supports), continuity, a wrong span.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.loop.forward import ForwardModel
from pipeline.loop.model_state import ModelState
from pipeline.structure.beam import hermite_shape
from pipeline.structure.influence import clamped_end_moment

MAX_POINTS = 80
MIN_POINTS = 10
LAMBDAS = np.logspace(-6, 4, 41)  # relative to trace(AᵀA)/trace(DᵀD)


@dataclass(frozen=True)
class MeasuredInfluenceLine:
    """One sensor: grid x (m), the measured line (response per N) with its σ, the model's line
    on the same grid, and the penalty λ chosen (relative)."""

    sensor: str
    x: np.ndarray
    measured: np.ndarray
    std: np.ndarray
    model: np.ndarray
    lam: float

    def misfit(self) -> float:
        """RMS of (measured − model) / σ over the grid."""
        return float(np.sqrt(np.mean(((self.measured - self.model) / self.std) ** 2)))


def model_influence_lines(p: ForwardModel, state: ModelState, x: np.ndarray) -> np.ndarray:
    """The model's influence lines (n_x, n_s) at load positions x (m) for a model state."""
    U, _, EI_el = p.fields(state)
    dofs, N = hermite_shape(p.beam, x)
    out = np.einsum("jc,jcs->js", N, U[dofs])
    for i, ce in enumerate(p.corr_el):
        if ce is not None:
            out[:, i] += p.corr_z[i] / EI_el[ce[0]] * clamped_end_moment(p.beam, ce[0], ce[1], x)
    if state.share is not None:
        out = out * state.share[None, :]
    return out


def measured_influence_lines(p: ForwardModel, state: ModelState) -> list[MeasuredInfluenceLine]:
    """Every sensor's influence line from the passage ``p`` (its tracks as loads), against the
    model at ``state`` (e.g. the diagnosis's final fit)."""
    L = p.site.structure.length
    speeds = [abs(float(np.median(np.gradient(tr.s, p.t)))) for tr in p.tracks if tr.vehicle]
    v = max(np.median(speeds) if speeds else 1.0, 1e-3)
    n_x = int(np.clip(L / (v / (2.0 * p.f_c)), MIN_POINTS, MAX_POINTS))
    x = np.linspace(0.0, L, n_x)
    A = np.zeros((len(p.t), n_x))
    for tr in p.tracks:
        load = tr.eta * np.broadcast_to(tr.P, tr.s.shape)
        j = np.searchsorted(x, tr.s, side="right") - 1
        on = (tr.s >= 0.0) & (tr.s <= L)
        j = np.clip(j, 0, n_x - 2)
        w = (tr.s - x[j]) / (x[j + 1] - x[j])
        rows = np.nonzero(on)[0]
        np.add.at(A, (rows, j[on]), load[on] * (1.0 - w[on]))
        np.add.at(A, (rows, j[on] + 1), load[on] * w[on])
    A_td = p.lowpass_columns(A)[p.td_index]
    D = np.diff(np.eye(n_x), 2, axis=0)
    model = model_influence_lines(p, state, x)
    out = []
    for i, s in enumerate(p.sensors):
        sig = p.sigma_td[i]
        M = np.column_stack([A_td, np.ones(len(p.td_index))]) / sig
        y = p.y_lp[p.td_index, i] / sig
        P = np.zeros((n_x + 1, n_x + 1))
        P[:n_x, :n_x] = D.T @ D  # the offset is not penalised
        lam, sol, cov = _gcv(M, y, P)
        out.append(MeasuredInfluenceLine(s.id, x, sol[:n_x], np.sqrt(np.diag(cov)[:n_x]),
                                         model[:, i], lam))
    return out


def _gcv(M: np.ndarray, y: np.ndarray, P: np.ndarray):
    """(λ relative, solution, posterior covariance) minimising the GCV score over LAMBDAS."""
    MtM, Mty = M.T @ M, M.T @ y
    scale = np.trace(MtM) / max(np.trace(P), 1e-300)
    best = None
    n = len(y)
    for lam in LAMBDAS:
        H = MtM + lam * scale * P
        try:
            Hinv = np.linalg.inv(H)
        except np.linalg.LinAlgError:
            continue
        sol = Hinv @ Mty
        r = y - M @ sol
        dof = n - float(np.trace(M @ Hinv @ M.T))
        score = float(r @ r) / max(dof, 1e-9) ** 2
        if best is None or score < best[0]:
            best = (score, lam, sol, Hinv)
    _, lam, sol, cov = best
    return float(lam), sol, cov
