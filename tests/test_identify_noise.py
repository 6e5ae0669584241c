"""Reported uncertainty is honest: over many seeds the true EI lies within
±2 reported σ in ≥ 90 % of them, and the reported σ is within a factor 1.5 of the observed spread.

White displacement noise, and AR(1) coloured noise with correlation times 0.05, 0.2 and 0.3 s
(the latter two close to the 0.25 s batches of the batch-means estimator in
``integrals.fit_baseline``, where the AR(1) estimate carries the uncertainty; for them the ±2σ
coverage must also stay ≤ 98 %). Each seed is a full dynamic simulation and a full
identification (window search included).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_site, vehicle

from pipeline.core.errors import IdentifiabilityError
from pipeline.identification.integrals import fit_baseline
from pipeline.identification.record import identify_passage
from pipeline.sim.scenario import SensorErrors, SimulationOptions, simulate_site

EI_TRUE = 5.0e8
N_SEEDS = 100
N_COLOURED = 200  # seeds per correlation time: a ±2σ coverage from 100 has a spread of ±2.5 %


def _site(spans, xs):
    return make_site(spans, [{"id": f"s{i}", "x": x} for i, x in enumerate(xs)],
                     [vehicle("T", 10.0, 0.5, [(1.0e5, 0.0), (1.5e5, 3.0)])],
                     EI=EI_TRUE, mass=3.0e4, damping=0.03, elements_per_span=10)


def _ensemble(site, noise: SensorErrors, seeds, refused: list | None = None):
    """EI, σ, coloured flag and S/S_true per seed. A seed whose identification is refused (its
    σ_W₀ estimated so large that the load is not distinguishable from the noise) goes to
    ``refused`` when a list is given, else the error propagates."""
    EI, sd, coloured, S_ratio = [], [], [], []
    for seed in seeds:
        opts = SimulationOptions(rate_hz=100.0, pre=5.0, seed=seed,
                                 sensor_errors={s.id: noise for s in site.sensors})
        rec = simulate_site(site, opts)
        try:
            res = identify_passage(site, rec.t, rec.channels)
        except IdentifiabilityError:
            if refused is None:
                raise
            refused.append(seed)
            continue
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


@pytest.mark.parametrize("corr_time", [0.05, 0.2, 0.3])
def test_coloured_noise_coverage(corr_time):
    """AR(1) noise: ±2σ coverage within 90–98 % with the window find_window detects. The
    window's end used to depend on the very noise W₀ integrates (a long window was one holding
    a large noise excursion): σ/spread 0.93 (τ = 0.2 s) and 0.90 (0.3 s) over 400 seeds, ±2σ
    coverage 91 % at 0.3 s; over these 200 seeds now 93 % and 94 %; the decay test now looks at the oscillation about a one-period
    moving mean, which is (nearly) independent of W₀'s noise (docs/method.md §6.1). At
    τ = 0.3 s the 4 s of quiet data hold about 7 correlation-free stretches, and the rate S
    estimated from them is sometimes 10× too large: the load is then not distinguishable from
    the noise, and the identification is refused (≈ 1 % of seeds) rather than reported."""
    site = _site([10.0], [5.0])
    noise = SensorErrors(noise_std=2.0e-4, noise_corr_time=corr_time)
    refused: list[int] = []
    EI, sd, coloured, S_ratio = _ensemble(site, noise, range(2000, 2000 + N_COLOURED), refused)
    coverage, _ = _check_honest(EI, sd)
    assert coverage <= 0.98, coverage
    assert len(refused) <= 0.03 * N_COLOURED, refused
    # The colour is detected and the long-run rate recovered (AR(1) estimate from the lag-1
    # autocorrelation; batch means alone underestimate it by ≈ τ/b once τ nears the batch).
    assert np.mean(coloured) > 0.9
    assert 0.8 < np.mean(S_ratio) < 1.25, np.mean(S_ratio)


@pytest.mark.parametrize("corr_time", [0.05, 0.2, 0.3])
def test_noise_model_alone_on_ar1_noise(corr_time):
    """The baseline and integral of pure AR(1) noise, 4 s quiet + 15 s window at 100 Hz, 2000
    seeds: the reported σ of W matches the observed spread. Without the Marriott–Pope
    correction of the lag-1 estimate the σ was 9 % (τ = 0.2 s) and 13 % (0.3 s) low. With
    τ = 0.3 s there are only about 7 independent stretches in the quiet window, so the ±2σ
    coverage of an estimated σ falls below 95 % (as with Student's t at few degrees of freedom)."""
    from scipy.signal import lfilter

    from pipeline.identification.integrals import Window, integrate_channel, window_weights

    rate = 100.0
    dt = 1.0 / rate
    t = np.arange(int(19.0 * rate) + 1) * dt
    window = Window(4.0, 19.0, 1.0)
    c = window_weights(t, window)
    quiet = t < 4.0
    rho = np.exp(-dt / corr_time)
    rng = np.random.default_rng(11)
    W, sd = [], []
    for _ in range(2000):
        e = rng.standard_normal(t.size) * np.sqrt(1 - rho**2)
        e[0] = rng.standard_normal()  # stationary start
        y = lfilter([1.0], [1.0, -rho], e)
        ci = integrate_channel(t, y, c, window, quiet)
        W.append(ci.W)
        sd.append(ci.W_std)
    W, sd = np.array(W), np.array(sd)
    ratio = float(np.mean(sd) / np.std(W))
    coverage = float(np.mean(np.abs(W / sd) <= 2.0))
    assert 0.95 <= ratio <= 1.1, (ratio, coverage)
    assert coverage >= (0.93 if corr_time < 0.1 else 0.88), (ratio, coverage)
