"""The loop over a campaign: the effects that belong to the bridge, fitted jointly over all
passages with shared parameters (docs/method.md §8.2).

Passage i keeps its own EI_i (temperature and time move it from passage to passage) and its own
per-passage effects (a lag, a speed profile, another vehicle, a drift); the effects of
``BRIDGE_EFFECTS`` (end fixity, support springs, a weakened segment, the load distribution
across the deck) have one parameter vector φ for the whole campaign, the load distribution one
per lane (the shares of the gauges are those of the lane the vehicle drove in; a vehicle
without a declared ``y`` keeps shares of its own). The joint weighted least squares

    min over EI_i, θ_i, φ   Σ_i |r_i(EI_i, θ_i, φ)|²

(r_i the passage's residual of :meth:`pipeline.loop.forward.ForwardModel.residual_vector`, in
σ units) is solved with its block-sparse Jacobian: scipy's trf with ``jac_sparsity`` takes the
finite differences of different passages' columns in one evaluation.

Which bridge effects are shared is decided on the campaign, not on one passage: the candidates
are the bridge effects the per-passage loops accepted (for the end fixity the more frequent of
rotational_restraint and clamped_ends); each is kept when leaving it out of the joint fit costs
more than ``DELTA_BIC`` in the campaign's BIC = χ² + k ln N (k counting a shared parameter
once), with its parameters inside their bounds and σ < |value| (the strict acceptance of one
passage, docs/method.md §7.4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.optimize
import scipy.sparse

from pipeline.loop.diagnose import deck_lines
from pipeline.loop.effect_base import Effect
from pipeline.loop.fit import Coordinates, ModelFit
from pipeline.loop.forward import ForwardModel

BRIDGE_EFFECTS = ("load_distribution", "rotational_restraint", "clamped_ends",
                  "support_springs", "stiffness_loss")
FIXITY = ("rotational_restraint", "clamped_ends")
DELTA_BIC = 10.0
MIN_SHARE_OF_PASSAGES = 0.3  # a bridge effect is a candidate when this share of passages named it
LANE_BIN_M = 0.5  # vehicles whose y differ by less share a lane


@dataclass
class CampaignPassage:
    """One passage of the campaign: a label, its forward model, the model its own loop
    accepted, and its lane key (None: shares of its own)."""

    label: str
    p: ForwardModel
    fit: ModelFit
    lane: str | None = None
    unexplained: bool = False

    @property
    def scale(self) -> float:
        """The Birge ratio of the passage's own fit, ≥ 1: its residual is divided by it, so a
        passage the model fits less well counts less and σ stays honest."""
        r = self.fit.residuals
        return max(1.0, math.sqrt(r.chi2 / r.dof))


def lane_key(y: float | None) -> str | None:
    """The lane of a vehicle from its declared y (m across the deck), binned to LANE_BIN_M."""
    if y is None:
        return None
    return f"y = {round(y / LANE_BIN_M) * LANE_BIN_M:g} m"


@dataclass
class SharedParameter:
    """A parameter shared by the passages of ``group`` ("all" or a lane)."""

    effect: str
    name: str
    group: str
    value: float
    std: float
    unit: str
    at_bound: bool


@dataclass
class CampaignFit:
    """The joint fit: shared effects and parameters, each passage's EI (N m²) and σ before (its
    own loop) and after (joint), χ², N, k and BIC; ``delta_bic``: what leaving each shared effect
    out costs; ``refused``: candidates not kept, with the reason."""

    shared: tuple[str, ...]
    params: list[SharedParameter]
    labels: list[str]
    decks: list[list[dict]]
    EI_before: np.ndarray
    EI_before_std: np.ndarray
    EI: np.ndarray
    EI_std: np.ndarray
    chi2: float
    n: int
    k: int
    bic: float
    delta_bic: dict[str, float] = field(default_factory=dict)
    refused: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return {"shared_effects": list(self.shared),
                "params": [vars(q) for q in self.params],
                "delta_bic": self.delta_bic, "refused": self.refused,
                "chi2": self.chi2, "n": self.n, "k": self.k, "bic": self.bic,
                "passages": [{"label": lb, "EI_before": float(a), "EI_before_std": float(b),
                              "EI": float(c), "EI_std": float(d)} for lb, a, b, c, d in zip(
                                  self.labels, self.EI_before, self.EI_before_std, self.EI,
                                  self.EI_std)],
                "notes": self.notes}


class _Joint:
    """The joint parameter vector: shared blocks (effect, group) first, then per passage
    [ln(EI_i/EI0), its own effects' coordinates]; ``index[i]`` maps it to passage i's
    internal coordinates (:class:`pipeline.loop.fit.Coordinates`, own effects then shared)."""

    def __init__(self, passages: list[CampaignPassage], shared: tuple[str, ...],
                 library: dict[str, Effect]):
        self.passages = passages
        self.shared = shared
        self.coords, self.index, self.local = [], [], []
        self.blocks: dict[tuple[str, str], np.ndarray] = {}
        n_shared = 0
        for cp in passages:
            own = tuple(e for e in cp.fit.effects if e.name not in BRIDGE_EFFECTS)
            c = Coordinates(cp.p, own + tuple(library[s] for s in shared))
            self.coords.append(c)
            self.local.append(own)
        for i, cp in enumerate(passages):
            c = self.coords[i]
            for s, prm in zip(shared, c.params[len(self.local[i]):]):
                key = (s, self.group(cp, s))
                if key not in self.blocks:
                    self.blocks[key] = np.arange(n_shared, n_shared + len(prm))
                    n_shared += len(prm)
        self.n_shared = n_shared
        self.n_own = [1 + sum(len(q) for q in c.params[:len(loc)])
                      for c, loc in zip(self.coords, self.local)]
        off = n_shared
        for cp, n_own in zip(passages, self.n_own):
            idx = list(range(off, off + n_own))
            off += n_own
            for s in shared:
                idx += list(self.blocks[(s, self.group(cp, s))])
            self.index.append(np.array(idx, dtype=int))
        self.size = off

    @staticmethod
    def group(cp: CampaignPassage, effect: str) -> str:
        if effect != "load_distribution":
            return "all"
        return cp.lane if cp.lane is not None else f"passage {cp.label}"

    def residual(self, x: np.ndarray) -> np.ndarray:
        return np.concatenate([c.residual(x[idx]) / cp.scale for c, idx, cp in zip(
            self.coords, self.index, self.passages)])

    def rows(self) -> list[int]:
        """Each passage's residual length: per sensor its W₀ and its time-history samples."""
        return [c.p.n_sensors * (1 + c.p.n_td) for c in self.coords]

    def sparsity(self, rows: list[int]) -> scipy.sparse.csr_matrix:
        S = scipy.sparse.lil_matrix((sum(rows), self.size), dtype=np.int8)
        r0 = 0
        for n, idx in zip(rows, self.index):
            S[r0:r0 + n, idx] = 1
            r0 += n
        return S.tocsr()

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = np.full(self.size, -np.inf), np.full(self.size, np.inf)
        for c, idx in zip(self.coords, self.index):
            a, b = c.bounds()
            lo[idx], hi[idx] = a, b
        return lo, hi

    def k(self) -> int:
        """Parameters counted once: shared blocks, each passage's own, offsets, linear ones."""
        own = sum(c.k - sum(len(q) for q in c.params[len(loc):])
                  for c, loc in zip(self.coords, self.local))
        return own + self.n_shared

    def start(self, warm: dict[tuple[str, str], np.ndarray] | None = None) -> np.ndarray:
        """Start: each passage's own fit; a shared block at the median of the passages whose
        loop fitted that effect, else at the effect's first start."""
        x = np.zeros(self.size)
        seen: dict[tuple[str, str], list[np.ndarray]] = {}
        for i, cp in enumerate(self.passages):
            fitted = _fitted_coordinates(cp)
            c, idx = self.coords[i], self.index[i]
            x[idx[0]] = cp.fit.u[0]
            off = 1
            for e, prm in zip(c.effects, c.params):
                n = len(prm)
                if e.name in fitted and e.name not in self.shared:
                    x[idx[off:off + n]] = fitted[e.name]
                elif e.name in self.shared:
                    key = (e.name, self.group(cp, e.name))
                    seen.setdefault(key, [])
                    if e.name in fitted:
                        seen[key].append(fitted[e.name])
                    elif not seen[key]:
                        v = e.starts(cp.p, cp.fit.state, cp.fit.residuals.vector)[0]
                        seen[key].append(np.array([q.to_internal(float(a))
                                                   for q, a in zip(prm, v)]))
                off += n
        for key, block in self.blocks.items():
            if warm is not None and key in warm:
                x[block] = warm[key]
            elif seen.get(key):
                x[block] = np.median(np.array(seen[key]), axis=0)
        lo, hi = self.bounds()
        return np.clip(x, lo + 1e-9, hi - 1e-9)


def _fitted_coordinates(cp: CampaignPassage) -> dict[str, np.ndarray]:
    """The internal coordinates of each effect in the passage's own fit."""
    out, off = {}, 1
    for e in cp.fit.effects:
        n = len(e.params(cp.p))
        out[e.name] = np.asarray(cp.fit.u[off:off + n], dtype=float)
        off += n
    return out


@dataclass
class _Solved:
    joint: _Joint
    x: np.ndarray
    cov: np.ndarray
    chi2: float
    n: int
    k: int
    converged: bool = True

    @property
    def bic(self) -> float:
        return self.chi2 + self.k * math.log(self.n)

    def shared_start(self) -> dict[tuple[str, str], np.ndarray]:
        return {key: self.x[b] for key, b in self.joint.blocks.items()}


def _solve(passages: list[CampaignPassage], shared: tuple[str, ...], lib: dict[str, Effect],
           warm: _Solved | None = None) -> _Solved:
    """The joint weighted least squares of the module docstring for one set of shared effects;
    the covariance of the joint coordinates is (JᵀJ)⁺ (residuals in σ units)."""
    j = _Joint(passages, shared, lib)
    rows = j.rows()
    lo, hi = j.bounds()
    x0 = j.start(warm.shared_start() if warm is not None else None)
    if warm is not None:
        # Each passage's own coordinates from the warm fit too (its own effects are the same).
        for idx, widx, n in zip(j.index, warm.joint.index, j.n_own):
            x0[idx[:n]] = warm.x[widx[:n]]
        x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
    sol = scipy.optimize.least_squares(j.residual, x0, bounds=(lo, hi), method="trf",
                                       jac_sparsity=j.sparsity(rows), x_scale=1.0,
                                       ftol=1e-7, xtol=1e-7, gtol=1e-8, max_nfev=200)
    J = scipy.sparse.csr_matrix(sol.jac)
    cov = np.linalg.pinv((J.T @ J).toarray())
    return _Solved(j, sol.x, cov, float(sol.fun @ sol.fun), len(sol.fun), j.k(),
                   sol.status != 0)


def _shared_parameters(s: _Solved, effect: str) -> list[SharedParameter]:
    """Values and σ of one shared effect's parameters, per group, with the bound flag."""
    j = s.joint
    out = []
    lo, hi = j.bounds()
    su = np.sqrt(np.clip(np.diag(s.cov), 0.0, None))
    for (name, group), block in j.blocks.items():
        if name != effect:
            continue
        i = next(n for n, cp in enumerate(j.passages) if j.group(cp, name) == group)
        c = j.coords[i]
        prm = c.params[[e.name for e in c.effects].index(name)]
        for q, b in zip(prm, block):
            v = float(q.to_value(s.x[b]))
            sd = abs(v) * su[b] if q.log else q.scale * su[b]
            edge = min(s.x[b] - lo[b], hi[b] - s.x[b]) <= 1e-3 * (hi[b] - lo[b])
            out.append(SharedParameter(name, q.name, group, v, float(sd), q.unit, bool(edge)))
    return out


def _shared_problem(s: _Solved, effect: str) -> str:
    """Why a shared effect's parameters are not identified by the campaign ("" if they are):
    a parameter at a bound, or none resolved (σ < |value|)."""
    params = _shared_parameters(s, effect)
    for q in params:
        if q.at_bound:
            return f"{q.name} ({q.group}) = {q.value:.3g} {q.unit} is at a bound: not identified"
    if params and not any(q.std < abs(q.value) for q in params):
        return f"{effect}: no parameter resolved over the campaign (σ ≥ |value| for each)"
    return ""


def candidates(passages: list[CampaignPassage]) -> tuple[tuple[str, ...], dict[str, int]]:
    """The bridge effects named by at least MIN_SHARE_OF_PASSAGES of the passages' own loops,
    the end fixity as the more frequent of its two forms; and how often each was named."""
    counts = {e: sum(e in cp.fit.names for cp in passages) for e in BRIDGE_EFFECTS}
    need = MIN_SHARE_OF_PASSAGES * len(passages)
    out = [e for e in BRIDGE_EFFECTS if counts[e] >= need and counts[e] > 0]
    if all(f in out for f in FIXITY):
        drop = "rotational_restraint" if counts["clamped_ends"] >= counts[
            "rotational_restraint"] else "clamped_ends"
        out.remove(drop)
    return tuple(out), counts


def fit_campaign(passages: list[CampaignPassage],
                 effects: list[Effect] | None = None) -> CampaignFit:
    """The campaign's shared bridge effects and every passage's EI (module docstring)."""
    from pipeline.loop.effects import library

    lib = {e.name: e for e in (library() if effects is None else effects)}
    left_out = [cp.label for cp in passages if cp.unexplained]
    passages = [cp for cp in passages if not cp.unexplained]
    if not passages:
        raise ValueError("no passage with an explained residual: nothing to fit jointly")
    shared, counts = candidates(passages)
    shared = tuple(e for e in shared if e in lib)
    notes = [f"{e}: named by {counts[e]} of {len(passages)} passages' own loops"
             for e in BRIDGE_EFFECTS if counts[e]]
    if left_out:
        notes.append(f"left out of the joint fit (their own loop left the residual "
                     f"unexplained): {', '.join(left_out)}")
    refused: dict[str, str] = {}
    if not shared:
        # Nothing belongs to the bridge: each passage's own fit stands.
        EI = np.array([cp.fit.EI for cp in passages])
        sd = np.array([cp.fit.EI_std for cp in passages])
        chi2 = sum(cp.fit.residuals.chi2 for cp in passages)
        n = sum(cp.fit.residuals.n for cp in passages)
        k = sum(Coordinates(cp.p, cp.fit.effects).k for cp in passages)
        decks = [deck_lines(cp.p, cp.fit.state, cp.fit.EI, cp.fit.EI_std) for cp in passages]
        return CampaignFit((), [], [cp.label for cp in passages], decks, EI, sd, EI, sd, chi2,
                           n, k, chi2 + k * math.log(n), {}, {}, notes)
    full = _solve(passages, shared, lib)
    for e in shared:
        why = _shared_problem(full, e)
        if why and e == "rotational_restraint" and "clamped_ends" in lib:
            # k_r at its upper bound is the clamped end (fewer parameters, same fit).
            alt = tuple("clamped_ends" if x == e else x for x in shared)
            trial = _solve(passages, alt, lib, full)
            if not _shared_problem(trial, "clamped_ends"):
                refused[e] = why + "; the clamped ends are fitted instead"
                shared, full = alt, trial
                continue
        if why:
            refused[e] = why
    if refused:
        shared = tuple(e for e in shared if e not in refused)
        full = _solve(passages, shared, lib, full)
    delta: dict[str, float] = {}
    for e in shared:
        without = _solve(passages, tuple(x for x in shared if x != e), lib, full)
        delta[e] = without.bic - full.bic
        if delta[e] <= DELTA_BIC:
            refused[e] = (f"leaving it out costs ΔBIC = {delta[e]:.3g} ≤ {DELTA_BIC:g} over the "
                          "campaign")
    if any(e in refused for e in shared):
        shared = tuple(e for e in shared if e not in refused)
        full = _solve(passages, shared, lib, full)
    params = [q for e in shared for q in _shared_parameters(full, e)]
    if not full.converged:
        notes.append("the joint fit stopped at its evaluation limit (200): its values are the "
                     "last iterate, not a converged minimum")
    EI, EI_std = _passage_EI(full)
    return CampaignFit(shared, params, [cp.label for cp in passages], _passage_decks(full, EI, EI_std),
                       np.array([cp.fit.EI for cp in passages]),
                       np.array([cp.fit.EI_std for cp in passages]), EI, EI_std,
                       full.chi2, full.n, full.k, full.bic,
                       {e: delta[e] for e in shared}, refused, notes)


def _passage_decks(s: _Solved, EI: np.ndarray, EI_std: np.ndarray) -> list[list[dict]]:
    """Each passage's deck EI per spanning gauge line with the shared shares
    (:func:`pipeline.loop.diagnose.deck_lines`)."""
    return [deck_lines(c.p, c.state(s.x[idx]), EI[i], EI_std[i])
            for i, (c, idx) in enumerate(zip(s.joint.coords, s.joint.index))]


def _passage_EI(s: _Solved) -> tuple[np.ndarray, np.ndarray]:
    """Each passage's EI (N m²) and σ from the joint fit (u[0] = ln(EI/EI0))."""
    su = np.sqrt(np.clip(np.diag(s.cov), 0.0, None))
    EI, sd = [], []
    for cp, c, idx in zip(s.joint.passages, s.joint.coords, s.joint.index):
        v = c.p.EI0 * math.exp(s.x[idx[0]])
        EI.append(v)
        sd.append(v * su[idx[0]])
    return np.array(EI), np.array(sd)


def campaign_passage(label: str, diag, lane_y: float | None) -> CampaignPassage:
    """A passage's diagnosis (:class:`pipeline.loop.diagnose.Diagnosis`) as a member of the
    campaign; the forward model's caches are emptied, so it travels light between processes."""
    p = diag.passage
    p._ops.clear()
    p._parts.clear()
    return CampaignPassage(label, p, diag.final, lane_key(lane_y), bool(diag.unexplained))


def weighted_scatter(EI: np.ndarray, EI_std: np.ndarray) -> float:
    """Weighted standard deviation of EI about its weighted mean, relative to that mean."""
    w = 1.0 / np.asarray(EI_std, float) ** 2
    mean = float(w @ EI / w.sum())
    return float(np.sqrt(w @ (EI - mean) ** 2 / w.sum()) / mean)


def format_campaign(cf: CampaignFit) -> list[str]:
    """Terminal lines: the shared effects and parameters, ΔBIC, what was refused, scatter."""
    head = (f"campaign fit over {len(cf.labels)} passages: shared effects "
            f"{', '.join(cf.shared) or 'none'} (χ² = {cf.chi2:.4g}, N = {cf.n}, k = {cf.k})")
    lines = [head]
    for e in cf.shared:
        lines.append(f"  {e}: leaving it out costs ΔBIC = {cf.delta_bic[e]:.4g}")
    for q in cf.params:
        where = "" if q.group == "all" else f" [{q.group}]"
        lines.append(f"    {q.name}{where} = {q.value:.5g} ± {q.std:.2g} {q.unit}")
    for e, why in cf.refused.items():
        lines.append(f"  not shared: {e}: {why}")
    lines.append(f"  scatter of EI: own loops {weighted_scatter(cf.EI_before, cf.EI_before_std):.3%}"
                 f" → joint {weighted_scatter(cf.EI, cf.EI_std):.3%}")
    lines += [f"  note: {n}" for n in cf.notes]
    return lines
