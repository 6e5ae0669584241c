"""Closed forms for a simply supported prismatic span of length L (seed §2, §3; docs/method.md §3.3).

Sign convention: deflection w and load positive downward; sagging moment positive.
Every influence function is for EI = 1; divide by the real EI.
"""

from __future__ import annotations

import numpy as np


def influence_line(L: float, x: float, s) -> np.ndarray:
    """Deflection at x (m) under a unit load at s (m), EI = 1, in m/N·(N m²) = m³.

    Seed eq. (6) with F0/EI = 1, symmetric in (x, s) by Maxwell–Betti.
    """
    s = np.asarray(s, dtype=float)
    a = np.minimum(x, s)
    b = np.maximum(x, s)
    # Load at b, point at a ≤ b:  w = (L−b)·a·(L² − (L−b)² − a²) / (6 L)
    out = (L - b) * a * (L**2 - (L - b) ** 2 - a**2) / (6.0 * L)
    return np.where((s < 0) | (s > L), 0.0, out)


def influence_area(L: float, x: float) -> float:
    """G(x) = ∫₀ᴸ g(x, s) ds, m⁴ (docs/method.md §3.3): x (L³ − 2 L x² + x³) / 24; 5 L⁴/384 at midspan."""
    return x * (L**3 - 2.0 * L * x**2 + x**3) / 24.0


def moment_influence_line(L: float, x: float, s) -> np.ndarray:
    """Bending moment at x (N m) under a unit load at s, in m: (L−b)·a/L with a = min, b = max."""
    s = np.asarray(s, dtype=float)
    a = np.minimum(x, s)
    b = np.maximum(x, s)
    return np.where((s < 0) | (s > L), 0.0, a * (L - b) / L)


def moment_influence_area(L: float, x: float) -> float:
    """∫₀ᴸ M₁(x, s) ds = x (L − x) / 2, m² (docs/method.md §1.4, §3.3)."""
    return x * (L - x) / 2.0


def ei_from_pulse(F0: float, W0: float, L: float, x0: float) -> float:
    """Seed eq. (7): EI = F0 L³ ξ² (1−ξ)² / (3 W0), pulse and sensor both at x0, ξ = x0/L.

    F0 in N s, W0 in m s, returns N m².
    """
    xi = x0 / L
    return F0 * L**3 * xi**2 * (1.0 - xi) ** 2 / (3.0 * W0)


def ei_moving_load(P_total: float, W0: float, L: float, x0: float, v: float) -> float:
    """Exact EI from constant axle loads ΣP (N) at constant speed v (m/s): EI = ΣP·G(x0)/(v·W0)."""
    return P_total * influence_area(L, x0) / (v * W0)


def ei_modal_series(P_total: float, W0: float, L: float, x0: float, v: float, n_terms: int) -> float:
    """Seed eq. (20) with the slip fixed ((nπ/L)⁵, not (nπ/l)⁵), cut after n_terms terms.

    EI = 2P / (W0 L v) · Σₙ [1 − (−1)ⁿ] / (nπ/L)⁵ · sin(nπ x0 / L).
    """
    n = np.arange(1, n_terms + 1, dtype=float)
    terms = (1.0 - (-1.0) ** n) / (n * np.pi / L) ** 5 * np.sin(n * np.pi * x0 / L)
    return 2.0 * P_total / (W0 * L * v) * float(np.sum(terms))


def natural_frequencies(L: float, EI: float, m: float, n_modes: int) -> np.ndarray:
    """ωₙ = (nπ/L)² √(EI/m), rad/s."""
    n = np.arange(1, n_modes + 1, dtype=float)
    return (n * np.pi / L) ** 2 * np.sqrt(EI / m)
