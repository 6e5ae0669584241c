"""Running integrator and baseline/noise model: chunk invariance, numpy/scipy oracles, honesty."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.signal

from pipeline.core.block import SampleBlock
from pipeline.core.errors import DataError
from pipeline.stream.baseline import fit_baseline, integral_std
from pipeline.stream.integrator import TILE, RunningIntegrator, integrate

RATE = 1000.0
T0 = 1_700_000_000_000_000_000


def random_sizes(rng: np.random.Generator, total: int) -> list[int]:
    """Seeded random block sizes covering ``total``, with empty, size-1 and >TILE blocks."""
    sizes = [0, 1, 0, 1]
    left = total - 2
    while left > 0:
        kind = rng.integers(5)
        k = (0, 1, int(rng.integers(2, 50)), int(rng.integers(50, 600)),
             int(rng.integers(TILE, 3 * TILE)))[kind]
        k = min(k, left)
        sizes.append(k)
        left -= k
    return sizes


def feed(integ: RunningIntegrator, y: np.ndarray, sizes: list[int]) -> RunningIntegrator:
    pos = 0
    for k in sizes:
        integ.update(y[..., pos:pos + k])
        pos += k
    assert pos == y.shape[-1]
    return integ


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_chunking_is_bit_exact_multichannel(seed):
    rng = np.random.default_rng(seed)
    n = 7 * TILE + 333
    y = rng.standard_normal((3, n)) * np.array([[1e-3], [5.0], [1e4]]) + np.array([[2e-2], [0], [7]])
    batch = RunningIntegrator(RATE, T0, 3).update(y)
    for _ in range(3):
        streamed = feed(RunningIntegrator(RATE, T0, 3), y, random_sizes(rng, n))
        assert np.array_equal(streamed.value, batch.value)  # to the last bit
        assert streamed.results() == batch.results()
    for c in range(3):
        assert integrate(T0, RATE, y[c]) == batch.result(c)


def test_random_chunking_with_window_and_blocks():
    rng = np.random.default_rng(7)
    n = 5 * TILE + 17
    y = rng.standard_normal(n).cumsum()
    window = (T0 + 1_234_000_000, T0 + 4_321_500_000)  # end falls between samples
    want = integrate(T0, RATE, y, window)
    assert want.start_ns == T0 + 1_234_000_000 and want.end_ns == T0 + 4_321_000_000
    assert want.n == 4321 - 1234 + 1
    for _ in range(3):
        integ = RunningIntegrator(RATE, T0, 1, window)
        pos = 0
        for seq, k in enumerate(random_sizes(rng, n)):
            integ.update(SampleBlock("w:s1", T0 + pos * 1_000_000, RATE, y[pos:pos + k], seq))
            pos += k
        assert integ.result() == want
        assert integ.done and integ.skipped == n - want.n


def test_oracle_numpy_and_scipy_trapezoid():
    rng = np.random.default_rng(3)
    y = 1e-3 * np.sin(np.linspace(0, 40, 123_457)) + 1e-5 * rng.standard_normal(123_457)
    got = integrate(T0, RATE, y).integral
    scale = np.sum(np.abs(y)) / RATE
    assert abs(got - np.trapezoid(y, dx=1 / RATE)) <= 1e-12 * scale
    assert abs(got - scipy.integrate.trapezoid(y, dx=1 / RATE)) <= 1e-12 * scale
    # window: the same samples as a numpy slice
    w = integrate(T0, RATE, y, (T0 + 10_000_000_000, T0 + 20_000_000_000))
    assert abs(w.integral - np.trapezoid(y[10_000:20_001], dx=1 / RATE)) <= 1e-12 * scale


def test_live_value_matches_trapezoid_prefix():
    rng = np.random.default_rng(4)
    y = rng.standard_normal(5000)
    integ = RunningIntegrator(RATE, T0)
    pos = 0
    for k in random_sizes(rng, 5000)[:40]:
        integ.update(y[pos:pos + k])
        pos += k
        want = np.trapezoid(y[:pos], dx=1 / RATE) if pos > 1 else 0.0
        assert abs(integ.value[0] - want) <= 1e-12 * max(1.0, np.abs(y[:pos]).sum() / RATE)


def test_small_and_integer_inputs():
    assert integrate(T0, RATE, np.array([])).n == 0
    one = integrate(T0, RATE, np.array([3.0]))
    assert one.integral == 0.0 and one.duration == 0.0 and one.start_ns == one.end_ns == T0
    counts = np.array([2**53, 2**53 + 2, 7], dtype=np.int64)  # int64 must not be truncated
    assert integrate(T0, 1.0, counts).integral == pytest.approx(
        np.trapezoid(counts.astype(np.float64)), rel=1e-15)


def test_block_gap_is_an_error_naming_the_channel():
    integ = RunningIntegrator(RATE).update(SampleBlock("w:s2", T0, RATE, np.ones(10), 0))
    with pytest.raises(DataError, match="w:s2"):
        integ.update(SampleBlock("w:s2", T0 + 11_000_000, RATE, np.ones(10), 1))


def test_linear_baseline_subtracts_analytically():
    a, b = 3e-3, 2e-5  # offset (m) and drift (m/s) about t_ref = window start
    n = 40_001
    t = np.arange(n) / RATE
    y = a + b * t
    r = integrate(T0, RATE, y)
    assert r.duration == pytest.approx(40.0)
    assert r.moment(T0) == pytest.approx(40.0**2 / 2, rel=1e-15)
    assert abs(r.corrected(a, b)) < 1e-15 * (a * 40 + b * 800)
    # other t_ref: a + b (t − t_ref) with t_ref 10 s before the window
    t_ref = T0 - 10_000_000_000
    y2 = a + b * (t + 10.0)
    assert abs(integrate(T0, RATE, y2).corrected(a, b, t_ref)) < 1e-14


# -- baseline and noise -----------------------------------------------------------------------

def test_baseline_fit_matches_polyfit_oracle():
    rng = np.random.default_rng(11)
    pre = 2e-3 + 1e-6 * np.arange(5000) / RATE + 1e-5 * rng.standard_normal(5000)
    post_t0 = T0 + 15_000_000_000
    t_post = 15.0 + np.arange(4000) / RATE
    post = 2e-3 + 1e-6 * t_post + 1e-5 * rng.standard_normal(4000)
    t_ref = T0 + 5_000_000_000
    bl = fit_baseline(T0, RATE, pre, post=post, post_t0_ns=post_t0, t_ref_ns=t_ref)
    t = np.concatenate([np.arange(5000) / RATE, t_post]) - 5.0
    slope, icpt = np.polyfit(t, np.concatenate([pre, post]), 1)
    assert bl.offset == pytest.approx(icpt, rel=1e-10, abs=1e-15)
    assert bl.drift == pytest.approx(slope, rel=1e-8)
    assert bl.cov.shape == (2, 2) and bl.cov[1, 1] > 0
    assert fit_baseline(T0, RATE, pre).drift == 0.0  # no post window: drift not fitted


def test_white_noise_rate_var_reduces_to_sigma_sqrt_T_dt():
    rng = np.random.default_rng(12)
    sigma = 2e-5
    pre = sigma * rng.standard_normal(200_000)
    bl = fit_baseline(T0, RATE, pre, tau_s=0.5)  # 400 sub-windows
    assert bl.n_batches == 400
    assert bl.sigma == pytest.approx(sigma, rel=0.01)
    assert bl.rate_var == pytest.approx(sigma**2 / RATE, rel=0.2)
    T = 12.0
    white = sigma * math.sqrt(T / RATE)
    # baseline term of a 200 s pre window is small next to the noise term here
    assert integral_std(bl, T) == pytest.approx(white, rel=0.15)
    assert integral_std(bl, T) > math.sqrt(bl.rate_var * T)


def test_coloured_noise_integral_std_is_honest_over_seeds():
    """AR(1) noise (correlation time 0.1 s): std(W) from the model matches the spread over 300
    seeds, while the white-noise formula σ·sqrt(TΔt) is far too small."""
    rng = np.random.default_rng(13)
    n_seed, n_pre, n_win = 300, 40_000, 5_001
    phi = 0.99
    e = rng.standard_normal((n_seed, n_pre + n_win)) * 1e-5
    noise = scipy.signal.lfilter([1.0], [1.0, -phi], e, axis=1)
    w_est, model, white = [], [], []
    for k in range(n_seed):
        bl = fit_baseline(T0, RATE, noise[k, :n_pre], tau_s=2.0)
        r = integrate(T0 + 40_000_000_000, RATE, noise[k, n_pre:])
        w_est.append(r.corrected(bl.offset, 0.0))
        model.append(integral_std(bl, r.duration))
        white.append(bl.sigma * math.sqrt(r.duration / RATE))
    emp = float(np.std(w_est))  # true W = 0
    rms_model = float(np.sqrt(np.mean(np.square(model))))
    assert 0.8 < rms_model / emp < 1.25
    assert np.mean(white) < 0.3 * emp
    coverage = np.mean(np.abs(w_est) <= 2 * np.asarray(model))
    assert 0.9 < coverage <= 1.0


def test_baseline_too_short_is_a_data_error():
    with pytest.raises(DataError, match="w:s3"):
        fit_baseline(T0, RATE, np.zeros(20), tau_s=0.01, channel="w:s3")
    with pytest.raises(DataError, match="non-finite"):
        fit_baseline(T0, RATE, np.array([0.0, np.nan] * 50))
