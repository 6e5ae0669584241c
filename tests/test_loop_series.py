"""Across passages: the environmental trend of EI over a daily temperature cycle,
the linearity check, and an out-of-library effect that must stay unexplained."""

from __future__ import annotations

import numpy as np

from pipeline.identification.record import identify_passage
from pipeline.loop.diagnose import diagnose
from pipeline.loop.trend import fit_environmental_trend, linearity_check
from tests.support.scenarios import (
    EI_TRUE,
    simulate_gain_step,
    simulate_temperature_series,
    simulate_weight_series,
)


def test_temperature_trend_is_found_and_the_scatter_at_the_reference_shrinks():
    series = simulate_temperature_series(24, seed=1, alpha=-0.004, T_ref=20.0)
    EI, sd, T, h = [], [], [], []
    for hour, temp, sc in series:
        ident = identify_passage(sc.declared, sc.record.t, sc.record.channels)
        EI.append(ident.EI)
        sd.append(ident.EI_std)
        T.append(temp)
        h.append(hour)
    fit = fit_environmental_trend(EI, sd, temperature=T, T_ref=20.0)
    slope_rel = fit.coefficients["slope"] / fit.EI_ref
    print(f"\ntrend: EI(20 °C) = {fit.EI_ref:.5e} ± {fit.EI_ref_std:.1e} (true {EI_TRUE:.5e}); "
          f"slope {slope_rel:+.4%}/°C (true -0.4000%/°C); scatter raw {fit.scatter_raw:.3%} → "
          f"corrected {fit.scatter_corrected:.3%} ({fit.scatter_raw / fit.scatter_corrected:.1f}×)"
          f"; ΔBIC {fit.delta_bic:.1f}")
    assert fit.significant
    assert abs(slope_rel + 0.004) < 0.0008
    assert abs(fit.EI_ref / EI_TRUE - 1) < 0.005
    assert fit.scatter_raw >= 3 * fit.scatter_corrected
    # Without a temperature channel, the daily cycle of time of day finds it too.
    tod = fit_environmental_trend(EI, sd, hours=h)
    print(f"time of day: ΔBIC {tod.delta_bic:.1f}, scatter {tod.scatter_raw:.3%} → "
          f"{tod.scatter_corrected:.3%}")
    assert tod.significant and tod.scatter_raw >= 2 * tod.scatter_corrected


def test_constant_EI_series_has_no_trend():
    rng = np.random.default_rng(4)
    EI = EI_TRUE * (1 + 0.002 * rng.standard_normal(20))
    fit = fit_environmental_trend(EI, np.full(20, 0.002 * EI_TRUE),
                                  temperature=rng.uniform(5, 25, 20))
    assert not fit.significant


def _W0_vs_load(stiffening: float):
    load, W, sd = [], [], []
    for wgt, sc in simulate_weight_series(2, stiffening=stiffening):
        ident = identify_passage(sc.declared, sc.record.t, sc.record.channels)
        s = ident.per_sensor[1]
        load.append(wgt)
        W.append(s.W0)
        sd.append(s.W0_std)
    return linearity_check(load, W, sd)


def test_linearity_check_passes_a_linear_bridge_and_exposes_a_stiffening_bearing():
    lin = _W0_vs_load(0.0)
    nonlin = _W0_vs_load(1.5)
    print(f"\nlinearity: linear bridge p = {lin.p_value:.3g}; stiffening bearing "
          f"p = {nonlin.p_value:.3g}, relative curvature {nonlin.curvature:+.3f}")
    assert lin.linear
    assert not nonlin.linear and nonlin.curvature < 0


def test_gain_step_outside_the_library_is_unexplained_not_a_confident_EI():
    flags, stds = [], []
    for seed in range(3):
        sc = simulate_gain_step(seed)
        ident = identify_passage(sc.declared, sc.record.t, sc.record.channels)
        d = diagnose(sc.declared, sc.record.t, sc.record.channels, ident)
        js = d.to_json()
        flags.append(js["unexplained"])
        stds.append(js["EI_std"] / js["EI"])
        print(f"\ngain step seed {seed}: unexplained {js['unexplained']}, effects "
              f"{[e['name'] for e in js['effects']]}, EI {js['EI'] / EI_TRUE - 1:+.3%} ± "
              f"{js['EI_std'] / js['EI']:.3%}, reliable {js['EI_reliable']}, shape "
              f"{js['unexplained_shape']}")
        if js["unexplained"]:
            assert js["EI_reliable"] is False
            assert js["unexplained_shape"]["worst_sensor"] == "s2"
    assert all(flags)
    assert min(stds) >= 0.01
