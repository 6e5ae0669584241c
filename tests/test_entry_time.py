"""Vehicles placed from the response when no axle detector times them
(pipeline/identify/entry_time.py): a stream of three lorry passages over a span without axle
detectors, and the entry time each identification placed its vehicle at, against the simulated
one. Placed at the detected onset instead, the lorry was 80–90 ms late here (the closed loop then
reported a time_lag of 80 ms on every sensor)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.block import SampleBlock
from pipeline.core.config import parse_site
from pipeline.identify.entry_time import entry_from_response
from pipeline.sim.streams import passage_series
from pipeline.stream.identifier import PassagePipeline
from tests.support.scenarios import site_toml

T0, RATE, BLOCK = 1_800_000_000_000_000_000, 100.0, 50


def _site(seed: int, noise: float = 5e-5):
    sim = (f"\n[simulation]\nrate_hz = {RATE}\npre = 5.0\nnoise_std = {noise}\npassages = 3\n"
           f"interval = 25.0\nseed = {seed}\n")
    return parse_site(site_toml() + sim, "<site>")


@pytest.mark.parametrize("seed", [1, 2])
def test_streamed_vehicles_are_placed_where_they_entered(seed):
    site = _site(seed)
    series = passage_series(site)
    pipe = PassagePipeline(site, diagnose=False)
    n = len(series.signals["w:s1"])
    for k, a in enumerate(range(0, n - BLOCK + 1, BLOCK)):
        for ch in ("w:s1", "w:s2", "w:s3"):
            pipe.feed_block(SampleBlock(ch, T0 + round(a * 1e9 / RATE), RATE,
                                        series.signals[ch][a:a + BLOCK].copy(), k))
    results = [r for r in pipe.results if r["stage"] == "identify"]
    assert [r["status"] for r in results] == ["ok"] * 3, results
    placed = [(r["t0_ns"] - T0) / 1e9 + r["vehicles"][0]["entry_time"] for r in results]
    truth = [site.simulation.pre + v.entry_time for v in series.vehicles]
    onsets = [(r["window_ns"]["onset"] - T0) / 1e9 for r in results]
    # Within one sample of the truth (the quasi-static template leaves a few ms: the loop's
    # dynamic model puts the residual lag at 3–5 ms); the onset is 80–90 ms late.
    assert np.max(np.abs(np.subtract(placed, truth))) < 1.0 / RATE, (placed, truth)
    assert np.min(np.subtract(onsets, truth)) > 0.05, (onsets, truth)


def test_nothing_to_match_gives_no_entry():
    site = _site(0)
    quiet = {"w:s1": np.zeros(100)}
    # The template (the lorry's whole crossing) cannot be on the structure at sample 0 of a
    # record that has no response channel of the site: nothing to match.
    assert entry_from_response(site, RATE, {"w:other": np.zeros(100)}, 50, 60) is None
    assert entry_from_response(site, RATE, quiet, 50, 60) is not None
