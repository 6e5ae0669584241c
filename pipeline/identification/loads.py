"""The time-integrated load R₀ of a passage (seed eqs. 5, 14, 27–28; docs/method.md §2).

R₀ is the consistent nodal load vector of Σ_k ∫ η P_k(t) δ(x − s_k(t)) dt. It does not depend on
the stiffness parameters, so it is computed once per passage and every model evaluation is then one
static solve, K(θ)·Q₀ = R₀ (eq. 29). Where the loads and positions are measured (``F:``/``x:``
channels) the integral is taken on the samples with the same weights as the measured response;
for declared constant loads at a declared constant speed it is exact in closed form:
R₀ = Σ_k η P_k / v · ∫N(s)ᵀ ds.

For strain gauges the clamped-end term of the load inside the gauge's element is integrated too
(see :mod:`pipeline.structure.influence`); it is stored per sensor in ``corr``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.core.errors import DataError
from pipeline.core.site.config import SiteConfig
from pipeline.structure.beam import Beam, consistent_load, uniform_load
from pipeline.structure.influence import InfluenceLine, clamped_end_moment


@dataclass(frozen=True)
class AxleHistory:
    """One load's path as used by the identification: position s (m) and load P (N) on the
    samples, the weights c (s), lateral factor eta, and where each came from."""

    id: str
    s: np.ndarray | None  # None: constant declared speed over the whole structure (closed form)
    P: np.ndarray | float
    eta: float
    speed: float | None = None
    position_source: str = "declared speed"
    load_source: str = "declared load"


@dataclass(frozen=True)
class LoadIntegral:
    """R₀ (N s on every dof) and, per strain sensor id, the clamped-end term (N m s / N·...)."""

    R0: np.ndarray
    corr: dict[str, float] = field(default_factory=dict)
    histories: tuple[AxleHistory, ...] = ()
    # Per force channel: (long-run variance rate of its noise, N² s) for uncertainty propagation.
    force_rate_var: dict[str, float] = field(default_factory=dict)


def passage_histories(site: SiteConfig, t: np.ndarray, channels: dict[str, np.ndarray],
                      *, exclude_vehicles: bool = False) -> list[AxleHistory]:
    """The axle histories of a passage: measured where channels exist, declared otherwise.

    ``x:<vehicle>`` gives the front-axle position (m); ``F:<axle>`` gives the axle's load (N).
    """
    out: list[AxleHistory] = []
    if exclude_vehicles:
        return out
    for v in site.vehicles:
        pos_ch = f"x:{v.id}"
        measured_pos = pos_ch in channels
        for a in v.axles:
            load_ch = f"F:{a.id}"
            measured_load = load_ch in channels
            if not measured_pos and not measured_load and v.acceleration == 0.0:
                out.append(AxleHistory(a.id, None, a.load, v.lateral_factor, v.speed))
                continue
            s = channels[pos_ch] - a.offset if measured_pos else v.position(t) - a.offset
            P = channels[load_ch] if measured_load else a.load
            out.append(AxleHistory(
                a.id, s, P, v.lateral_factor, None,
                f"channel {pos_ch}" if measured_pos else (
                    "declared speed" if v.acceleration == 0.0 else "speed profile"),
                f"channel {load_ch}" if measured_load else "declared load"))
    return out


def load_integral(beam: Beam, histories: list[AxleHistory], weights: np.ndarray,
                  lines: list[InfluenceLine], *, point_loads=()) -> LoadIntegral:
    """Assemble R₀ for the given axle histories and point pulses.

    point_loads: (x, F0) pairs, F0 = ∫F dt in N s (already baseline-corrected), at node x.
    lines: the sensors' influence lines (only their strain corrections are used here).
    """
    R0 = np.zeros(beam.n_dof)
    corr = {ln.sensor.id: 0.0 for ln in lines if ln.corr_scale}
    strain_lines = [ln for ln in lines if ln.corr_scale]
    for h in histories:
        if h.s is None:
            # Constant load at constant speed over the whole structure: ∫ P δ(x − v t) dt
            # = (P/v) over the length, exactly the unit uniform load scaled by P/v.
            scale = h.eta * float(h.P) / h.speed
            R0 += scale * uniform_load(beam)
            for ln in strain_lines:
                L = beam.nodes[ln.element + 1] - beam.nodes[ln.element]
                corr[ln.sensor.id] += scale * (-(L**2) / 12.0)
            continue
        P = np.broadcast_to(np.asarray(h.P, dtype=float), h.s.shape)
        w = h.eta * P * weights
        on = (h.s >= beam.nodes[0]) & (h.s <= beam.nodes[-1]) & (weights != 0)
        if not np.any(on):
            raise DataError(f"axle {h.id}: never on the structure inside the integration window")
        R0 += consistent_load(beam, h.s[on], w[on])
        for ln in strain_lines:
            corr[ln.sensor.id] += float(
                w[on] @ clamped_end_moment(beam, ln.element, ln.end, h.s[on]))
    for x, F0 in point_loads:
        R0[2 * beam.node_index(x)] += F0
        for ln in strain_lines:
            corr[ln.sensor.id] += F0 * float(clamped_end_moment(beam, ln.element, ln.end, x)[0])
    return LoadIntegral(R0, corr, tuple(histories))
