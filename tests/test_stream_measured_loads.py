"""Measured axle loads and positions in the stream: a site whose devices stream ``F:<axle>``
and ``x:<vehicle>`` channels has them aligned with the responses and used by the streaming
identification as by ``bridgeid identify`` on a record (pipeline/identification/loads.py), while the
detector watches the responses only (a position channel never decays)."""

from __future__ import annotations

import numpy as np
from conftest import site_text, vehicle

from pipeline.core.block import SampleBlock
from pipeline.core.site.config import parse_site
from pipeline.sim.scenario import SimulationOptions, simulate_site
from pipeline.stream.identifier import PassagePipeline, measured_load_channels

EI_TRUE, RATE, BLOCK, T0 = 5.0e8, 100.0, 50, 1_800_000_000_000_000_000
AXLES = ("Ta1", "Ta2", "Ta3")


def _site(streamed: list[str]):
    text = site_text([8.0, 10.0], [{"id": "a", "x": 4.0}, {"id": "b", "x": 13.0}],
                     [vehicle("T", 15.0, 0.5, [(1.0e5, 0.0), (1.5e5, 3.0), (1.5e5, 4.3)])],
                     EI=EI_TRUE, mass=3.0e4, damping=0.03, elements_per_span=10)
    text += ('[[devices]]\nid = "daq"\nkind = "serial"\nport = "/dev/ttyUSB0"\n'
             'protocol = "keyence"\nrate_hz = 100.0\n')
    for head, name in enumerate(streamed, start=1):
        text += f'[[devices.channels]]\nname = "{name}"\nhead = {head}\n'
    return parse_site(text, "<site>")


def _stream(site, channels: dict[str, np.ndarray]) -> PassagePipeline:
    pipe = PassagePipeline(site, diagnose=False)
    n = len(next(iter(channels.values())))
    for k, a in enumerate(range(0, n - BLOCK + 1, BLOCK)):
        for ch, v in channels.items():
            pipe.feed_block(SampleBlock(ch, T0 + round(a * 1e9 / RATE), RATE,
                                        v[a:a + BLOCK].copy(), k))
    return pipe


def test_measured_axle_loads_and_position_stream_into_the_identification():
    streamed = ["w:a", "w:b", *(f"F:{a}" for a in AXLES), "x:T"]
    site = _site(streamed)
    assert measured_load_channels(site) == [*(f"F:{a}" for a in AXLES), "x:T"]
    opts = SimulationOptions(rate_hz=RATE, pre=3.0, tail=8.0, load_rel_std=0.1,
                             measure_axle_loads=True, measure_positions=True, seed=2)
    rec = simulate_site(site, opts)
    pipe = _stream(site, {ch: rec.channels[ch] for ch in streamed})
    (r,) = [r for r in pipe.results if r["stage"] == "identify"]
    assert r["status"] == "ok", r
    assert r["load_sources"] == {a: f"channel F:{a}, channel x:T" for a in AXLES}
    # Noise-free and measured: the dynamic load is in the integral, EI is right.
    assert abs(r["EI"] / EI_TRUE - 1) < 1e-3, r["EI"]
    assert pipe.counters.ignored_blocks == 0


def test_a_channel_no_device_streams_is_not_waited_for():
    """The devices stream the position but no axle load: the loads are the declared ones, and
    the pipeline does not wait for F: channels that never come."""
    site = _site(["w:a", "w:b", "x:T"])
    assert measured_load_channels(site) == ["x:T"]
    rec = simulate_site(site, SimulationOptions(rate_hz=RATE, pre=3.0, tail=8.0,
                                                measure_positions=True, seed=2))
    pipe = _stream(site, {ch: rec.channels[ch] for ch in ("w:a", "w:b", "x:T")})
    (r,) = [r for r in pipe.results if r["stage"] == "identify"]
    assert r["status"] == "ok", r
    assert r["load_sources"] == {a: "declared load, channel x:T" for a in AXLES}
    assert abs(r["EI"] / EI_TRUE - 1) < 1e-3, r["EI"]
