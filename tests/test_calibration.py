"""The sensors' calibration uncertainty (``gain_std`` per sensor, pipeline/identification/
calibration.py): declared, it is in EI's σ and the σ stays honest when the gains really are
off; it is reported apart, and a series adds it to EI at the reference as a systematic term
instead of averaging it down."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.errors import ConfigError
from pipeline.core.site.config import parse_site
from pipeline.identification.record import identify_passage
from pipeline.loop.series import SeriesPoint, fit_series
from pipeline.sim.scenario import SensorErrors, SimulationOptions, simulate_site
from tests.support.scenarios import EI_TRUE, NOISE, RATE, site_toml

GAIN_STD = 0.02
SENSORS = ("s1", "s2", "s3")


def _site(gain_std: float | None):
    text = site_toml()
    if gain_std is not None:
        text = text.replace('id = "s', f"gain_std = {gain_std}\nid = \"s")
    return parse_site(text, "<site>")


def _record(site, seed: int, gains: np.ndarray):
    errs = {sid: SensorErrors(noise_std=NOISE, gain=float(g)) for sid, g in zip(SENSORS, gains)}
    return simulate_site(site, SimulationOptions(EI=EI_TRUE, rate_hz=RATE, pre=5.0, seed=seed,
                                                 sensor_errors=errs))


def test_declared_calibration_keeps_sigma_honest_when_the_gains_are_off():
    declared, silent = _site(GAIN_STD), _site(None)
    assert all(s.gain_std == GAIN_STD for s in declared.sensors)
    rng = np.random.default_rng(42)
    z_declared, z_silent, shares = [], [], []
    for seed in range(60):
        rec = _record(declared, seed, 1.0 + GAIN_STD * rng.standard_normal(3))
        a = identify_passage(declared, rec.t, rec.channels)
        b = identify_passage(silent, rec.t, rec.channels)
        z_declared.append((a.EI - EI_TRUE) / a.EI_std)
        z_silent.append((b.EI - EI_TRUE) / b.EI_std)
        assert 0 < a.EI_std_calibration <= a.EI_std and b.EI_std_calibration == 0.0
        shares.append(a.EI_std_calibration / a.EI)
        assert a.to_json()["EI_std_calibration"] == a.EI_std_calibration
    cover = np.mean(np.abs(z_declared) <= 2)
    print(f"\n±2σ coverage: gain_std declared {cover:.0%}, not declared "
          f"{np.mean(np.abs(z_silent) <= 2):.0%}; calibration share of EI "
          f"{np.mean(shares):.3%}")
    assert 0.88 <= cover <= 0.99
    assert np.mean(np.abs(z_silent) <= 2) < 0.7  # the noise alone claims far too much
    # Three gauges of equal weight: about σ_g/√3 of EI.
    assert np.mean(shares) == pytest.approx(GAIN_STD / np.sqrt(3), rel=0.35)


def test_a_series_does_not_average_the_calibration_away():
    site = _site(GAIN_STD)
    gains = np.array([1.03, 0.99, 1.02])  # one installation: the same gains every passage
    points = []
    for seed in range(12):
        rec = _record(site, seed, gains)
        res = identify_passage(site, rec.t, rec.channels)
        points.append(SeriesPoint(res.EI, res.EI_std, 8.0 + seed, None, {},
                                  res.EI_std_calibration))
    fit = fit_series(points)
    c = fit.combined
    rel_cal = np.mean([p.EI_std_calibration / p.EI for p in points])
    # The noise averages down over 12 passages, the calibration does not.
    assert c.EI_ref_std >= rel_cal * c.EI_ref
    assert any("systematic" in n for n in fit.notes)
    # ... and the truth is inside the interval the series reports.
    assert abs(c.EI_ref - EI_TRUE) < 2.5 * c.EI_ref_std, (c.EI_ref, c.EI_ref_std)


def test_gain_std_is_validated():
    with pytest.raises(ConfigError, match=r"sensors\[0\]\.gain_std.*below 0.5"):
        _site(0.7)
    with pytest.raises(ConfigError, match="gain_std"):
        _site(-0.01)
