"""Closed forms of a simply supported span (seed §2–3, docs/method.md §3.3) against the FE model, the
simulator and the identification.

- The FE influence line and its area ∫g ds equal the closed forms to 1e-9 (Hermite elements are
  exact for point loads: the static field is cubic between nodes).
- Seed eq. (7): a simulated hammer pulse at x0, measured at x0, gives back the true EI; eq. (6)
  holds at a second sensor.
- Seed eq. (20), the modal series, converges to the exact moving-load result as N grows.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_site, rel_err

from pipeline.identification.integrals import window_weights
from pipeline.identification.record import identify_passage
from pipeline.sim.scenario import SimulationOptions, simulate_site
from pipeline.structure import simple_span as ss
from pipeline.structure.beam import build_beam
from pipeline.structure.influence import SensorSpec, influence_lines

L = 10.0


def _max_rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("x0", [5.0, 3.0, 7.3])
def test_fe_displacement_influence_line_equals_closed_form(x0):
    beam = build_beam([L], 1.0, 1.0, elements_per_span=7, points=[x0])
    line = influence_lines(beam, [SensorSpec("s", x0)])[0]
    # Load positions on and between nodes, and off the beam (zero response).
    s = np.concatenate([np.linspace(0.0, L, 301), beam.nodes, [-1.0, L + 0.5]])
    g_fe = line(beam, s)
    g_cf = ss.influence_line(L, x0, s)
    assert _max_rel(g_fe, g_cf) < 1e-9
    assert g_fe[-1] == 0.0 and g_fe[-2] == 0.0
    assert rel_err(line.area(beam), ss.influence_area(L, x0)) < 1e-9
    if x0 == 5.0:
        assert rel_err(ss.influence_area(L, x0), 5 * L**4 / 384) < 1e-12


def test_fe_influence_lines_obey_maxwell_betti():
    xs = [2.0, 4.5, 8.0]
    beam = build_beam([L], 3.0e8, 1.0, elements_per_span=9, points=xs)
    lines = influence_lines(beam, [SensorSpec(f"s{i}", x) for i, x in enumerate(xs)])
    G = np.array([[ln(beam, np.array([x]))[0] for x in xs] for ln in lines])
    assert np.max(np.abs(G - G.T)) / np.max(np.abs(G)) < 1e-12


@pytest.mark.parametrize("x0", [5.0, 2.5])
def test_fe_moment_influence_line_equals_closed_form(x0):
    z, EI = 0.4, 2.0e9
    beam = build_beam([L], EI, 1.0, elements_per_span=8, points=[x0])
    line = influence_lines(beam, [SensorSpec("e", x0, "strain", z)])[0]
    s = np.linspace(0.0, L, 257)
    M_fe = line(beam, s) * EI / z  # ε = z·M/EI
    assert _max_rel(M_fe, ss.moment_influence_line(L, x0, s)) < 1e-9
    assert rel_err(line.area(beam) * EI / z, ss.moment_influence_area(L, x0)) < 1e-9


def _pulse_site(x0: float, x_other: float, damping: float):
    return make_site([L], [{"id": "at", "x": x0}, {"id": "other", "x": x_other}],
                     pulses=[{"id": "h", "x": x0}], EI=5.0e8, mass=3.0e4, damping=damping)


@pytest.mark.parametrize("x0, damping", [(3.0, 0.05), (5.0, 0.02)])
def test_hammer_pulse_recovers_ei_by_seed_eq7(x0, damping):
    EI = 5.0e8
    site = _pulse_site(x0, 8.0, damping)
    rec = simulate_site(site, SimulationOptions(rate_hz=200.0, pre=3.0, pulse_time=0.5))
    res = identify_passage(site, rec.t, rec.channels)
    assert "point pulse" in res.method
    # Eq. (7) from the same window integrals F0 = ∫F dt and W0(x0) = ∫w dt.
    c = window_weights(rec.t, res.window)
    F0 = float(c @ rec.channels["F:h"])
    W0 = res.per_sensor[0].W0
    EI_eq7 = ss.ei_from_pulse(F0, W0, L, x0)
    # The truncation of the running integral (the noise-free record is cut before the response
    # is below 1e-4 of its peak) is the only error left: well under 1e-4.
    assert rel_err(EI_eq7, EI) < 1e-4
    assert rel_err(res.per_sensor[0].EI, EI_eq7) < 1e-9
    assert rel_err(res.EI, EI) < 1e-4
    # Eq. (6) at the other sensor: W0(x) = F0 g(x, x0) / EI.
    W0_other = res.per_sensor[1].W0
    assert rel_err(W0_other, F0 * float(ss.influence_line(L, 8.0, x0)) / EI) < 1e-4


def _odd_series_errors(x0: float, n_max: int) -> tuple[np.ndarray, np.ndarray]:
    """Relative error of seed eq. (20) cut after N = 1, 3, …, n_max terms, with W0 exact."""
    EI, P, v = 7.0e8, 2.0e5, 12.0
    W0 = P * ss.influence_area(L, x0) / (EI * v)
    assert rel_err(ss.ei_moving_load(P, W0, L, x0, v), EI) < 1e-13
    Ns = np.arange(1, n_max + 1, 2)
    err = np.array([ss.ei_modal_series(P, W0, L, x0, v, int(n)) / EI - 1.0 for n in Ns])
    return Ns, err


def test_modal_series_eq20_converges_monotonically_at_midspan():
    _, err = _odd_series_errors(5.0, 49)
    # At midspan sin(nπ/2) alternates over odd n, so the error after each odd term strictly
    # decreases in magnitude.
    assert np.all(np.diff(np.abs(err)) < 0), err
    assert abs(err[-1]) < 1e-4
    assert abs(ss.ei_modal_series(1.0, 1.0, L, 5.0, 1.0, 50)
               / ss.ei_modal_series(1.0, 1.0, L, 5.0, 1.0, 49) - 1) < 1e-15  # even terms vanish
    # One term is already within 0.5 % on a simple span (what made the paper's choice of few
    # eigenfunctions look safe).
    assert abs(err[0]) < 5e-3


@pytest.mark.parametrize("x0", [1.7, 3.0, 6.4])
def test_modal_series_eq20_error_within_truncation_bound(x0):
    Ns, err = _odd_series_errors(x0, 49)
    # Bound: the neglected terms' absolute sum, relative to the whole series.
    n = np.arange(1, 20001, 2, dtype=float)
    terms = np.sin(n * np.pi * x0 / L) / n**5
    total = terms.sum()
    bound = np.array([np.abs(terms[n > N]).sum() for N in Ns]) / abs(total)
    assert np.all(np.abs(err) <= bound * (1 + 1e-9) + 1e-15)
    assert np.all(np.diff(bound) < 0)
    assert abs(err[-1]) < 1e-4
    # The full series is the closed form: (4/L)(L/π)⁵ Σ_odd sin(nπx0/L)/n⁵ = G(x0).
    assert rel_err(4.0 / L * (L / np.pi) ** 5 * total, ss.influence_area(L, x0)) < 1e-12


def test_drop_weight_pulse_precision_and_honest_sigma_over_50_seeds():
    """Issue #12: a 100 kN, 40 ms half-sine drop weight at 0.3 L of a 20 m span, 500 Hz, 5 µm
    displacement and 0.5 kN force noise, a 16 s record. The force is integrated over the pulse's
    own support and the decayed free vibration is found decayed (an RMS envelope, not a running
    max that noise never lets settle): mean |error| ≤ 1.5 %, σ ≤ 2 %, true EI within 2σ in
    90-98 % of 50 seeds, no window timed out. (It was -9.9 % ± 6.3 %, every window TIMED OUT.)"""

    L = 20.0
    site = make_site([L], [{"id": "p", "x": 0.3 * L}, {"id": "m", "x": 0.5 * L}],
                     pulses=[{"id": "h", "x": 0.3 * L}], EI=5.0e9, mass=5000.0, damping=0.02,
                     elements_per_span=20)
    errs, sds = [], []
    for seed in range(50):
        opts = SimulationOptions(rate_hz=500.0, pre=3.0, tail=12.0, noise_std=5e-6,
                                 force_noise_std=500.0, pulse_peak=1e5, pulse_duration=0.04,
                                 pulse_time=1.0, seed=seed)
        rec = simulate_site(site, opts)
        res = identify_passage(site, rec.t, rec.channels, modal_terms=())
        assert not res.window.timed_out, seed
        errs.append(res.EI / 5.0e9 - 1)
        sds.append(res.EI_std / res.EI)
    errs, sds = np.array(errs), np.array(sds)
    assert np.mean(np.abs(errs)) <= 0.015, np.mean(np.abs(errs))
    assert np.mean(sds) <= 0.02, np.mean(sds)
    assert 0.90 <= np.mean(np.abs(errs / sds) < 2) <= 0.98, np.mean(np.abs(errs / sds) < 2)


def test_the_loop_leaves_a_pulse_test_with_its_w0_result():
    """A lag cannot change W₀, and the quasi-static model cannot describe the free vibration:
    on a pulse test the loop adds no effect and EI stays the W₀ result (it once added time_lag
    and moved EI from -9.9 % to +10 %)."""
    from pipeline.loop.diagnose import PULSE_NOTE, diagnose

    L = 20.0
    site = make_site([L], [{"id": "p", "x": 0.3 * L}], pulses=[{"id": "h", "x": 0.3 * L}],
                     EI=5.0e9, mass=5000.0, damping=0.02, elements_per_span=20)
    opts = SimulationOptions(rate_hz=500.0, pre=3.0, tail=12.0, noise_std=5e-6,
                             force_noise_std=500.0, pulse_peak=1e5, pulse_duration=0.04,
                             pulse_time=1.0, seed=2)
    rec = simulate_site(site, opts)
    res = identify_passage(site, rec.t, rec.channels, modal_terms=())
    d = diagnose(site, rec.t, rec.channels, res)
    assert d.effect_names == () and not d.unexplained and d.EI_reliable
    assert (d.EI_after, d.EI_std) == (res.EI, res.EI_std)
    assert PULSE_NOTE in d.notes
