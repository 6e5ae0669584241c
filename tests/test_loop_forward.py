"""Forward model and residuals of the closed loop against the simulator."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from pipeline.core.site.config import parse_site
from pipeline.identification.record import identify_passage
from pipeline.loop.diagnose import diagnose
from pipeline.loop.forward import ForwardModel
from pipeline.loop.residuals import residuals
from pipeline.sim.scenario import simulate_site
from tests.support.scenarios import EI_TRUE, NOISE, _opts, site_toml


def _noise_free():
    site = parse_site(site_toml(), "<fwd>")
    rec = simulate_site(site, _opts(3, noise_std=0.0))
    ident = identify_passage(site, rec.t, rec.channels)
    return site, rec, ident, ForwardModel.build(site, rec.t, rec.channels, ident)


def test_quasi_static_prediction_is_the_simulators_influence_line_response():
    _, rec, _, p = _noise_free()
    parts = p.predict_parts(p.base_state(EI_TRUE))._asdict()
    for i, s in enumerate(p.sensors):
        qs = rec.response.quasi_static[s.id]
        assert np.max(np.abs(parts["quasi_static"][:, i] - qs)) < 1e-9 * np.abs(qs).max()


def test_predicted_W0_matches_the_measured_integral_at_the_true_EI():
    *_, p = _noise_free()
    r = p.predict(p.base_state(EI_TRUE))
    W_pred = p.weights @ r
    np.testing.assert_allclose(W_pred, p.W_meas, rtol=2e-3)


def test_inertia_correction_sharpens_the_low_passed_prediction():
    *_, p = _noise_free()
    parts = p.predict_parts(p.base_state(EI_TRUE))._asdict()
    y = p.y_lp[p.td_index]
    qs = p.lowpass_columns(parts["quasi_static"])[p.td_index]
    full = p.lowpass_columns(parts["total"])[p.td_index]
    e_qs = np.sqrt(np.mean((y - qs) ** 2))
    e_full = np.sqrt(np.mean((y - full) ** 2))
    print(f"\nlow-passed model error: quasi-static {e_qs:.3e} m, with inertia/damping "
          f"{e_full:.3e} m ({e_qs / e_full:.1f}× smaller)")
    assert e_full < 0.25 * e_qs


def test_residuals_are_noise_sized_on_clean_data_and_flag_a_wrong_EI():
    site = parse_site(site_toml(), "<res>")
    rec = simulate_site(site, _opts(5))
    ident = identify_passage(site, rec.t, rec.channels)
    p = ForwardModel.build(site, rec.t, rec.channels, ident)
    good = residuals(p, p.base_state(ident.EI))
    bad = residuals(p, p.base_state(1.05 * ident.EI))
    assert 0.7 < good.nrms < 1.3 and not good.significant
    assert bad.significant and bad.nrms > 3 * good.nrms
    # Per-sensor statistics: W₀ residual in σ units and quiet windows present.
    assert len(good.per_sensor) == 3 and all(s.quiet_n > 0 for s in good.per_sensor)
    assert all(abs(s.W0_residual) < 5 for s in good.per_sensor)
    assert abs(p.sigma_lp[0] / (NOISE * np.sqrt(2 * p.f_c * p.dt)) - 1) < 0.5


def test_lateral_factor_with_one_vehicle_is_reported_as_confounded():
    site = parse_site(site_toml(), "<eta>")
    rec = simulate_site(site, _opts(7))
    ident = identify_passage(site, rec.t, rec.channels)
    d = diagnose(site, rec.t, rec.channels, ident)
    js = d.to_json()
    assert any("lateral_factor" in n and "confounded" in n for n in js["diagnosis"]["notes"])
    assert any("gain" in n for n in js["diagnosis"]["notes"])
    assert js["effects"] == [] and js["EI"] == js["EI_before"] == ident.EI


def test_a_measured_position_channel_makes_speed_profile_not_applicable():
    site = parse_site(site_toml(), "<x>")
    rec = simulate_site(site, replace(_opts(8), measure_positions=True))
    ident = identify_passage(site, rec.t, rec.channels)
    d = diagnose(site, rec.t, rec.channels, ident)
    cand = {c.name: c for c in d.rounds[0]}
    assert not cand["speed_profile"].tried and "measured" in cand["speed_profile"].reason
