"""The simulator against closed forms: it is the ground truth of every identification test, so
it is checked on its own first.

- A slowly moving load gives the static influence-line response (quasi-static limit), with the
  dynamic deviation vanishing linearly in the speed.
- Natural frequencies of a simply supported FE beam equal (nπ/L)²√(EI/m) to 1e-4.
- The integral identity (docs/method.md §1.6): once the response has decayed, Σ cⱼ w(tⱼ) is the static
  response to the time-integrated load Σ cⱼ η P(tⱼ) N(s(tⱼ)), whatever the dynamics.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_site, rel_err, vehicle

from pipeline.sim.scenario import SimulationOptions, simulate_site
from pipeline.structure import simple_span as ss
from pipeline.structure.beam import StaticSolver, build_beam, consistent_load, eigenmodes
from pipeline.structure.site_model import site_beam

EI, MASS, L = 5.0e8, 3.0e4, 10.0


def _slow_error(v: float) -> float:
    site = make_site([L], [{"id": "a", "x": 4.0}], [vehicle("T", v, 0.5, [(1.0e5, 0.0)])],
                     EI=EI, mass=MASS, damping=0.05)
    rec = simulate_site(site, SimulationOptions(rate_hz=50.0, pre=1.0, tail=2.0))
    s = rec.tracks[0].s
    ref = 1.0e5 * ss.influence_line(L, 4.0, s) / EI
    # The simulator's own quasi-static part is the closed form.
    assert np.max(np.abs(rec.response.quasi_static["a"] - ref)) / ref.max() < 1e-9
    # Noise-free channel = true response.
    assert np.array_equal(rec.channels["w:a"], rec.response.values["a"])
    return float(np.max(np.abs(rec.response.values["a"] - ref)) / ref.max())


def test_slow_load_gives_the_influence_line():
    omega1 = ss.natural_frequencies(L, EI, MASS, 1)[0]
    e1, e2 = _slow_error(0.1), _slow_error(0.2)
    # What is left is the free vibration started by the kink of the load history at entry:
    # relative amplitude ≈ (πv/L)/ω₁ (0.25 % at 0.1 m/s here).
    for v, e in ((0.1, e1), (0.2, e2)):
        assert e < 1.5 * (np.pi * v / L) / omega1
    assert 1.7 < e2 / e1 < 2.3  # linear in v: the limit v → 0 is the static influence line


@pytest.mark.parametrize("n_el", [40, 60])
def test_simply_supported_frequencies(n_el):
    beam = build_beam([L], EI, MASS, elements_per_span=n_el)
    modes = eigenmodes(beam, 5)
    exact = ss.natural_frequencies(L, EI, MASS, 5)
    assert np.max(np.abs(modes.omega / exact - 1)) < 1e-4
    # Mass normalisation φᵀMφ = 1 ⇒ for the sine mode φ = sin(nπx/L)·√(2/(mL)).
    mid = beam.node_index(L / 2)
    assert rel_err(abs(modes.shapes[2 * mid, 0]), np.sqrt(2 / (MASS * L))) < 1e-6


def test_simulator_uses_those_modes_and_two_equal_spans_share_them():
    # Two equal continuous spans: the antisymmetric modes are the simple-span modes.
    site = make_site([L, L], [{"id": "a", "x": 5.0}], [vehicle("T", 10.0, 0.5, [(1e5, 0.0)])],
                     EI=EI, mass=MASS, elements_per_span=40)
    rec = simulate_site(site, SimulationOptions(rate_hz=100.0, pre=1.0, tail=1.0))
    om = rec.response.modes.omega
    assert len(om) >= 3 and np.all(om / (2 * np.pi) < 0.2 * 100.0)
    assert rel_err(om[0], ss.natural_frequencies(L, EI, MASS, 1)[0]) < 1e-4
    assert rel_err(om[2], ss.natural_frequencies(L, EI, MASS, 2)[1]) < 1e-4


@pytest.mark.parametrize("load_rel_std, damping", [(0.0, 0.02), (0.2, 0.05)])
def test_integral_of_response_is_static_response_to_integrated_load(load_rel_std, damping):
    spans = [8.0, 10.0]
    site = make_site(spans, [{"id": "a", "x": 4.0}, {"id": "b", "x": 13.0},
                             {"id": "e", "x": 8.0, "quantity": "strain", "z": 0.4}],
                     [vehicle("T", 12.0, 0.5, [(1.0e5, 0.0), (1.5e5, 3.0)])],
                     EI=EI, mass=MASS, damping=damping)
    # A tail long enough for every mode to decay below 1e-10 of its start.
    tail = 25.0 / (damping * 2 * np.pi * 2.0)
    rec = simulate_site(site, SimulationOptions(rate_hz=100.0, pre=1.0, tail=tail,
                                                load_rel_std=load_rel_std, seed=3))
    t = rec.t
    dt = t[1] - t[0]
    c = np.full(len(t), dt)
    c[0] = c[-1] = dt / 2
    beam = site_beam(site, EI)
    R0 = np.zeros(beam.n_dof)
    for tr in rec.tracks:
        on = (tr.s >= 0) & (tr.s <= beam.length)
        R0 += consistent_load(beam, tr.s[on], (tr.eta * tr.P * c)[on])
    q = StaticSolver.of(beam).solve(R0)
    dynamic_share = 0.0
    for sid in ("a", "b"):
        i = beam.node_index(site.sensor(sid).x)
        w = rec.response.values[sid]
        assert rel_err(float(c @ w), float(q[2 * i])) < 1e-8
        qs = rec.response.quasi_static[sid]
        dynamic_share = max(dynamic_share, float(np.max(np.abs(w - qs)) / np.max(np.abs(qs))))
    # The identity is not trivial here: the dynamic part is a large share of the response.
    assert dynamic_share > 0.1
    # Strain gauge: ∫ε dt equals Σ cⱼ ηP ε₁(s(tⱼ)), the static strain under the integrated load.
    e_int = float(c @ rec.response.values["e"])
    e_static = float(c @ rec.response.quasi_static["e"])
    assert rel_err(e_int, e_static) < 1e-8
