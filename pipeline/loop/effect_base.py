"""What every effect of the loop's library is (docs/method.md §7.3): its parameters
(:class:`Param`, with the natural scale the acceptance rule reads) and the interface the
diagnosis calls (:class:`Effect`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.loop.forward import ForwardModel
from pipeline.loop.model_state import ModelState

MAX_DERIVED = 16  # load paths kept per passage by derived()
MIN_QUIET_SAMPLES = 3  # decimated residual samples of quiet record needed on each side for a drift
GAIN_NOTE = ("sensor gain is not identifiable against EI within one passage (both enter as "
             "gain/EI); it is not fitted: calibrate the sensors or compare passages")


def derived(p: ForwardModel, key: tuple, make):
    """``make()`` once per ``key`` (an effect's name and the parameter values it depends on):
    a load path an effect computes from its values is then the same array at every evaluation
    with those values, so a finite difference in another parameter (EI, a share) finds the
    model's caches, which hold arrays by identity. The last ``MAX_DERIVED`` are kept."""
    memo = p._derived
    hit = memo.get(key)
    if hit is None:
        if len(memo) >= MAX_DERIVED:
            memo.pop(next(iter(memo)))
        hit = memo[key] = make()
    return hit


@dataclass(frozen=True)
class Param:
    """One effect parameter. Internal coordinate for the optimiser: ln(value) when ``log``,
    else value/scale, so every internal coordinate is O(1).

    ``role`` sets the parameter's natural scale for the acceptance rule of the diagnosis
    (docs/method.md §7.4): ``"amount"`` — a size whose zero means "no effect" (a stiffness, a
    lag, a speed change, a load): it must exceed its σ; ``"location"`` — where or when (a
    position, an entry time, a speed): its σ must stay under half of its range. Log parameters
    are amounts. ``min_z``: how many σ an amount must stand above zero (1 by default; more where
    a spurious fit is cheap, e.g. an undeclared vehicle's load)."""

    name: str
    init: float
    lower: float
    upper: float
    unit: str
    scale: float = 1.0
    log: bool = False
    role: str = "amount"
    min_z: float = 1.0

    def to_internal(self, v: float) -> float:
        return math.log(v) if self.log else v / self.scale

    def to_value(self, u):
        return np.exp(u) if self.log else u * self.scale

    def bounds(self) -> tuple[float, float]:
        if self.log:
            return math.log(self.lower), math.log(self.upper)
        return self.lower / self.scale, self.upper / self.scale


class Effect:
    """Base class. Subclasses set ``name`` and implement params/apply (and may refine
    identifiable/starts/describe)."""

    name = ""

    def params(self, p: ForwardModel) -> list[Param]:
        raise NotImplementedError

    def identifiable(self, p: ForwardModel) -> tuple[bool, str]:
        return True, ""

    def apply(self, p: ForwardModel, state: ModelState, values: np.ndarray) -> None:
        raise NotImplementedError

    def starts(self, p: ForwardModel, state: ModelState, residual: np.ndarray) -> list[np.ndarray]:
        """Starting values (parameter values, not internal) to screen; default the inits.
        state/residual: the current model (without this effect) at its fit."""
        return [np.array([q.init for q in self.params(p)])]

    def n_linear(self, p: ForwardModel) -> int:
        """Parameters fitted by linear least squares inside the residual (counted in BIC)."""
        return 0

    def evidence(self, p: ForwardModel, values: np.ndarray) -> str:
        """Why the fitted values are no evidence of this effect ("" when they are): a check
        beyond the σ rule, for effects that another, declared cause can mimic."""
        return ""

    def describe(self, p: ForwardModel, values: np.ndarray, stds: np.ndarray,
                 linear=None) -> tuple[dict, dict]:
        """Public parameters (name -> value) and their standard uncertainties; linear: the
        (coef, coef_std) of the per-sensor offsets and drifts, (n_s, 2) each."""
        names = [q.name for q in self.params(p)]
        return (dict(zip(names, map(float, values))), dict(zip(names, map(float, stds))))
