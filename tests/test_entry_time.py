"""Vehicles placed from the response when no axle detector times them
(pipeline/identification/entry_time.py): a stream of three lorry passages over a span without axle
detectors, and the entry time each identification placed its vehicle at, against the simulated
one. Placed at the detected onset instead, the lorry was 80–90 ms late here (the closed loop then
reported a time_lag of 80 ms on every sensor). The closed loop then fits the entry time in its
base model: the clean stream shows no effect, and the entry the loop gives is on the truth."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.block import SampleBlock
from pipeline.core.site.config import parse_site
from pipeline.identification.entry_time import entry_from_response
from pipeline.sim.streams import passage_series
from pipeline.stream.identifier import PassagePipeline
from tests.support.scenarios import site_toml

T0, RATE, BLOCK = 1_800_000_000_000_000_000, 100.0, 50


def _site(seed: int, noise: float = 5e-5):
    sim = (f"\n[simulation]\nrate_hz = {RATE}\npre = 5.0\nnoise_std = {noise}\npassages = 3\n"
           f"interval = 25.0\nseed = {seed}\n")
    return parse_site(site_toml() + sim, "<site>")


def _stream(site, diagnose):
    """The site's simulated passages streamed in BLOCK-sample blocks through a pipeline."""
    series = passage_series(site)
    pipe = PassagePipeline(site, diagnose=diagnose)
    n = len(series.signals["w:s1"])
    for k, a in enumerate(range(0, n - BLOCK + 1, BLOCK)):
        for ch in ("w:s1", "w:s2", "w:s3"):
            pipe.feed_block(SampleBlock(ch, T0 + round(a * 1e9 / RATE), RATE,
                                        series.signals[ch][a:a + BLOCK].copy(), k))
    pipe.close()
    return series, pipe


@pytest.mark.parametrize("seed", [1, 2])
def test_streamed_vehicles_are_placed_where_they_entered(seed):
    site = _site(seed)
    series, pipe = _stream(site, diagnose=False)
    results = [r for r in pipe.results if r["stage"] == "identify"]
    assert [r["status"] for r in results] == ["ok"] * 3, results
    placed = [(r["t0_ns"] - T0) / 1e9 + r["vehicles"][0]["entry_time"] for r in results]
    truth = [site.simulation.pre + v.entry_time for v in series.vehicles]
    onsets = [(r["window_ns"]["onset"] - T0) / 1e9 for r in results]
    # Within a tenth of a sample of the truth (the plain quasi-static template was 4.3 ms
    # late here: see the next test); the onset is 80–90 ms late.
    assert np.max(np.abs(np.subtract(placed, truth))) < 0.1 / RATE, (placed, truth)
    assert np.min(np.subtract(onsets, truth)) > 0.05, (onsets, truth)


@pytest.mark.parametrize("seed", [3, 4])
def test_the_loop_fits_the_entry_placed_from_the_response(seed):
    """Without axle detectors the loop's base model has the entry time as a parameter: on a
    clean simulation no effect is added (a common time_lag of 3–5 ms was, on every passage,
    before), and the entry it gives is within 3σ and 1 ms of the simulated one."""
    site = _site(seed)
    series, pipe = _stream(site, diagnose=True)
    ids = [r for r in pipe.results if r["stage"] == "identify"]
    loop = [r for r in pipe.results if r["stage"] == "diagnosis"]
    assert [r["status"] for r in loop] == ["ok"] * 3, loop
    truth = [site.simulation.pre + v.entry_time for v in series.vehicles]
    for r, d, t_true in zip(ids, loop, truth):
        assert d["effects"] == [] and not d["unexplained"], d["effects"]
        assert d["EI_after"] == r["EI"]  # no effect: EI stays the W₀ result
        fitted = d["base_params"]["entry_time"]
        shift, sd = fitted["params"]["entry_shift"], fitted["params_std"]["entry_shift"]
        err = (r["t0_ns"] - T0) / 1e9 + r["vehicles"][0]["entry_time"] + shift - t_true
        assert abs(err) < min(3 * sd, 1e-3), (err, sd)


@pytest.mark.parametrize(("spans", "sensors", "speed", "rate", "plain_ms"), [
    ((24.0,), (6.0, 12.0, 18.0), 15.0, 100.0, 4.23),
    ((24.0,), (6.0, 12.0, 18.0), 25.0, 1000.0, 3.24),
    ((12.0,), (3.0, 6.0, 9.0), 20.0, 500.0, 0.57),
    ((20.0, 20.0), (10.0, 30.0), 15.0, 200.0, 1.29),
    ((40.0,), (10.0, 20.0), 10.0, 100.0, 6.33),
])
def test_the_dynamic_response_places_the_vehicle_where_it_entered(spans, sensors, speed, rate,
                                                                  plain_ms):
    """Noise-free dynamic response (modal simulation, ζ = 2 %): matched against the plain
    quasi-static template, the vehicle was placed ``plain_ms`` late (the free vibration and the
    damping's lag); with the low-passed record and the damping correction, within 1 ms (under
    0.1 ms on all but the 40 m span at f₁ = 1.4 Hz: 0.85 ms)."""
    vehicles = [("T", speed, 1.0, 1.0, [(1.5e5, 0.0), (2.5e5, 4.5)])]
    sim = (f"\n[simulation]\nrate_hz = {rate}\npre = 5.0\nnoise_std = 1e-12\npassages = 1\n"
           "interval = 25.0\nseed = 1\n")
    site = parse_site(site_toml(spans=spans, sensors=sensors, vehicles=vehicles) + sim, "<s>")
    series = passage_series(site)
    truth = site.simulation.pre + series.vehicles[0].entry_time
    a = int((truth - 3.0) * rate)
    record = {s.channel: series.signals[s.channel][a:int((truth + 10.0) * rate)]
              for s in site.sensors}
    entry = entry_from_response(site, rate, record, int(1.5 * rate), int(3.3 * rate))
    assert abs(entry + a / rate - truth) < 1e-3, (entry + a / rate - truth, plain_ms)


def test_nothing_to_match_gives_no_entry():
    site = _site(0)
    quiet = {"w:s1": np.zeros(100)}
    # The template (the lorry's whole crossing) cannot be on the structure at sample 0 of a
    # record that has no response channel of the site: nothing to match.
    assert entry_from_response(site, RATE, {"w:other": np.zeros(100)}, 50, 60) is None
    assert entry_from_response(site, RATE, quiet, 50, 60) is not None
