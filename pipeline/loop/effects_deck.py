"""Effects of real decks beyond the beam's own (docs/method.md §3.8, §7.3): ends built into
their abutments (clamped_ends) and the load shared across a wide deck (load_distribution).
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.identification.deck import cross_sections
from pipeline.loop.effect_base import Effect, Param
from pipeline.loop.forward import ForwardModel


class ClampedEnds(Effect):
    """Both end supports fully fixed against rotation (k_r = ∞, the rotation dof eliminated):
    the limit a rotational restraint runs to on a deck built into its abutments. No parameter
    beyond EI, so where k_r would go to its upper bound this model has the same fit for one
    parameter less and wins on BIC, instead of a k_r with σ ≫ k_r."""

    name = "clamped_ends"

    def params(self, p):
        return []

    def identifiable(self, p):
        ends = (p.base_k_r[0], p.base_k_r[-1])
        if all(k is not None and math.isinf(k) for k in ends):
            return False, "the end supports are already declared clamped"
        return True, ""

    def apply(self, p, state, values):
        state.k_r = list(state.k_r)
        for i in (0, len(state.k_r) - 1):
            state.k_r[i] = math.inf


def gauge_lines(p: ForwardModel) -> list[list[int]]:
    """Sensors that share one cross-section (:func:`pipeline.identification.deck.cross_sections`):
    the gauge lines across the width, as lists of sensor indices, ≥ 2 each."""
    return [g for g in cross_sections(p.sensors, p.site.structure.length) if len(g) >= 2]


class LoadDistribution(Effect):
    """Each sensor of a gauge line across the deck carries its own share of the vehicle:
    reading_i = c_i · r_i(EI), the c_i of each line normalised to geometric mean 1
    (docs/method.md §7.3). The mean share and EI enter as share/EI only, and a sensor's gain is
    confounded with its share within a passage (GAIN_NOTE), so what the data fix are the ratios
    between the sensors of a line; EI is then the stiffness for the line's mean share, and
    EI/c_i what sensor i alone would give (its EI/η). Sensors at different x get no share of
    their own: there a factor would mimic the longitudinal effects (a weakened segment, a
    spring)."""

    name = "load_distribution"

    def params(self, p):
        out = []
        for line in gauge_lines(p):
            for i in line[1:]:
                out.append(Param(f"share:{p.sensors[i].id}", 1.0, 0.1, 10.0, "1", log=True))
        return out

    def identifiable(self, p):
        if not gauge_lines(p):
            return False, ("no two sensors share a cross-section: a sensor's share of the load "
                           "cannot be told from the longitudinal model")
        return True, ""

    def apply(self, p, state, values):
        share = np.ones(p.n_sensors) if state.share is None else state.share.copy()
        k = 0
        for line in gauge_lines(p):
            c = np.asarray(values[k:k + len(line) - 1], dtype=float)
            k += len(line) - 1
            share[line[1:]] *= c
            share[line[0]] *= 1.0 / float(np.prod(c))
        state.share = share

    def starts(self, p, state, residual):
        # The ratio of measured to predicted W₀ of each sensor, normalised per line.
        W_pred = p.weights @ p.predict(state)
        ratio = np.where(W_pred != 0, p.W_meas / np.where(W_pred != 0, W_pred, 1.0), 1.0)
        ratio = np.clip(np.abs(ratio), 0.11, 9.0)
        v = []
        for line in gauge_lines(p):
            g = np.exp(np.mean(np.log(ratio[line])))
            v += list(ratio[line[1:]] / g)
        return [np.array(v), np.ones(len(v))]

    def describe(self, p, values, stds, linear=None):
        vals, sds = {}, {}
        k = 0
        for line in gauge_lines(p):
            c = np.asarray(values[k:k + len(line) - 1], dtype=float)
            sc = np.asarray(stds[k:k + len(line) - 1], dtype=float)
            k += len(line) - 1
            c0 = 1.0 / float(np.prod(c))
            # σ of ln c₀ = σ of Σ ln c_k (the correlations between the c_k are left out)
            s0 = c0 * float(np.sqrt(np.sum((sc / c) ** 2)))
            for i, ci, si in [(line[0], c0, s0)] + list(zip(line[1:], c, sc)):
                vals[f"share:{p.sensors[i].id}"] = float(ci)
                sds[f"share:{p.sensors[i].id}"] = float(si)
        return vals, sds
