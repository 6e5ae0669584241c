"""Reported uncertainty is honest (issue #2, must show 5): over many seeds the true EI lies within
±2 reported σ in ≥ 90 % of them, and the reported σ is within a factor 1.5 of the observed spread.

White displacement noise, and AR(1) coloured noise with correlation times 0.05 s and 0.2 s (the
latter close to the 0.25 s batches of the batch-means estimator in ``integrals.fit_baseline``,
where the AR(1) estimate carries the uncertainty). Each seed is a full dynamic simulation and a full identification (window search included).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_site, vehicle

from pipeline.identify.integrals import fit_baseline
from pipeline.identify.passage import identify_passage
from pipeline.sim.scenario import SensorErrors, SimulationOptions, simulate_site

EI_TRUE = 5.0e8
N_SEEDS = 100


def _site(spans, xs):
    return make_site(spans, [{"id": f"s{i}", "x": x} for i, x in enumerate(xs)],
                     [vehicle("T", 10.0, 0.5, [(1.0e5, 0.0), (1.5e5, 3.0)])],
                     EI=EI_TRUE, mass=3.0e4, damping=0.03, elements_per_span=10)


def _ensemble(site, noise: SensorErrors, seeds):
    EI, sd, coloured, S_ratio = [], [], [], []
    for seed in seeds:
        opts = SimulationOptions(rate_hz=100.0, pre=5.0, seed=seed,
                                 sensor_errors={s.id: noise for s in site.sensors})
        rec = simulate_site(site, opts)
        res = identify_passage(site, rec.t, rec.channels)
        EI.append(res.EI)
        sd.append(res.EI_std)
        # The noise model of the first channel, on the quiet data before the passage.
        quiet = rec.t < res.window.start
        name = f"w:{site.sensors[0].id}"
        base = fit_baseline(rec.t[quiet][-400:], rec.channels[name][quiet][-400:],
                            res.window.start, channel=name)
        coloured.append(base.coloured)
        dt = rec.t[1] - rec.t[0]
        rho = np.exp(-dt / noise.noise_corr_time) if noise.noise_corr_time else 0.0
        S_true = noise.noise_std**2 * dt * (1 + rho) / (1 - rho)  # long-run variance rate
        S_ratio.append(base.rate_var / S_true)
    return np.array(EI), np.array(sd), np.array(coloured), np.array(S_ratio)


def _check_honest(EI, sd):
    z = (EI - EI_TRUE) / sd
    coverage = float(np.mean(np.abs(z) <= 2.0))
    ratio = float(np.mean(sd) / np.std(EI, ddof=1))
    assert coverage >= 0.90, (coverage, ratio)
    assert 1 / 1.5 <= ratio <= 1.5, (coverage, ratio)
    # The noise is large enough to matter (σ well above the noise-free error of ~1e-4).
    assert np.median(sd) / EI_TRUE > 5e-3
    return coverage, ratio


def test_white_noise_single_sensor_coverage():
    site = _site([10.0], [5.0])
    EI, sd, coloured, S_ratio = _ensemble(site, SensorErrors(noise_std=2.0e-4), range(N_SEEDS))
    _check_honest(EI, sd)
    # White noise is (almost always) recognised as white, and its rate S = σ²Δt is recovered.
    assert np.mean(coloured) < 0.1
    assert abs(np.mean(S_ratio) - 1) < 0.05


def test_white_noise_two_spans_two_sensors_coverage():
    site = _site([8.0, 10.0], [3.6, 12.5])
    EI, sd, _, _ = _ensemble(site, SensorErrors(noise_std=1.0e-4), range(1000, 1000 + 60))
    _check_honest(EI, sd)


@pytest.mark.parametrize("corr_time", [0.05, 0.2])
def test_coloured_noise_coverage(corr_time):
    site = _site([10.0], [5.0])
    noise = SensorErrors(noise_std=2.0e-4, noise_corr_time=corr_time)
    EI, sd, coloured, S_ratio = _ensemble(site, noise, range(2000, 2000 + N_SEEDS))
    _check_honest(EI, sd)
    # The colour is detected and the long-run rate recovered (AR(1) estimate from the lag-1
    # autocorrelation; batch means alone underestimate it by ≈ τ/b once τ nears the batch).
    assert np.mean(coloured) > 0.9
    assert 0.8 < np.mean(S_ratio) < 1.25
