"""Diagnosis: trace the residual of an identification to the effect the model lacks
(docs/method.md §7.4).

Procedure, on the stacked residual vector of :mod:`pipeline.loop.residuals`:

1. Fit the declared model (EI only) by weighted least squares.
2. For every effect of the library not yet in the model and identifiable from this passage,
   fit model + effect (``scipy.optimize.least_squares``, screened starting grid, warm start for
   the parameters already fitted). Criterion: BIC = χ² + k·ln N (Gaussian residuals with known
   σ; N the number of stacked, nearly independent residuals; k the number of parameters).
3. Numerical identifiability of each candidate at its solution: the column-normalised weighted
   Jacobian must have full rank and condition ≤ ``COND_LIMIT``; otherwise the candidate is
   rejected as not identifiable with these sensors.
4. Acceptance, strict: a candidate with a parameter at a bound of its search range, or with a
   parameter that its σ does not resolve in its natural scale (an amount — a stiffness, a lag,
   a load — with σ ≥ |value|; a location — a position, an entry time, a speed — with σ over half
   of its range), is not accepted. A family of per-sensor or per-vehicle amounts (lags, a
   speed change and an acceleration) needs one member resolved: a braking truck has a real
   deceleration and no speed error, and the family is one effect. Such a candidate is not
   accepted: the data have not identified it. A rotational restraint that runs to its upper
   bound is the clamped-end model, which the library has as an effect of its own (no parameter,
   so it wins on BIC where it fits as well).
5. Add the best candidate only when ΔBIC = BIC(current) − BIC(candidate) > ``DELTA_BIC``
   (10: "very strong evidence" on the Kass–Raftery scale) and it is the missing effect, not a
   part-fit: either its residual is no longer significant, or it removes at least
   ``MIN_SHARE`` of the excess χ² − dof. When no single candidate qualifies but the residual is significant, the pairs of the three best
   singles are tried (the pair must beat the current model by ``DELTA_BIC``, each single by
   ``DELTA_BIC`` too, and pass the same share rule).
6. Repeat until nothing significant is left, at most ``MAX_EFFECTS`` effects (the guard against
   piling up effects until the residual vanishes: each one must pay ln N per parameter and
   beat the threshold).
7. If the final residual is still significant (χ² test at level 10⁻³, see residuals.py), the
   result is ``unexplained: true``: its size and shape are reported and EI is marked unreliable
   with an inflated σ (below).

A pulse test (pulses, no vehicle) is not searched: its free vibration is outside the quasi-static
forward model, so the residual says nothing about a missing effect; EI and σ stay the W₀ result
(``PULSE_NOTE``).

EI and its σ: ``EI_before`` is the core identification. ``EI_after`` is the EI of the final
model (the core's when no effect was added). ``EI_std`` is the fit σ times the Birge ratio
max(1, √(χ²/dof)); when unexplained it is further raised to at least the spread between
EI_before, EI_after and the per-sensor EIs, and ``EI_reliable`` is false.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pipeline.core.site.config import SiteConfig
from pipeline.identification.deck import spanning_gauges, width_weights
from pipeline.identification.record import Identification
from pipeline.loop.effects import (
    GAIN_NOTE,
    Effect,
    EntryTime,
    SpeedProfile,
    gauge_lines,
    library,
)
from pipeline.loop.fit import Coordinates, ModelFit, fit_model
from pipeline.loop.forward import ForwardModel
from pipeline.loop.model_state import ModelState
from pipeline.loop.residuals import shape_of

DELTA_BIC = 10.0
PULSE_NOTE = ("pulse test: the quasi-static forward model does not describe the free vibration "
              "after the pulse, so no effect is fitted to its residual; EI is the W0 result")
MIN_SHARE = 0.9  # of the excess χ² − dof an effect must remove while the residual stays significant
MAX_EFFECTS = 3
BOUND_TOL = 1e-3  # a parameter within this share of its internal range of a bound is "at" it


@dataclass
class Candidate:
    """One candidate tried in a round: its fit (or why it was not tried) and ΔBIC."""

    name: str
    tried: bool
    reason: str = ""
    delta_bic: float = float("nan")
    fit: ModelFit | None = None


@dataclass
class Diagnosis:
    """The closed-loop result of one passage, as returned by :func:`diagnose`.

    Attributes
    ----------
    EI_before, EI_before_std : float
        The core identification's EI and σ, N·m².
    EI_after : float
        The final model's EI, N·m² (the core's when no effect was added and the vehicles
        were not timed by axle hits).
    EI_std : float
        Its σ, N·m²: the fit σ times the Birge ratio, raised to the spread of the estimates
        when unexplained.
    EI_reliable : bool
        False when the residual stays unexplained.
    base, final : ModelFit
        The base model's fit and the final model's.
    rounds : list of list of Candidate
        Every candidate tried, round by round.
    criteria : dict of str to float
        Per added effect, its ΔBIC.
    unexplained : bool
        The final residual is still significant (χ² test at level 10⁻³).
    unexplained_shape : dict or None
        The unexplained residual's size and shape; None when explained.
    notes : list of str
        What was not identifiable, not accepted, or inflated, and why.
    passage : ForwardModel or None
        The forward model the loop fitted.
    n_base : int
        The number of effects in the base model (the entry time, the speed profile).
    pair_bic : dict of str to float
        Per effect accepted as one of a pair, the pair's ΔBIC.
    """

    EI_before: float
    EI_before_std: float
    EI_after: float
    EI_std: float
    EI_reliable: bool
    base: ModelFit
    final: ModelFit
    rounds: list[list[Candidate]]
    criteria: dict[str, float]
    unexplained: bool
    unexplained_shape: dict | None
    notes: list[str] = field(default_factory=list)
    passage: ForwardModel | None = None
    n_base: int = 0  # effects of the base model (the entry time placed from the response)
    pair_bic: dict[str, float] = field(default_factory=dict)  # accepted as a pair: its ΔBIC

    def summary(self) -> str:
        """The diagnosis in words, as ``bridgeid identify`` prints it
        (:func:`format_diagnosis`)."""
        return format_diagnosis(self)

    @property
    def effect_names(self) -> tuple[str, ...]:
        """The effects the loop added (not the base model's parameters)."""
        return self.final.names[self.n_base:]

    def deck_after(self) -> list[dict]:
        """The deck's EI after the loop, per gauge line across the width.

        Returns
        -------
        list of dict
            As :func:`deck_lines` (EI and EI_std in N·m², x in m); empty without effect
            load_distribution, a spanning line, or a forward model.
        """
        if self.passage is None:
            return []
        return deck_lines(self.passage, self.final.state, self.EI_after, self.EI_std)

    def to_json(self) -> dict:
        """The closed-loop keys of the JSON report.

        Returns
        -------
        dict
            To merge into :meth:`Identification.to_json`: EI (the final model's, N·m²),
            EI_before, EI_after, EI_std, EI_reliable, the residuals before and after
            (normalised RMS), the effects added with their parameters and ΔBIC, unexplained,
            and ``diagnosis`` (criterion, candidates, notes, frequencies in Hz).
        """
        p = self.passage
        effects, base = [], {}
        off = 1
        _, coef, coef_std = p.residual_and_coefficients(
            p.predict(self.final.state), self.final.state.drift_free)
        for k, e in enumerate(self.final.effects):
            n = len(e.params(p))
            vals, stds = e.describe(p, self.final.values[off:off + n],
                                    self.final.stds[off:off + n], (coef, coef_std))
            off += n
            if k < self.n_base:
                base[e.name] = {"params": vals, "params_std": stds}
                continue
            crit = {"name": "BIC", "delta_bic": self.criteria[e.name], "threshold": DELTA_BIC}
            if e.name in self.pair_bic:
                crit["pair_delta_bic"] = self.pair_bic[e.name]
            effects.append({"name": e.name, "params": vals, "params_std": stds,
                            "criterion": crit})
        tried = [{"round": i + 1, "name": c.name, "tried": c.tried, "reason": c.reason,
                  "delta_bic": None if not math.isfinite(c.delta_bic) else c.delta_bic,
                  "EI": c.fit.EI if c.fit is not None else None}
                 for i, rnd in enumerate(self.rounds) for c in rnd]
        return {
            "EI": self.EI_after, "EI_before": self.EI_before, "EI_after": self.EI_after,
            "EI_std": self.EI_std, "EI_reliable": self.EI_reliable,
            "residual_before": self.base.residuals.nrms,
            "residual_after": self.final.residuals.nrms,
            "effects": effects, "unexplained": self.unexplained,
            # Parameters of the base model beside EI (the entry time the response gave, when
            # nothing else timed the vehicles), fitted in every model the loop tried.
            **({"base_params": base} if base else {}),
            **({"deck_after": deck} if (deck := self.deck_after()) else {}),
            # When the residual stays unexplained the effects added on the way did not explain
            # it: they are listed but tentative.
            "effects_tentative": self.unexplained,
            "unexplained_shape": self.unexplained_shape,
            "diagnosis": {"criterion": f"BIC = chi2 + k ln N; add when delta BIC > {DELTA_BIC}",
                          "significance": "chi2 test, level 1e-3",
                          "residual_before": self.base.residuals.to_json(),
                          "residual_after": self.final.residuals.to_json(),
                          "candidates": tried, "notes": self.notes,
                          "lowpass_hz": p.f_c, "f1_model_hz": p.f1_hz,
                          "f1_measured_hz": p.meta.get("f1_measured_hz"),
                          "f1_measured_note": p.meta.get("f1_note", ""),
                          "residual_samples": {s.id: s.n
                                               for s in self.final.residuals.per_sensor}},
        }


def deck_lines(p: ForwardModel, state: ModelState, EI: float, EI_std: float) -> list[dict]:
    """The deck's EI per gauge line across the width, EI_deck = EI / Σ q_i c_i
    (docs/method.md §3.8).

    With the shares c_i of effect load_distribution (geometric mean 1 per line), EI is that
    of the line's geometric-mean share, and the width mean Σ q_i c_i turns it into the deck's.

    Parameters
    ----------
    p : ForwardModel
    state : ModelState
        The fitted model's state (its ``share``: the c_i).
    EI, EI_std : float
        The fitted EI and σ, N·m².

    Returns
    -------
    list of dict
        Per spanning gauge line: ``x`` (m), ``sensors``, ``EI`` and ``EI_std`` (N·m²) and
        ``shares``. Empty without shares, a deck width, or a line that spans the width.
    """
    width = p.site.structure.width
    if width is None or state.share is None:
        return []
    out = []
    for group in gauge_lines(p):
        line, why = spanning_gauges(p.sensors, group, width)
        if why:
            continue
        q = width_weights(np.array([p.sensors[i].y for i in line]), width)
        mean_share = float(q @ state.share[line])
        out.append({"x": float(p.sensors[line[0]].x),
                    "sensors": [p.sensors[i].id for i in line],
                    "EI": EI / mean_share, "EI_std": EI_std / mean_share,
                    "shares": {p.sensors[i].id: float(state.share[i] / mean_share)
                               for i in line}})
    return out


def diagnose(site: SiteConfig, t: np.ndarray, channels: dict[str, np.ndarray],
             ident: Identification, *, effects: list[Effect] | None = None,
             passage: ForwardModel | None = None, entry_free: bool = False,
             timing: dict[str, dict[str, float]] | None = None) -> Diagnosis:
    """Close the loop on one passage: trace the residual of its core identification to the
    effect the model lacks (the procedure of the module docstring, docs/method.md §7.4).

    A pulse test (pulses, no vehicle) is not searched: EI and σ stay the identification's.

    Parameters
    ----------
    site : SiteConfig
    t : numpy.ndarray
        Sample times, s.
    channels : dict of str to numpy.ndarray
        The record's columns on ``t`` (SI units).
    ident : Identification
        The core identification of this record.
    effects : list of Effect, optional
        The candidate effects; default: the whole library.
    passage : ForwardModel, optional
        A forward model already built for this record; default: built here.
    entry_free : bool
        The vehicles were placed from the response (no axle detector, no position channel
        timed them): their entry time is then a parameter of the base model
        (:class:`~pipeline.loop.effects.EntryTime`), not reported as a missing effect.
    timing : dict of str to dict of str to float, optional
        The vehicles were timed by axle hits (:meth:`AxleHitMeasurement.timing`: per vehicle,
        ``entry_time_std`` in s and ``crossing_rel_std``, relative): their entry time and
        speed profile are refined in the base model (reported beside EI, never as effects),
        and EI is that of the base fit when no effect is added.

    Returns
    -------
    Diagnosis
    """
    p = passage or ForwardModel.build(site, t, channels, ident)
    p.meta["entry_free"] = bool(entry_free and site.vehicles
                                and not any(p.positions_measured.values()))
    lib = library() if effects is None else list(effects)
    base_effects: tuple[Effect, ...] = (EntryTime(),) if p.meta["entry_free"] else ()
    timed = bool(timing) and bool(site.vehicles) and not p.meta["entry_free"] and \
        SpeedProfile().identifiable(p)[0]
    if timed:
        p.meta["entry_free"] = True  # a lag common to every sensor is the entry's refinement
        p.meta["hit_timing"] = dict(timing)
        base_effects = (EntryTime(), SpeedProfile())
    base = fit_model(p, base_effects)
    if site.pulses and not site.vehicles:
        # A pulse test: after the pulse the structure vibrates freely, which the quasi-static
        # forward model cannot describe, so its residual is no evidence of a missing effect
        # (a time lag fitted to it moved EI by 10 %; a lag cannot change W₀). The loop stays
        # with W₀: EI and σ as identified, the residual reported for information only.
        return Diagnosis(float(ident.EI), float(ident.EI_std), float(ident.EI),
                         float(ident.EI_std), True, base, base, [], {}, False, None,
                         [PULSE_NOTE], p, len(base_effects))
    current = base
    rounds: list[list[Candidate]] = []
    criteria: dict[str, float] = {}
    pair_bic: dict[str, float] = {}  # effect → ΔBIC of the pair it was accepted in
    notes = [GAIN_NOTE]
    for e in lib:
        ok, why = e.identifiable(p)
        if not ok:
            notes.append(f"{e.name}: not identifiable here: {why}")
    n_base = len(base_effects)
    while len(current.effects) - n_base < MAX_EFFECTS:
        if len(current.effects) > n_base and not current.residuals.significant:
            break  # the residual is noise: nothing left to explain (the pile-up guard)
        cands = []
        for e in lib:
            if any(e.name == x.name for x in current.effects):
                continue
            ok, why = e.identifiable(p)
            if not ok:
                cands.append(Candidate(e.name, False, why))
                continue
            fit = fit_model(p, current.effects + (e,), warm=current)
            c = Candidate(e.name, True, fit.note, current.bic - fit.bic, fit)
            cands.append(c)
        rounds.append(cands)
        for c in cands:
            if c.tried and c.fit.identifiable:
                c.reason = acceptance_problem(p, c.fit, (c.name,))
        good = [c for c in cands if c.tried and c.fit.identifiable and not c.reason]
        good.sort(key=lambda c: -c.delta_bic)
        if good and good[0].delta_bic > DELTA_BIC:
            if explains(current, good[0].fit):
                criteria[good[0].name] = good[0].delta_bic
                current = good[0].fit
                continue
            notes.append(f"{good[0].name}: ΔBIC {good[0].delta_bic:.0f} but it removes only "
                         f"{excess_share(current, good[0].fit):.0%} of the excess χ² (needs "
                         f"{MIN_SHARE:.0%}, or no significant residual left): a part-fit, not "
                         "the missing effect")
        if current.residuals.significant and len(good) >= 2 and \
                len(current.effects) - n_base + 2 <= MAX_EFFECTS:
            pair = _best_pair(p, current, good[:3])
            if pair is not None:
                fit, first, second = pair
                # Each member's own ΔBIC: what it adds to the model with the other one; the
                # pair's against the current model is the round's candidate.
                criteria[first.name] = second.fit.bic - fit.bic
                criteria[second.name] = first.fit.bic - fit.bic
                pair_bic[first.name] = pair_bic[second.name] = current.bic - fit.bic
                rounds.append([Candidate("+".join(fit.names[-2:]), True, "pair",
                                         current.bic - fit.bic, fit)])
                current = fit
                continue
        break
    unexplained = bool(current.residuals.significant)
    shape = shape_of(p, current.state, current.residuals) if unexplained else None
    added = len(current.effects) > n_base
    # Vehicles timed by axle hits: the base fit's EI is on the refined timing.
    refit = added or timed
    EI_after = current.EI if refit else float(ident.EI)
    birge = math.sqrt(max(1.0, current.residuals.chi2 / current.residuals.dof))
    EI_std = (current.EI_std if refit else float(ident.EI_std)) * birge
    if unexplained:
        spread = [abs(EI_after - ident.EI)] + [abs(s.EI - EI_after) for s in ident.per_sensor]
        EI_std = max(EI_std, max(spread), 0.01 * EI_after)
        notes.append("residual still significant and no candidate explains it: EI unreliable, "
                     "σ inflated to the spread of the estimates")
    return Diagnosis(float(ident.EI), float(ident.EI_std), float(EI_after), float(EI_std),
                     not unexplained, base, current, rounds, criteria, unexplained, shape, notes,
                     p, n_base, pair_bic)


def acceptance_problem(p: ForwardModel, fit: ModelFit, names: tuple[str, ...]) -> str:
    """Why the parameters of some effects of a fit are not identified (step 4 of the module
    docstring).

    Parameters
    ----------
    p : ForwardModel
    fit : ModelFit
    names : tuple of str
        The effects to check.

    Returns
    -------
    str
        The reason, or ``""`` when they are identified.
    """
    m = Coordinates(p, fit.effects)
    lo, hi = m.bounds()
    su = fit.stds
    off = 1
    for e, prm in zip(fit.effects, m.params):
        if e.name in names:
            resolved = []
            for j, q in enumerate(prm):
                i = off + j
                v, sd = fit.values[i], su[i]
                if min(fit.u[i] - lo[i], hi[i] - fit.u[i]) <= BOUND_TOL * (hi[i] - lo[i]):
                    return (f"{q.name} = {v:.3g} {q.unit} is at a bound of its range "
                            f"[{q.lower:.3g}, {q.upper:.3g}]: not identified")
                if q.log:
                    if not sd < abs(v):
                        return f"{q.name} = {v:.3g} ± {sd:.2g} {q.unit}: σ ≥ value, not identified"
                elif q.role == "location":
                    if not sd < 0.5 * (q.upper - q.lower):
                        return (f"{q.name} = {v:.3g} ± {sd:.2g} {q.unit}: σ over half of its "
                                "range, not identified")
                elif q.min_z > 1.0 and not abs(v) >= q.min_z * sd:
                    return (f"{q.name} = {v:.3g} ± {sd:.2g} {q.unit}: under {q.min_z:g} σ, no "
                            "evidence in the data")
                else:
                    resolved.append(sd < abs(v))
            if resolved and not any(resolved):
                return f"{e.name}: no parameter resolved (σ ≥ |value| for each): not identified"
            why = e.evidence(p, fit.values[off:off + len(prm)])
            if why:
                return why
        off += len(prm)
    return ""


def excess_share(current: ModelFit, fit: ModelFit) -> float:
    """The share of the current model's excess χ² − dof that ``fit`` removes.

    Returns
    -------
    float
        (χ²_current − χ²_fit) / (χ²_current − dof_current); 1 when there is no excess.
    """
    r0, r1 = current.residuals, fit.residuals
    excess = r0.chi2 - r0.dof
    if excess <= 0:
        return 1.0
    return (r0.chi2 - r1.chi2) / excess


def explains(current: ModelFit, fit: ModelFit) -> bool:
    """Whether the effect(s) added in ``fit`` explain the current misfit.

    Returns
    -------
    bool
        True when ``fit`` leaves no significant residual, or removes at least ``MIN_SHARE``
        of the current excess χ².
    """
    return not fit.residuals.significant or excess_share(current, fit) >= MIN_SHARE


def _best_pair(p: ForwardModel, current: ModelFit, top: list[Candidate]):
    """The best pair of the top single candidates that passes the rules (module docstring,
    step 5), as (fit, first candidate, second candidate), or None."""
    best = None
    for i in range(len(top)):
        for j in range(i + 1, len(top)):
            fit = fit_model(p, current.effects + (top[i].fit.effects[-1],
                                                  top[j].fit.effects[-1]), warm=top[i].fit)
            if not fit.identifiable or acceptance_problem(p, fit, fit.names[-2:]):
                continue
            if current.bic - fit.bic <= DELTA_BIC:
                continue
            if any(c.fit.bic - fit.bic <= DELTA_BIC for c in (top[i], top[j])):
                continue
            if not explains(current, fit):
                continue
            if best is None or fit.bic < best[0].bic:
                best = (fit, top[i], top[j])
    return best


def format_diagnosis(d: Diagnosis) -> str:
    """The diagnosis as plain text for the terminal.

    Parameters
    ----------
    d : Diagnosis

    Returns
    -------
    str
        The residual before and after, EI before and after (N·m²), the effects added, the
        base model's parameters, the deck's EI per gauge line, and an unexplained residual.
    """
    js = d.to_json()
    rel = d.EI_after / d.EI_before - 1 if d.EI_before else float("nan")
    lines = ["closed loop:",
             (f"  residual (normalised RMS): before {js['residual_before']:.3f}, after "
              f"{js['residual_after']:.3f}"),
             f"  EI before {d.EI_before:.6e}, after {d.EI_after:.6e} ± {d.EI_std:.2e} N m² "
             f"({rel:+.2%})" + ("" if d.EI_reliable else "  UNRELIABLE")]
    for e in js["effects"]:
        ps = ", ".join(f"{k} = {v:.4g}" for k, v in e["params"].items())
        pair = (f"; accepted as a pair, ΔBIC {e['criterion']['pair_delta_bic']:.1f}"
                if "pair_delta_bic" in e["criterion"] else "")
        lines.append(f"  effect {e['name']} (ΔBIC {e['criterion']['delta_bic']:.1f}{pair}): "
                     f"{ps}")
    if not js["effects"]:
        lines.append("  no effect added")
    for name, b in js.get("base_params", {}).items():
        ps = ", ".join(f"{k} = {v:.4g} ± {b['params_std'][k]:.2g}" for k, v in b["params"].items())
        timed = d.passage is not None and d.passage.meta.get("hit_timing")
        how = "the axle hits' timing refined from the response" if timed else \
            "placed from the response"
        lines.append(f"  base model {name} ({how}): {ps}")
    for deck in d.deck_after():
        lines.append(f"  deck EI after the loop (gauge line at x = {deck['x']:g} m): "
                     f"{deck['EI']:.6e} ± {deck['EI_std']:.2e} N m²")
    if d.unexplained:
        lines.append(f"  UNEXPLAINED residual: {d.unexplained_shape}")
    return "\n".join(lines)
