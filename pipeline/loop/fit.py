"""One fitted model of the loop: EI and the effects' parameters by weighted least squares
(docs/method.md §7.4, steps 1–3): the internal coordinates, the screened and refined starts,
the Jacobian's condition, σ of every parameter and BIC = χ² + k ln N.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.optimize

from pipeline.loop.effect_base import Effect, Param
from pipeline.loop.forward import ForwardModel
from pipeline.loop.model_state import ModelState
from pipeline.loop.residuals import Residuals, summarize

COND_LIMIT = 1.0e4
N_REFINE = 2  # screened starts refined by the full fit
#: The screen re-scales EI at each start by at most this factor either way.
SCALE_REACH = 5.0


@dataclass
class ModelFit:
    """One fitted model: the effects in it, all parameters (EI first), their σ, the residuals,
    BIC and identifiability of the fit."""

    effects: tuple[Effect, ...]
    values: np.ndarray
    stds: np.ndarray
    u: np.ndarray  # internal coordinates at the solution
    residuals: Residuals
    bic: float
    condition: float
    identifiable: bool
    state: ModelState
    note: str = ""

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(e.name for e in self.effects)

    @property
    def EI(self) -> float:
        return float(self.values[0])

    @property
    def EI_std(self) -> float:
        return float(self.stds[0])


class Coordinates:
    """Maps internal coordinates to a model state: u[0] = ln(EI/EI0), then each effect's."""

    def __init__(self, p: ForwardModel, effects: tuple[Effect, ...]):
        self.p = p
        self.effects = effects
        self.params: list[list[Param]] = [e.params(p) for e in effects]
        # EI, the nonlinear parameters, every sensor's offset, and the linear ones of effects.
        self.k = 1 + sum(len(q) for q in self.params) + p.n_sensors + sum(
            e.n_linear(p) for e in effects)

    def state(self, u: np.ndarray) -> ModelState:
        st = self.p.base_state(self.p.EI0 * math.exp(u[0]))
        off = 1
        for e, prm in zip(self.effects, self.params):
            vals = np.array([q.to_value(u[off + j]) for j, q in enumerate(prm)])
            e.apply(self.p, st, vals)
            off += len(prm)
        return st

    def residual(self, u: np.ndarray) -> np.ndarray:
        return self.p.residual_vector(self.state(u))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = [-5.0], [5.0]
        for prm in self.params:
            for q in prm:
                a, b = q.bounds()
                lo.append(a)
                hi.append(b)
        return np.array(lo), np.array(hi)

    def values(self, u: np.ndarray) -> np.ndarray:
        out = [self.p.EI0 * math.exp(u[0])]
        off = 1
        for prm in self.params:
            out += [float(q.to_value(u[off + j])) for j, q in enumerate(prm)]
            off += len(prm)
        return np.array(out)

    def stds(self, u: np.ndarray, su: np.ndarray) -> np.ndarray:
        """σ of the values from σ of the internal coordinates (first order)."""
        vals = self.values(u)
        out = [vals[0] * su[0]]
        off = 1
        for prm in self.params:
            for j, q in enumerate(prm):
                out.append(abs(vals[off + j]) * su[off + j] if q.log else q.scale * su[off + j])
            off += len(prm)
        return np.array(out)


def fit_model(p: ForwardModel, effects: tuple[Effect, ...], *, warm: ModelFit | None = None,
              max_nfev: int = 60) -> ModelFit:
    """Weighted least squares of EI and the effects' parameters; the last effect's starts are
    screened by cost and the ``N_REFINE`` best refined. ``warm``: a fit of the same effects
    minus the last one (its parameters start there)."""
    m = Coordinates(p, effects)
    lo, hi = m.bounds()
    u_prev = warm.u if warm is not None else np.array([math.log(_ei_start(p) / p.EI0)])
    starts = [u_prev]
    if effects and warm is not None and len(warm.effects) == len(effects) - 1:
        new = effects[-1]
        prm = m.params[-1]
        warm_state = warm.state
        starts = []
        for v in new.starts(p, warm_state, warm.residuals.vector):
            u_new = np.array([q.to_internal(float(x)) for q, x in zip(prm, v)])
            starts.append(np.concatenate([u_prev, np.clip(u_new, lo[len(u_prev):],
                                                          hi[len(u_prev):])]))
    elif effects and (warm is None or len(warm.u) != m.k):
        # Cold start: every effect at its first start.
        parts = [u_prev[:1]]
        for e, prm in zip(effects, m.params):
            v = e.starts(p, p.base_state(p.EI0), np.zeros(0))[0] if e.name != "other_traffic" \
                else [q.init for q in prm]
            parts.append(np.array([q.to_internal(float(x)) for q, x in zip(prm, v)]))
        starts = [np.concatenate(parts)]
    starts = [np.clip(s, lo + 1e-12, hi - 1e-12) for s in starts]
    if len(starts) > N_REFINE:
        # Screen with EI re-scaled at each start: the prediction is ∝ 1/EI to first order, so
        # the best scale c follows linearly from the residuals at zero and full prediction.
        # A start whose best scale lies outside [1/SCALE_REACH, SCALE_REACH] makes a response
        # the data reject at every EI within that factor of its own (on a long fast record a
        # wrong acceleration costs 10⁷ times the best start's χ²): it is not refined, unless
        # it is the best one.
        res0 = p.residual_from_prediction(np.zeros((len(p.t), p.n_sensors)))
        costs, reach = [], []
        for s in starts:
            res1 = p.residual_vector(m.state(s))
            pm = res0 - res1
            c = float(res0 @ pm / (pm @ pm)) if pm @ pm > 0 else 1.0
            reach.append(1.0 / SCALE_REACH <= c <= SCALE_REACH)
            c = min(max(c, 1.0 / SCALE_REACH), SCALE_REACH)
            s[0] = np.clip(s[0] - math.log(c), lo[0], hi[0])
            costs.append(float(np.sum((res0 - c * pm) ** 2)))
        order = np.argsort(costs)
        starts = [starts[i] for k, i in enumerate(order[:N_REFINE]) if k == 0 or reach[i]]
    best = None
    for s in starts:
        sol = scipy.optimize.least_squares(m.residual, s, bounds=(lo, hi), method="trf",
                                           x_scale=1.0, ftol=1e-7, xtol=1e-7, gtol=1e-8,
                                           max_nfev=max_nfev * m.k)
        if best is None or sol.cost < best.cost:
            best = sol
    r = best.fun
    J = best.jac
    norms = np.linalg.norm(J, axis=0)
    ok_cols = norms > 0
    if np.all(ok_cols):
        sv = np.linalg.svd(J / norms, compute_uv=False)
        cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    else:
        cond = math.inf
    JtJ = J.T @ J
    cov = np.linalg.pinv(JtJ)
    su = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    res = summarize(p, r, m.k)
    bic = res.chi2 + m.k * math.log(res.n)
    identifiable = cond <= COND_LIMIT
    note = "" if identifiable else (f"Jacobian condition {cond:.3g} > {COND_LIMIT:.0e}: "
                                    "not identifiable with these sensors")
    return ModelFit(effects, m.values(best.x), m.stds(best.x, su), best.x, res, bic, cond,
                    identifiable, m.state(best.x), note)


def _ei_start(p: ForwardModel) -> float:
    return p.EI0
