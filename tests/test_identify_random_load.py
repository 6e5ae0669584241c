"""Random axle loads and varying speed.

- Measured axle loads (``F:`` channels) and measured positions (``x:`` channel) of a braking truck
  are used automatically and give EI within 0.1 % noise-free; the declared constant speed on the
  braking record is visibly wrong, and ignoring the measured random loads costs accuracy.
- The second-moment estimator (seed eq. 23a) over an ensemble of passages of one axle with a
  random load converges to the true EI as passages are added, with an honest reported σ.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_site, vehicle

from pipeline.identification.estimate import load_autocorrelation, second_moment_ei
from pipeline.identification.integrals import Window, window_weights
from pipeline.identification.record import identify_passage
from pipeline.sim.dynamics import choose_modes, simulate_response
from pipeline.sim.scenario import SimulationOptions, simulate_site
from pipeline.sim.tracks import AxleTrack, braking_position, random_load_factor
from pipeline.structure.beam import Beam
from pipeline.structure.influence import InfluenceLine, influence_lines
from pipeline.structure.site_model import site_beam

EI_TRUE, MASS = 5.0e8, 3.0e4


def _truck_site():
    sensors = [{"id": "a", "x": 4.0}, {"id": "b", "x": 13.0},
               {"id": "e", "x": 12.0, "quantity": "strain", "z": 0.4}]
    return make_site([8.0, 10.0], sensors,
                     [vehicle("T", 15.0, 0.5, [(1.0e5, 0.0), (1.5e5, 3.0), (1.5e5, 4.3)])],
                     EI=EI_TRUE, mass=MASS, damping=0.03, elements_per_span=10)


def _without(channels: dict, prefix: str) -> dict:
    return {k: v for k, v in channels.items() if not k.startswith(prefix)}


def test_measured_random_axle_loads_are_used():
    site = _truck_site()
    measured, declared = [], []
    for seed in (1, 2, 3):
        opts = SimulationOptions(rate_hz=100.0, pre=3.0, load_rel_std=0.1,
                                 measure_axle_loads=True, seed=seed)
        rec = simulate_site(site, opts)
        res = identify_passage(site, rec.t, rec.channels)
        assert res.load_sources == {a: f"channel F:{a}, declared speed"
                                    for a in ("Ta1", "Ta2", "Ta3")}
        measured.append(res.EI / EI_TRUE - 1)
        declared.append(identify_passage(site, rec.t, _without(rec.channels, "F:")).EI
                        / EI_TRUE - 1)
    assert max(abs(e) for e in measured) <= 1e-3, measured
    # The declared static loads miss the dynamic load's share of the integral.
    assert max(abs(e) for e in declared) > 10 * max(abs(e) for e in measured), (measured,
                                                                                 declared)


def test_braking_truck_with_measured_positions():
    site = _truck_site()
    v = site.vehicles[0]
    positions = {"T": lambda t: braking_position(t, v, t_brake=0.6, decel=6.0, v_min=3.0)}
    opts = SimulationOptions(rate_hz=100.0, pre=3.0, load_rel_std=0.1, measure_axle_loads=True,
                             measure_positions=True, seed=2)
    rec = simulate_site(site, opts, positions=positions)
    # The truck really slowed down on the bridge: 15 m/s at entry, 3 m/s when it leaves.
    x = rec.channels["x:T"]
    on = (x >= 0) & (x - v.length <= site.structure.length)
    speed = np.gradient(x, rec.t)[on]
    assert speed[0] > 14.0 and speed[-1] < 3.5

    res = identify_passage(site, rec.t, rec.channels)
    assert all(src == f"channel F:{a}, channel x:T" for a, src in res.load_sources.items())
    assert abs(res.EI / EI_TRUE - 1) <= 1e-3
    for sr in res.per_sensor:
        assert abs(sr.EI / EI_TRUE - 1) <= 1e-3, sr.id

    # Declared constant speed on the same record: visibly wrong (the truck spends longer on
    # the bridge than v = 15 m/s says, so W0 is larger than the declared load integral).
    wrong = identify_passage(site, rec.t, _without(rec.channels, "x:"))
    assert all("declared speed" in src for src in wrong.load_sources.values())
    assert wrong.EI / EI_TRUE - 1 < -0.05
    wrong2 = identify_passage(site, rec.t, _without(_without(rec.channels, "x:"), "F:"))
    assert wrong2.EI / EI_TRUE - 1 < -0.05


def test_load_autocorrelation():
    rng = np.random.default_rng(5)
    P = 3.0 + rng.standard_normal(500)
    K = load_autocorrelation(P, 499)
    assert K[0] == pytest.approx(np.mean(P**2), rel=1e-12)
    assert K[3] == pytest.approx(np.mean(P[:-3] * P[3:]), rel=1e-12)
    assert K[499] == pytest.approx(P[0] * P[-1], rel=1e-12)
    with pytest.raises(ValueError, match="max_lag"):
        load_autocorrelation(P, 500)


# --- second-moment estimator (seed eq. 23a) ---------------------------------------------------

def influence_weights(beam: Beam, line: InfluenceLine, s: np.ndarray, c: np.ndarray,
                      eta: float = 1.0) -> np.ndarray:
    """g vector of eq. (23a): gⱼ = cⱼ·η·g(x₀, s(tⱼ)) for EI = 1 (zero where the axle is off)."""
    return c * eta * line(beam, s)


def _loads(n_t, rate, P0, rel, band, seeds) -> np.ndarray:
    """Random axle-load histories P = P0·(1 + P_s/P0) of the ensemble, one row per passage."""
    return np.array([P0 * (1.0 + random_load_factor(n_t, rate, rel, band,
                                                    np.random.default_rng(seed)))
                     for seed in seeds])


def test_second_moment_estimator_converges_with_passages():
    L, v, rate = 10.0, 10.0, 100.0
    site = make_site([L], [{"id": "a", "x": 5.0}], EI=EI_TRUE, mass=MASS, damping=0.05)
    sensors = list(site.sensors)
    beam_true = site_beam(site, EI_TRUE)
    t = np.arange(-2.0, 16.0, 1.0 / rate)
    s = v * t
    c = window_weights(t, Window(float(t[0]), float(t[-1])))
    beam1 = site_beam(site, 1.0)
    line = influence_lines(beam1, sensors)[0]
    g = influence_weights(beam1, line, s, c)
    on = np.nonzero(g)[0]
    g_on = g[on[0]:on[-1] + 1]  # the common path: the axle on the span, same samples each time
    # A slow, large random load (body bounce 0.3–3 Hz, 30 %): W0 varies by ~10 % between
    # passages, so the random part of K_PP matters, not only P0².
    n_ens, n_max, P0, rel, band = 10, 80, 1.5e5, 0.3, (0.3, 3.0)

    # The measured W0 of a passage is Σⱼ cⱼ P(tⱼ) g(x0, s(tⱼ)) / EI (the integral identity,
    # tests/test_simulator.py). Checked here on full dynamic simulations of three passages, then
    # used for the whole ensemble (a dynamic simulation per passage would cost ~25 ms each).
    modes = choose_modes(beam_true, rate)
    for P in _loads(len(t), rate, P0, rel, band, (1, 2, 3)):
        r = simulate_response(beam_true, sensors, t, [AxleTrack("a1", "T", s, P)],
                              damping_ratio=0.05, modes=modes)
        dyn = r.values["a"] - r.quasi_static["a"]
        assert np.max(np.abs(dyn)) > 0.05 * np.max(np.abs(r.quasi_static["a"]))
        assert abs(float(c @ r.values["a"]) / float(g @ P / EI_TRUE) - 1) < 1e-4

    errs: dict[int, list] = {5: [], 20: [], 80: []}
    sigs: dict[int, list] = {5: [], 20: [], 80: []}
    first: dict[int, list] = {5: [], 20: [], 80: []}
    spread = []
    for e in range(n_ens):
        P = _loads(len(t), rate, P0, rel, band, range(10_000 + n_max * e, 10_000 + n_max * (e + 1)))
        W0 = P @ g / EI_TRUE
        # Seed eq. (24): time average over each whole load record (the load cell reads it all).
        K = np.array([load_autocorrelation(p, len(g_on) - 1) for p in P])
        spread.append(np.std(W0) / np.mean(W0))
        for n, err_n in errs.items():
            # Disjoint groups of n passages: independent estimates at each ensemble size.
            for k in range(n_max // n):
                EI, sd = second_moment_ei(W0[k * n:(k + 1) * n], g_on,
                                          K[k * n:(k + 1) * n].mean(axis=0))
                err_n.append(EI / EI_TRUE - 1)
                sigs[n].append(sd / EI_TRUE)
                if k == 0:
                    first[n].append(abs(EI / EI_TRUE - 1))
    assert np.mean(spread) > 0.05
    rms = {n: float(np.sqrt(np.mean(np.square(errs[n])))) for n in errs}
    sig = {n: float(np.mean(sigs[n])) for n in sigs}
    # Converges as passages are added (5 → 20 → 80 passages of the same ensembles) ...
    assert rms[80] < rms[20] < rms[5], rms
    assert np.mean(first[80]) < np.mean(first[5])
    # ... at the rate the reported σ (∝ 1/√n) says, and the reported σ explains the error:
    # σ_EI/EI = ½·std(W0²)/(√n·E[W0²]) ≈ spread/√n, ≈ 1.1 % at n = 80 here.
    for n in errs:
        assert 1 / 1.5 < rms[n] / sig[n] < 1.5, (n, rms[n], sig[n])
    # σ estimated from n passages makes err/σ Student-t with n − 1 degrees of freedom: heavy
    # tailed at n = 5 (P(|t₄| > 4) ≈ 1.6 %), so the per-estimate bound is checked from n = 20.
    for n in (20, 80):
        assert np.max(np.abs(errs[n]) / np.array(sigs[n])) < 4.0, n
    assert max(first[80]) < 3.0 * np.mean(spread) / np.sqrt(80)


def test_sigma_with_measured_dynamic_loads_is_the_measurement_noise_only():
    """Issue #12: one 200 kN axle with a 10 % dynamic load (1.5–20 Hz), measured on F: with 1 kN
    white noise at 200 Hz, 10 m/s over 30 m. The dynamic load is measured, so it is no
    uncertainty: σ(EI) comes from the load cell's noise (and the displacement noise), and over
    50 seeds it matches the observed spread of EI (it was 90 × too large)."""
    site = make_site([30.0], [{"id": "mid", "x": 15.0}], [vehicle("T", 10.0, 1.0, [(2.0e5, 0.0)])],
                     EI=2.0e10, mass=8000.0, damping=0.03, elements_per_span=10)
    for w_noise in (0.0, 1e-5):  # load noise alone, and with displacement noise beside it
        errs, sds = [], []
        for seed in range(50):
            opts = SimulationOptions(rate_hz=200.0, pre=3.0, noise_std=w_noise, load_rel_std=0.1,
                                     measure_axle_loads=True, force_noise_std=1000.0, seed=seed)
            rec = simulate_site(site, opts)
            res = identify_passage(site, rec.t, rec.channels, modal_terms=())
            errs.append(res.EI / 2e10 - 1)
            sds.append(res.EI_std / res.EI)
        errs, sds = np.array(errs), np.array(sds)
        ratio = sds.mean() / errs.std(ddof=1)
        assert 0.7 <= ratio <= 1.5, (w_noise, ratio)
        assert 0.85 <= np.mean(np.abs(errs / sds) < 2) <= 1.0, w_noise
        assert abs(errs.mean()) < 3 * errs.std(ddof=1) / np.sqrt(50)  # no bias
