"""The effect library: what a real passage has that the declared model lacks (docs/method.md §7.3).

Each effect is a small object with its name, its parameters (initial values and bounds), how it
changes the forward model (:meth:`Effect.apply` on a :class:`~pipeline.loop.model_state.ModelState`),
when it is identifiable at all from the passage at hand (:meth:`Effect.identifiable`), and a grid
of starting points for the least-squares fit (:meth:`Effect.starts`). The numerical
identifiability (rank and condition of the Jacobian) is checked by the diagnosis after the fit.

Not in the library, on purpose: a sensor gain. Within one passage a gain g on a channel and EI
enter as g/EI only, so they cannot be told apart; the report says so instead of fitting it.
"""

from __future__ import annotations

from functools import partial

import numpy as np

from pipeline.loop.effect_base import GAIN_NOTE, MIN_QUIET_SAMPLES, Effect, Param, derived
from pipeline.loop.effects_deck import ClampedEnds, LoadDistribution, gauge_lines
from pipeline.loop.start_grid import grid_columns
from pipeline.sim.tracks import AxleTrack

__all__ = ["EFFECT_NAMES", "GAIN_NOTE", "Effect", "Param", "gauge_lines", "library"]


class BaselineDrift(Effect):
    """A linear drift b_i (unit/s) per sensor during the passage: reading += b (t − t₀). The
    offset a_i of every sensor is fitted in every model (by linear least squares, the core does
    the same from its quiet window); this effect frees the drift too, also linearly. A drift
    that a baseline from pre-event data misses adds b T²/2 to W₀ (docs/method.md §5.1)."""

    name = "baseline_drift"

    def params(self, p):
        return []

    def n_linear(self, p) -> int:
        return p.n_sensors

    def identifiable(self, p):
        # From the record itself, not the declared pre_window: the quiet data either side of
        # the window fix the offset and the slope; one side alone must be long enough that a
        # slope is not confused with the start or the tail of the response.
        pre = p.window.start - p.t[0]
        post = p.t[-1] - p.window.end
        n_pre, n_post = int(p.quiet_pre.sum()), int(p.quiet_post.sum())
        if n_pre >= MIN_QUIET_SAMPLES and n_post >= MIN_QUIET_SAMPLES:
            return True, ""
        if post >= 1.0 or pre >= 2.0:
            return True, ""
        return False, (f"the record has {pre:.2f} s of quiet data before the event and "
                       f"{post:.2f} s after the decay ({n_pre} and {n_post} residual samples): "
                       f"a drift needs {MIN_QUIET_SAMPLES} samples on both sides, ≥ 1 s after "
                       "or ≥ 2 s before")

    def apply(self, p, state, values):
        state.drift_free = True

    def describe(self, p, values, stds, linear=None):
        coef, coef_std = linear
        return ({f"drift:{s.id}": float(coef[i, 1]) for i, s in enumerate(p.sensors)},
                {f"drift:{s.id}": float(coef_std[i, 1]) for i, s in enumerate(p.sensors)})


class SupportSprings(Effect):
    """One common vertical bearing stiffness k_v (N/m) at every support declared rigid."""

    name = "support_springs"

    def _scale(self, p) -> float:
        return 48.0 * p.EI0 / max(p.site.structure.spans) ** 3

    def params(self, p):
        k = self._scale(p)
        return [Param("k_v", 30.0 * k, 1e-2 * k, 1e5 * k, "N/m", log=True)]

    def identifiable(self, p):
        if all(kv is not None for kv in p.base_k_v):
            return False, "no rigid support to make elastic (all supports declared as springs)"
        return True, ""

    def apply(self, p, state, values):
        state.k_v = [values[0] if kv is None else kv for kv in state.k_v]

    def starts(self, p, state, residual):
        k = self._scale(p)
        return [np.array([c * k]) for c in (1.0, 5.0, 30.0, 300.0)]


class RotationalRestraint(Effect):
    """Partial fixity k_r (N m/rad) at the two end supports (one common value)."""

    name = "rotational_restraint"

    def _scale(self, p) -> float:
        return p.EI0 / p.site.structure.spans[0]

    def params(self, p):
        k = self._scale(p)
        return [Param("k_r", 0.3 * k, 1e-4 * k, 1e4 * k, "N m/rad", log=True)]

    def apply(self, p, state, values):
        state.k_r = list(state.k_r)
        for i in (0, len(state.k_r) - 1):
            state.k_r[i] = values[0] + (state.k_r[i] or 0.0)

    def starts(self, p, state, residual):
        k = self._scale(p)
        return [np.array([c * k]) for c in (0.05, 0.3, 1.0, 5.0)]


