"""FE influence lines of continuous beams on elastic supports against pycba (an independent
direct-stiffness code, test-only dependency).

pycba's nodal displacements and its bending moments at the evaluation stations are exact (closed-
form member solutions); its deflection *between* nodes is a trapezoidal double integration of the
curvature (error ~(L/npts)²). So each sensor position is made a pycba node by splitting the member
there (a free node: restraint [0, 0], continuity kept), and the deflection is read from the nodal
vector; the moment is read at the station at the start of the member that begins at the sensor.
Both are then exact, and the FE model must agree to ≤ 1e-6 (it does to ~1e-13).

Sign conventions: pycba displacement positive upward, ours positive downward; both use sagging
moment positive and a downward positive point load.
"""

from __future__ import annotations

import numpy as np
import pycba
import pytest

from pipeline.structure.beam import Support, build_beam
from pipeline.structure.influence import SensorSpec, influence_lines


class PycbaModel:
    """A pycba continuous beam with extra free nodes at the sensor positions."""

    def __init__(self, spans, EI, supports: list[Support], sensor_x):
        ends = np.concatenate([[0.0], np.cumsum(spans)])
        nodes = np.array(sorted(set(np.round(ends, 9)) | {round(float(x), 9) for x in sensor_x}))
        restraint = []
        for x in nodes:
            sup = next((s for s in supports if abs(s.x - x) < 1e-9), None)
            if sup is None:
                restraint += [0, 0]
            else:
                restraint += [-1 if sup.k_v is None else sup.k_v,
                              0 if sup.k_r is None else sup.k_r]
        self.nodes = nodes
        self.ba = pycba.BeamAnalysis(L=list(np.diff(nodes)), EI=EI, R=restraint)

    def _load(self, s: float) -> None:
        i = int(np.clip(np.searchsorted(self.nodes, s, side="right") - 1, 0, len(self.nodes) - 2))
        self.ba.set_loads([[i + 1, 2, 1.0, s - self.nodes[i]]])
        self.ba.analyze()

    def deflection_il(self, x0: float, s: np.ndarray) -> np.ndarray:
        """Downward deflection at node x0 under a unit downward load at each s."""
        k = int(np.argmin(np.abs(self.nodes - x0)))
        out = []
        for si in s:
            self._load(si)
            out.append(-self.ba.beam_results.D[2 * k])
        return np.array(out)

    def moment_il(self, x0: float, s: np.ndarray) -> np.ndarray:
        """Sagging moment at node x0 under a unit load at each s."""
        k = int(np.argmin(np.abs(self.nodes - x0)))
        out = []
        for si in s:
            self._load(si)
            if k < len(self.nodes) - 1:
                out.append(self.ba.beam_results.vRes[k].M[1])  # station x = 0 of member k
            else:
                out.append(self.ba.beam_results.vRes[k - 1].M[-2])
        return np.array(out)


def _positions(length: float, n: int = 73) -> np.ndarray:
    rng = np.random.default_rng(7)
    return np.sort(np.concatenate([np.linspace(0.0, length, n), rng.uniform(0, length, 24)]))


def _max_rel(a, b) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


CASES = {
    # name: spans, supports (None: rigid), sensor positions
    "two-span, spring middle, rotational spring left": (
        [10.0, 12.0],
        lambda e: [Support(e[0], None, 3.0e9), Support(e[1], 5.0e7), Support(e[2])],
        [4.0, 10.0, 16.5]),
    "three-span, two elastic bearings": (
        [8.0, 11.0, 8.0],
        lambda e: [Support(e[0]), Support(e[1], 4.0e7), Support(e[2], 2.5e7), Support(e[3])],
        [4.0, 8.0, 13.5, 19.0, 23.0]),
    "three-span, rotational restraint at an interior pier and a spring end": (
        [9.0, 12.0, 9.0],
        lambda e: [Support(e[0], 6.0e7), Support(e[1], None, 8.0e8), Support(e[2]),
                   Support(e[3], 3.0e7, 2.0e9)],
        [0.0, 4.5, 15.0, 25.0, 30.0]),
}


@pytest.mark.parametrize("name", list(CASES))
def test_deflection_influence_lines_match_pycba(name):
    spans, sup_of, xs = CASES[name]
    EI = 2.3e9
    ends = np.concatenate([[0.0], np.cumsum(spans)])
    supports = sup_of(ends)
    beam = build_beam(spans, EI, 500.0, supports, elements_per_span=6, points=xs)
    lines = influence_lines(beam, [SensorSpec(f"s{i}", x) for i, x in enumerate(xs)])
    ref = PycbaModel(spans, EI, supports, xs)
    s = _positions(float(ends[-1]))
    for x0, line in zip(xs, lines):
        g_ref = ref.deflection_il(x0, s)
        assert np.max(np.abs(g_ref)) > 0
        assert _max_rel(line(beam, s), g_ref) <= 1e-6, (name, x0)


@pytest.mark.parametrize("with_springs", [False, True])
def test_moment_influence_lines_match_pycba(with_springs):
    spans, EI, z = [10.0, 12.0], 1.7e9, 0.45
    ends = np.concatenate([[0.0], np.cumsum(spans)])
    supports = ([Support(0.0, None, 2.0e9), Support(10.0, 6.0e7), Support(22.0)] if with_springs
                else [Support(x) for x in ends])
    xs = [3.0, 10.0, 15.5]  # sagging in span 1, hogging over the pier, sagging in span 2
    beam = build_beam(spans, EI, 500.0, supports, elements_per_span=5, points=xs)
    sensors = [SensorSpec(f"e{i}", x, "strain", z) for i, x in enumerate(xs)]
    lines = influence_lines(beam, sensors)
    ref = PycbaModel(spans, EI, supports, xs)
    s = _positions(22.0)
    for x0, line in zip(xs, lines):
        M_ref = ref.moment_il(x0, s)
        M_fe = line(beam, s) * EI / z  # ε = z·M/EI
        assert _max_rel(M_fe, M_ref) <= 1e-6, x0
    # The hogging moment over the rigid pier is negative for a load anywhere on the beam.
    if not with_springs:
        assert np.all(lines[1](beam, s[(s > 0) & (s < 22)]) <= 0)
