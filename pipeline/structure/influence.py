"""Sensor influence lines on an FE beam, by one static solve per sensor (Maxwell–Betti).

For a displacement sensor at node x₀, the deflection at x₀ under a unit load at s equals the
deflection at s under a unit load at x₀ (docs/method.md §3.1): one solve ``u = K⁻¹ e(x₀)`` gives the whole
influence line as the Hermite interpolation of u, exact because the field is cubic between nodes.

For a strain gauge at node x₀, z (m) below the neutral axis, ε = z·M/EI with M the sagging moment
−EI w''. From the element e adjacent to x₀ the end moment is −EI_e·B·d_e (B the curvature row of
the Hermite shape functions at that end) plus, for a load inside e itself, the clamped-end moment of
that load (−a b²/L² at the left end, −a² b/L² at the right end, per unit load). By reciprocity the
first part is again ``N(s) · u`` with ``u = K⁻¹ qₑ``, ``qₑ = −z Lₑᵀ Bᵀ``; the second part is a
local correction that does not depend on EI.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.site.config import SensorSpec
from pipeline.structure.beam import Beam, StaticSolver, hermite_shape, uniform_load


@dataclass(frozen=True)
class InfluenceLine:
    """Response of one sensor to a unit downward load at s: ``N(s)·u + corr(s)``
    (docs/method.md §3.1). Calling it evaluates the line.

    Attributes
    ----------
    sensor : SensorSpec
    u : numpy.ndarray
        The nodal field on all dofs.
    element, end : int
        For strain, where the local correction applies: the element next to the gauge and
        which of its nodes the gauge is on (0 left, 1 right); −1 and 0 for displacement.
    corr_scale : float
        For strain, z / EI_e (m per N·m²), multiplying the clamped-end moment of a load inside
        that element; 0 for displacement.
    """

    sensor: SensorSpec
    u: np.ndarray
    element: int = -1
    end: int = 0  # 0: x₀ is the element's left node, 1: its right node
    corr_scale: float = 0.0

    def __call__(self, beam: Beam, s) -> np.ndarray:
        """The response at each load position.

        Parameters
        ----------
        beam : Beam
            The beam the line was computed on.
        s : float or array_like
            Load positions, m.

        Returns
        -------
        numpy.ndarray
            m/N (displacement) or 1/N (strain).
        """
        dofs, N = hermite_shape(beam, s)
        out = np.einsum("ij,ij->i", N, self.u[dofs])
        if self.corr_scale:
            out = out + self.corr_scale * clamped_end_moment(beam, self.element, self.end, s)
        return out

    def area(self, beam: Beam) -> float:
        """∫ response ds over the whole beam, exact.

        Parameters
        ----------
        beam : Beam

        Returns
        -------
        float
            m²/N (displacement) or m/N (strain).
        """
        total = float(uniform_load(beam) @ self.u)
        if self.corr_scale:
            L = beam.nodes[self.element + 1] - beam.nodes[self.element]
            total += self.corr_scale * (-(L**2) / 12.0)
        return total


def clamped_end_moment(beam: Beam, element: int, end: int, s) -> np.ndarray:
    """The sagging end moment of a fully clamped element under a unit load.

    Left end: −a b²/L²; right end: −a² b/L²; zero for s outside the element.

    Parameters
    ----------
    beam : Beam
    element : int
    end : int
        0 the left end, 1 the right.
    s : float or array_like
        Load positions, m.

    Returns
    -------
    numpy.ndarray
        N·m per N (m).
    """
    s = np.atleast_1d(np.asarray(s, dtype=float))
    x1, x2 = beam.nodes[element], beam.nodes[element + 1]
    L = x2 - x1
    a = s - x1
    b = L - a
    inside = (s >= x1) & (s <= x2)
    m = -(a * b * b) / L**2 if end == 0 else -(a * a * b) / L**2
    return np.where(inside, m, 0.0)


def curvature_row(L: float, end: int) -> np.ndarray:
    """w'' at an element end as a row acting on (w₁, θ₁, w₂, θ₂) (Hermite cubic).

    Parameters
    ----------
    L : float
        The element's length, m.
    end : int
        0 the left end, 1 the right.

    Returns
    -------
    numpy.ndarray
        (4,): 1/m² on deflections, 1/m on slopes.
    """
    if end == 0:
        return np.array([-6.0 / L**2, -4.0 / L, 6.0 / L**2, -2.0 / L])
    return np.array([6.0 / L**2, 2.0 / L, -6.0 / L**2, 4.0 / L])


def sensor_load_vectors(beam: Beam, sensors: list[SensorSpec]):
    """The reciprocal load vector of each sensor and its strain-correction data.

    Parameters
    ----------
    beam : Beam
    sensors : list of SensorSpec
        Each at a node.

    Returns
    -------
    Q : numpy.ndarray
        (n_dof, n_sensors): the sensor's reading is Qᵀq.
    meta : list of (int, int, float)
        Per sensor (element, end, corr_scale), as :class:`InfluenceLine`.

    Raises
    ------
    ValueError
        A sensor not at a node, or of an unknown quantity.
    """
    Q = np.zeros((beam.n_dof, len(sensors)))
    meta = []
    for j, sen in enumerate(sensors):
        i = beam.node_index(sen.x)
        if sen.quantity == "displacement":
            Q[2 * i, j] = 1.0
            meta.append((-1, 0, 0.0))
        elif sen.quantity == "strain":
            e, end = (i, 0) if i < len(beam.nodes) - 1 else (i - 1, 1)
            L = beam.nodes[e + 1] - beam.nodes[e]
            EI_e = beam.EI[e]
            # ε = z·M/EI_e = z·(−EI_e·B·d_e)/EI_e = −z·B·d_e (+ the local clamped-end term)
            Q[2 * e: 2 * e + 4, j] = -sen.z * curvature_row(L, end)
            meta.append((e, end, sen.z / EI_e))
        else:
            raise ValueError(f"sensor {sen.id}: unknown quantity {sen.quantity!r}")
    return Q, meta


def influence_lines(beam: Beam, sensors: list[SensorSpec],
                    solver: StaticSolver | None = None) -> list[InfluenceLine]:
    """The sensors' influence lines: one banded solve per sensor (all right-hand sides at
    once) for the beam as given (docs/method.md §3.1).

    Parameters
    ----------
    beam : Beam
    sensors : list of SensorSpec
        Each at a node.
    solver : StaticSolver, optional
        The beam's factored stiffness, when the caller has it.

    Returns
    -------
    list of InfluenceLine
        In the order of ``sensors``.

    Raises
    ------
    ValueError
        As :func:`sensor_load_vectors`.
    ConfigError
        The structure is a mechanism (:meth:`StaticSolver.of`).
    """
    solver = solver or StaticSolver.of(beam)
    Q, meta = sensor_load_vectors(beam, sensors)
    U = solver.solve(Q)
    return [InfluenceLine(sen, U[:, j], *meta[j]) for j, sen in enumerate(sensors)]
