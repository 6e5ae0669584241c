"""EI = 1/c is a convex function of the measured integrals: at σ_W/W ≈ 20 % it is biased by
(σ_c/c)² ≈ +4 %. ``single_ei`` removes that bias to second order and reports it as
``bias_correction`` (docs/method.md §5.4); over seeds the mean error then lies within its
standard error, where the uncorrected estimate is many standard errors high."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_site, vehicle

from pipeline.identification.estimate import BIAS_CORRECTION_MIN_REL, single_ei
from pipeline.identification.record import identify_passage
from pipeline.sim.scenario import SensorErrors, SimulationOptions, simulate_site

EI_TRUE = 5.0e8


def test_single_ei_bias_corrected_at_20_percent_noise():
    """Two sensors, W = A/EI + noise with σ_W/W = 28 % each (20 % combined), 20 000 seeds."""
    rng = np.random.default_rng(3)
    A = np.array([2.0, 3.0])
    W_std = 0.28 * A / EI_TRUE
    raw, corrected, rel = [], [], []
    for _ in range(20_000):
        W = A / EI_TRUE + W_std * rng.standard_normal(2)
        est = single_ei(A, W, W_std)
        corrected.append(est.EI)
        raw.append(est.EI - est.bias_correction)
        rel.append(est.EI_std / raw[-1])
    raw, corrected = np.array(raw) / EI_TRUE - 1, np.array(corrected) / EI_TRUE - 1
    se = np.std(corrected, ddof=1) / np.sqrt(len(corrected))
    assert 0.18 < np.median(rel) < 0.22
    assert np.mean(raw) > 0.03  # the convexity bias, ≈ r² = 4 %
    assert abs(np.mean(corrected)) < 2 * se, (np.mean(corrected), se)


def test_no_correction_where_the_noise_is_small():
    """Below σ_c/c = 1 % the estimate is exactly 1/c (bit-identical to the results before)."""
    A = np.array([2.0, 3.0])
    W = A / EI_TRUE * (1 + np.array([1e-3, -2e-3]))
    W_std = 0.5 * BIAS_CORRECTION_MIN_REL * A / EI_TRUE
    est = single_ei(A, W, W_std)
    c = np.sum(A * W / W_std**2) / np.sum(A * A / W_std**2)
    assert est.bias_correction == 0.0
    assert est.EI == pytest.approx(1.0 / c, rel=1e-15)


def test_simulated_passages_at_20_percent_noise_unbiased():
    """Full dynamic simulations and identifications (window search included), 100 seeds at
    σ_EI/EI ≈ 17 % (at 20 % the check that the load is seen, ĉ > 3σ_c, refuses the seeds with
    the largest EI, a selection that biases the ensemble): the mean error lies within two
    standard errors (here ±1 %: the synthetic test above resolves the 4 % bias itself)."""
    site = make_site([10.0], [{"id": "s0", "x": 5.0}],
                     [vehicle("T", 10.0, 0.5, [(1.0e5, 0.0), (1.5e5, 3.0)])],
                     EI=EI_TRUE, mass=3.0e4, damping=0.03, elements_per_span=10)
    err, raw, rel = [], [], []
    for seed in range(7000, 7100):
        opts = SimulationOptions(rate_hz=100.0, pre=5.0, seed=seed,
                                 sensor_errors={"s0": SensorErrors(noise_std=5.0e-3)})
        rec = simulate_site(site, opts)
        res = identify_passage(site, rec.t, rec.channels)
        assert res.to_json()["bias_correction"] == res.bias_correction < 0
        err.append(res.EI / EI_TRUE - 1)
        raw.append((res.EI - res.bias_correction) / EI_TRUE - 1)
        rel.append(res.EI_std / (res.EI - res.bias_correction))
    err, raw = np.array(err), np.array(raw)
    se = np.std(err, ddof=1) / np.sqrt(len(err))
    assert 0.14 < np.median(rel) < 0.22, np.median(rel)
    assert abs(np.mean(err)) < 2 * se, (np.mean(err), se)
    # The correction applied is the convexity bias of each seed's own σ: −r̂² + 3r̂⁴ of EI.
    r = np.array(rel)
    assert np.allclose(err - raw, (-r**2 + 3 * r**4) * (1 + raw))