class StiffnessLoss(Effect):
    """A weakened segment centred at x_c (m) of stated length ℓ = ``rel_length`` × span, with
    flexibility excess δ = ℓ (1/f − 1) (m), f = EI_segment / EI. With it, EI is the sound
    stiffness. Quasi-static data determine δ (the extra ∫(1/EI) dx) far better than ℓ and f
    separately, so ℓ is fixed and f reported for that ℓ. Elements partly covered get their
    compliance averaged, so the model is smooth in x_c."""

    name = "stiffness_loss"
    rel_length = 0.1

    def _length(self, p) -> float:
        return self.rel_length * max(p.site.structure.spans)

    def params(self, p):
        L = p.site.structure.length
        return [Param("x_c", 0.5 * L, 0.0, L, "m", scale=0.1 * L, role="location"),
                Param("delta", 0.5, 1e-3, 100.0, "m", log=True)]

    def apply(self, p, state, values):
        xc, delta = values
        ell = self._length(p)
        a, b = xc - ell / 2, xc + ell / 2
        n = p.beam.nodes
        overlap = np.clip(np.minimum(n[1:], b) - np.maximum(n[:-1], a), 0.0, None)
        frac = overlap / np.diff(n)
        state.el_factor = state.el_factor / (1.0 + frac * delta / ell)

    def starts(self, p, state, residual):
        out = []
        for x0, span in zip(p.site.structure.span_ends[:-1], p.site.structure.spans):
            for xi in np.linspace(0.1, 0.9, 9):
                for d in (0.3, 3.0):
                    out.append(np.array([x0 + xi * span, d]))
        return out

    def describe(self, p, values, stds, linear=None):
        ell = self._length(p)
        xc, delta = values
        f = 1.0 / (1.0 + delta / ell)
        f_std = f * f * stds[1] / ell
        return ({"x_c": float(xc), "delta": float(delta), "length": ell, "factor": float(f)},
                {"x_c": float(stds[0]), "delta": float(stds[1]), "length": 0.0,
                 "factor": float(f_std)})


class SpeedProfile(Effect):
    """Speed correction Δv (m/s) and constant acceleration a (m/s²) from the entry time, for
    each vehicle whose position is not measured (an ``x:`` channel is used as measured). The
    speed never falls below ``v_min`` (the vehicle keeps rolling)."""

    name = "speed_profile"
    v_min = 0.5

    def _vehicles(self, p):
        return [v for v in p.site.vehicles if not p.positions_measured.get(v.id, False)]

    def params(self, p):
        out = []
        for v in self._vehicles(p):
            out.append(Param(f"dv:{v.id}", 0.0, -0.8 * v.speed, v.speed, "m/s", 1.0))
            out.append(Param(f"a:{v.id}", 0.0, -6.0, 4.0, "m/s^2", 1.0))
        return out

    def identifiable(self, p):
        if not self._vehicles(p):
            return False, "every vehicle's position is measured (x: channels)"
        return True, ""

    def apply(self, p, state, values):
        for k, v in enumerate(self._vehicles(p)):
            v0 = v.speed + values[2 * k]
            # on top of the hits' measured speed change, when they gave one
            acc = values[2 * k + 1] + v.acceleration
            offsets = tuple(tr.offset for tr in state.tracks if tr.vehicle == v.id)
            pos = iter(derived(p, (self.name, v.id, v0, acc, offsets),
                               partial(self._positions, p, v, v0, acc, offsets)))
            state.tracks = [AxleTrack(tr.id, tr.vehicle, next(pos), tr.P, tr.eta, tr.offset)
                            if tr.vehicle == v.id else tr for tr in state.tracks]

    def _positions(self, p, v, v0, acc, offsets) -> list[np.ndarray]:
        """Each axle's position (m) on the sample times, per offset behind the front axle."""
        s = _accelerated(p.t - v.entry_time, v0, acc, self.v_min)
        return [s - off for off in offsets]

    def starts(self, p, state, residual):
        n = len(self._vehicles(p))
        if p.meta.get("hit_timing"):
            return [np.zeros(2 * n)]  # a refinement of the axle hits' timing: small, from 0
        return [np.tile([0.0, a], n) for a in (0.0, -1.5, 1.0)]


