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

from pipeline.core.site.config import SiteConfig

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


def cross_sections(sensors, length: float) -> list[list[int]]:
    """Indices of ``sensors`` (SensorSpecs) grouped by cross-section: the same x within 1 mm
    per 10 m of structure (``length``, m) and the same quantity, in the order first seen."""
    tol = 1e-4 * length
    groups: list[list[int]] = []
    for i, s in enumerate(sensors):
        for g in groups:
            first = sensors[g[0]]
            if abs(first.x - s.x) <= tol and first.quantity == s.quantity:
                g.append(i)
                break
        else:
            groups.append([i])
    return groups


def spanning_gauges(sensors, group: list[int], width: float) -> tuple[list[int], str]:
    """The sensors of one cross-section that have y, sorted by y, and "" when they make a line
    across the width (≥ ``MIN_GAUGES`` over ≥ ``MIN_COVER`` of it), else why not."""
    line = sorted((i for i in group if sensors[i].y is not None), key=lambda i: sensors[i].y)
    spread = sensors[line[-1]].y - sensors[line[0]].y if line else 0.0
    if len(line) < MIN_GAUGES or spread < MIN_COVER * width:
        return line, (f"gauge line at x = {sensors[group[0]].x:g} m: {len(line)} sensor(s) over "
                      f"{spread:.2f} m of the {width:g} m width; a deck EI needs ≥ {MIN_GAUGES} "
                      f"spread over ≥ {MIN_COVER:.0%} of it")
    return line, ""


def deck_lines(site: SiteConfig, per_sensor) -> tuple[list[DeckLine], list[str]]:
    """The deck EI of every gauge line across the width (sensors at one x, one quantity, all
    with y, ≥ ``MIN_GAUGES`` of them spread over ≥ ``MIN_COVER`` of the width), and notes on
    lines that do not qualify. ``per_sensor``: the identification's SensorResults."""
    width = site.structure.width
    if width is None:
        return [], []
    spec = {s.id: s for s in site.sensors}
    sensors = [spec[r.id] for r in per_sensor]
    out, notes = [], []
    for group in cross_sections(sensors, site.structure.length):
        line, why = spanning_gauges(sensors, group, width)
        if why:
            if line:  # a cross-section with no y at all is not meant as a gauge line
                notes.append(why)
            continue
        y = np.array([sensors[i].y for i in line])
        out.append(_line([per_sensor[i] for i in line], y, sensors[line[0]].x, width))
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
