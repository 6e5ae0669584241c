"""The deck's EI from a gauge line across its width (docs/method.md §3.8).

On a wide deck each gauge carries its own share of the vehicle: what one sensor identifies is
EI/η_i, with η_i its share relative to the whole deck. Integrating across the width removes the
distribution, as integrating over time removes mass and damping: the moments per unit width
m(x, y) of a deck with free edges add up to the beam moment of the whole load,
∫₀ᴮ m dy = M(x), so the width mean of the sensors' W₀/A (W₀ = ∫w dt, A its model value at unit
EI for the whole load) is 1/EI_deck:

    1/EI_deck = (1/B) ∫₀ᴮ W₀(y)/A(y) dy ≈ Σ q_i W₀_i / A_i,

with q_i the quadrature weights of the gauges' positions y_i (trapezoid between gauges, the
outer values held flat to the edges; Σ q_i = 1). The vehicles' ``lateral_factor`` must then be 1:
the deck carries the whole vehicle. Each sensor's share follows as η_i = EI_deck / EI_i (width
mean 1).

Where the approximation lies: (1) the quadrature: gauges sample m(y), and the flat extension to
the edges misses the curvature of the distribution beyond the outer gauges (the error is the
distribution's variation between the outer gauge and the edge, weighted by that strip's width);
(2) the plate's Poisson coupling: the curvature across the width adds ν·[∂w/∂y] at the free edges
to the width integral of the longitudinal curvature, a few per mille for a slab under a lorry;
(3) the deck is one beam along x (no transverse stiffness variation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.config import SiteConfig

#: A line must hold this many gauges with y, spread over this share of the width.
MIN_GAUGES = 3
MIN_COVER = 0.5


@dataclass(frozen=True)
class DeckLine:
    """One gauge line at ``x`` (m): its sensors, their y (m) and weights q, the deck EI
    (N m²) with its standard uncertainty, and each sensor's share η_i (width mean 1)."""

    x: float
    sensors: tuple[str, ...]
    y: tuple[float, ...]
    weights: tuple[float, ...]
    EI: float
    EI_std: float
    shares: dict[str, float]

    def to_json(self) -> dict:
        return {"x": self.x, "sensors": list(self.sensors), "y": list(self.y),
                "weights": list(self.weights), "EI": self.EI, "EI_std": self.EI_std,
                "shares": self.shares}


def width_weights(y: np.ndarray, width: float) -> np.ndarray:
    """Quadrature weights q (Σ q = 1) for the width mean (1/B)∫₀ᴮ f dy of f sampled at the
    sorted positions y (m): trapezoid between samples, f held flat from the outer samples to
    the edges 0 and B."""
    y = np.asarray(y, dtype=float)
    gaps = np.diff(y)
    q = np.zeros(len(y))
    q[:-1] += gaps / 2
    q[1:] += gaps / 2
    q[0] += y[0]
    q[-1] += width - y[-1]
    return q / width


def deck_lines(site: SiteConfig, per_sensor) -> tuple[list[DeckLine], list[str]]:
    """The deck EI of every gauge line across the width (sensors at one x, one quantity, all
    with y, ≥ ``MIN_GAUGES`` of them spread over ≥ ``MIN_COVER`` of the width), and notes on
    lines that do not qualify. ``per_sensor``: the identification's SensorResults."""
    width = site.structure.width
    if width is None:
        return [], []
    spec = {s.id: s for s in site.sensors}
    tol = 1e-4 * site.structure.length
    groups: list[list] = []
    for r in per_sensor:
        s = spec[r.id]
        if s.y is None:
            continue
        for g in groups:
            if abs(spec[g[0].id].x - s.x) <= tol and g[0].quantity == r.quantity:
                g.append(r)
                break
        else:
            groups.append([r])
    out, notes = [], []
    for g in groups:
        g.sort(key=lambda r: spec[r.id].y)
        y = np.array([spec[r.id].y for r in g])
        x = spec[g[0].id].x
        if len(g) < MIN_GAUGES or np.ptp(y) < MIN_COVER * width:
            notes.append(f"gauge line at x = {x:g} m: {len(g)} sensor(s) over {np.ptp(y):.2f} m "
                         f"of the {width:g} m width; a deck EI needs ≥ {MIN_GAUGES} spread over "
                         f"≥ {MIN_COVER:.0%} of it")
            continue
        out.append(_line(g, y, x, width))
    return out, notes


def _line(g, y: np.ndarray, x: float, width: float) -> DeckLine:
    q = width_weights(y, width)
    W = np.array([r.W0 for r in g])
    W_std = np.array([r.W0_std for r in g])
    A = np.array([r.A for r in g])
    A_rel = np.array([r.A_std / r.A if r.A else 0.0 for r in g])
    inv = float(q @ (W / A))  # 1/EI_deck
    # Noise on each W₀ is independent between gauges; the load's uncertainty is common to the
    # line (one vehicle), so its relative σ enters once.
    rel_W = float(np.sqrt(np.sum((q * W_std / A) ** 2))) / abs(inv) if inv else np.inf
    rel_A = float(q @ A_rel)
    EI = 1.0 / inv if inv else np.inf
    EI_std = abs(EI) * float(np.hypot(rel_W, rel_A))
    shares = {r.id: float(EI * r.W0 / r.A) for r in g}
    return DeckLine(float(x), tuple(r.id for r in g), tuple(map(float, y)),
                    tuple(map(float, q)), float(EI), float(EI_std), shares)