def _accelerated(tau: np.ndarray, v0: float, acc: float, v_min: float) -> np.ndarray:
    """Position (m) at time tau after entry: constant speed v0 before, v0 + acc·tau after,
    held at v_min once reached (deceleration) — the speed stays positive."""
    v0 = max(v0, v_min)
    s = v0 * tau
    after = tau > 0
    if acc < 0:
        t_stop = (v0 - v_min) / -acc
        ta = np.minimum(tau, t_stop)
        s_acc = v0 * ta + 0.5 * acc * ta**2 + v_min * np.maximum(tau - t_stop, 0.0)
    else:
        s_acc = v0 * tau + 0.5 * acc * tau**2
    return np.where(after, s_acc, s)


class LateralFactor(Effect):
    """η of every vehicle after the first relative to its declared value (ratio). With one
    vehicle η and EI enter W₀ and r(t) only as η/EI: not identifiable, and said so."""

    name = "lateral_factor"

    def params(self, p):
        return [Param(f"eta_ratio:{v.id}", 1.0, 0.05, 5.0, "1", log=True)
                for v in p.site.vehicles[1:]]

    def identifiable(self, p):
        if len(p.site.vehicles) < 2:
            return False, ("one vehicle: η and EI are confounded (the data fix η/EI only); "
                           "a second vehicle in another lane, or a known η, is needed")
        return True, ""

    def apply(self, p, state, values):
        ratio = {v.id: r for v, r in zip(p.site.vehicles[1:], values)}
        state.tracks = [AxleTrack(tr.id, tr.vehicle, tr.s, tr.P, tr.eta * ratio[tr.vehicle],
                              tr.offset) if tr.vehicle in ratio else tr for tr in state.tracks]

    def starts(self, p, state, residual):
        n = len(p.site.vehicles) - 1
        return [np.full(n, r) for r in (1.0, 0.6, 1.5)]


LAG_START = 0.05  # s: the lag fit's starts either side of zero, where they reach beyond it


class TimeLag(Effect):
    """A time lag τ_i (s) of each response channel relative to the load timing: reading(t) =
    r(t − τ). It shifts the time history only; W₀ is unchanged once the response has decayed,
    so a lag biases EI little — its signature is in the time-domain residual.

    When the vehicles' entry was placed from the response (:class:`EntryTime` in the base
    model), a lag common to every sensor is that entry time: only the lags of the other
    sensors relative to the first are parameters (the first's is 0)."""

    name = "time_lag"

    def _lagged(self, p):
        return p.sensors[1:] if entry_is_free(p) else p.sensors

    def params(self, p):
        lim = 1.0 / p.f_c
        return [Param(f"lag:{s.id}", 0.0, -lim, lim, "s", 0.01) for s in self._lagged(p)]

    def identifiable(self, p):
        if not self._lagged(p):
            return False, ("one sensor and the entry time placed from the response: its lag "
                           "is the entry time, fitted in the base model")
        return True, ""

    def apply(self, p, state, values):
        lags = np.asarray(values)
        if entry_is_free(p):
            lags = np.concatenate([[0.0], lags])
        state.lag = state.lag + lags

    def starts(self, p, state, residual):
        n = len(self._lagged(p))
        # The residual keeps frequencies up to f_c: a lag within a quarter of that period lies
        # in the basin of the fit from zero, which reaches it. Starts there would only find
        # the same solution again (a second refinement of 0.6 s on a minute at 1 kHz).
        if LAG_START < 0.25 / p.f_c:
            return [np.zeros(n)]
        return [np.zeros(n), np.full(n, LAG_START), np.full(n, -LAG_START)]


ENTRY_SHIFT_S = 0.25  # s: range of the entry time fitted in the base model, either side


def entry_is_free(p) -> bool:
    """True when the vehicles' entry time is a parameter of the base model (it was placed from
    the response, not timed by axle detectors or measured positions)."""
    return bool(p.meta.get("entry_free"))


class EntryTime(Effect):
    """The shift δ (s) of the declared vehicles' entry time, in the *base* model when no axle
    detector or position channel timed it and it was placed from the response (the matched
    filter of :mod:`pipeline.identification.entry_time`, or the onset): a common shift of every
    load path is reading(t) = r(t − δ) on every sensor. Not a missing effect — the time the
    data give for an entry nothing else measured — so it is never searched, and its value and
    σ are reported beside EI."""

    name = "entry_time"

    def params(self, p):
        return [Param("entry_shift", 0.0, -ENTRY_SHIFT_S, ENTRY_SHIFT_S, "s", 0.01)]

    def apply(self, p, state, values):
        state.lag = state.lag + float(values[0])

    def starts(self, p, state, residual):
        return [np.zeros(1)]


RIDE_ALONG_SPEED = 0.15  # relative speed difference under which an extra axle rides along
RIDE_ALONG_S = 0.2  # s around a declared vehicle's entry (front to last axle)


class OtherTraffic(Effect):
    """An undeclared vehicle: one equivalent axle of load P (N) entering at t_e (s) at constant
    speed v (m/s) in the declared direction. Grid over (t_e, v) with P solved linearly at each
    node, then refined by the joint fit."""

    name = "other_traffic"

    def _P_scale(self, p) -> float:
        return max((v.total_load for v in p.site.vehicles), default=1e5)

    def params(self, p):
        P0 = self._P_scale(p)
        return [Param("t_entry", p.window.start, p.t[0], p.t[-1], "s", 1.0, role="location"),
                Param("speed", 15.0, 2.0, 45.0, "m/s", 1.0, role="location"),
                # 3σ: a small "vehicle" overlapping the declared one soaks up any model error
                # of the same timing; an undeclared vehicle must be evident in the data.
                Param("load", 0.3 * P0, 0.0, 5.0 * P0, "N", 0.1 * P0, min_z=3.0)]

    def evidence(self, p, values):
        # A "vehicle" riding with a declared one — about its speed, entering while it enters —
        # is that vehicle's speed or timing error, which speed_profile describes: a second
        # vehicle must stand apart in time or in speed.
        te, v, _ = values
        for veh in p.site.vehicles:
            t_last = veh.entry_time + veh.length / veh.speed
            if abs(v / veh.speed - 1) < RIDE_ALONG_SPEED and \
                    veh.entry_time - RIDE_ALONG_S <= te <= t_last + RIDE_ALONG_S:
                return (f"an equivalent axle at {v:.1f} m/s entering at {te:.2f} s rides with "
                        f"vehicle {veh.id} ({veh.speed:.1f} m/s, entering {veh.entry_time:.2f}–"
                        f"{t_last:.2f} s): no evidence of a second vehicle")
        return ""

    def apply(self, p, state, values):
        te, v, P = values
        state.tracks = state.tracks + [derived(p, (self.name, te, v, P), partial(
            _equivalent_axle, p.t, te, v, P))]

    def starts(self, p, state, residual):
        L = p.site.structure.length
        U, _, _ = p.fields(state)
        nodes = []
        t_last = p.window.end - p.window.tail
        for v in (6.0, 10.0, 15.0, 20.0, 28.0):
            for te in np.arange(p.window.start - 0.5 * L / v, t_last - L / v, 0.2):
                nodes.append((te, v))
        if not nodes:
            return super().starts(p, state, residual)
        J = grid_columns(p, nodes, U)
        num = J.T @ residual
        den = np.einsum("ig,ig->g", J, J)
        P = -num / np.where(den > 0, den, np.inf)
        gain = np.where(P > 0, num**2 / np.where(den > 0, den, np.inf), 0.0)
        best = np.argsort(gain)[::-1][:3]
        return [np.array([nodes[g][0], nodes[g][1], max(P[g], 1.0)]) for g in best]


def _equivalent_axle(t: np.ndarray, te: float, v: float, P: float) -> AxleTrack:
    """The undeclared vehicle's axle of load P (N) entering at te (s) at v (m/s)."""
    return AxleTrack("other", "other", v * (t - te), np.full(len(t), P), 1.0)


def _unit(s) -> str:
    return "m" if s.quantity == "displacement" else "1"


def library() -> list[Effect]:
    """The single-passage effect library, in a fixed order (ties go to the earlier one)."""
    return [BaselineDrift(), SupportSprings(), RotationalRestraint(), ClampedEnds(),
            StiffnessLoss(), SpeedProfile(), LateralFactor(), LoadDistribution(), TimeLag(),
            OtherTraffic()]


EFFECT_NAMES = tuple(e.name for e in library()) + ("environmental_trend",)
