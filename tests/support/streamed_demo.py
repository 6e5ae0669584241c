"""The demo's passages streamed in-process through the pipeline's identifier, the way the
acquisition delivers them: blocks of ``BLOCK`` samples in data order, each axle hit and the
tracker's vehicle events once the data have reached it (no Zenoh, no processes; cheap enough to
run over many seeds)."""

from __future__ import annotations

from dataclasses import replace
from importlib import resources

import numpy as np

from acquire.axle_detector import site_tracker
from pipeline.core.block import Event, FrameBlock, SampleBlock
from pipeline.core.site.config import SiteConfig, parse_site
from pipeline.sim.streams import PassageSeries
from pipeline.stream.identifier import PassagePipeline

BLOCK = 50
T0_NS = 1_800_000_000_000_000_000


def demo_site(**simulation) -> SiteConfig:
    """The embedded demo site, its ``[simulation]`` settings updated by ``simulation``."""
    text = resources.files("pipeline.sites").joinpath("demo.toml").read_text("utf-8")
    site = parse_site(text, "demo.toml")
    return replace(site, simulation=replace(site.simulation, **simulation))


def stream(site: SiteConfig, series: PassageSeries, *, frames: bool = False) -> PassagePipeline:
    """Feed ``series`` (simulated for the demo's laser s3, LVDT s4 and axle detectors) to a
    PassagePipeline on ``site``, without the loop; returns the pipeline (its results).
    frames: the two channels as one device's FrameBlock per block time (with a ``T:`` row the
    pipeline does not align) instead of two SampleBlocks."""
    rate, sig = series.rate_hz, series.signals
    step = round(1e9 / rate)
    tracker = site_tracker(site)
    hits = sig["axle:detectors"]
    pending = list(np.flatnonzero(hits >= 0))
    pipe = PassagePipeline(site, diagnose=False)
    for k, a in enumerate(range(0, len(sig["w:s3"]) - BLOCK + 1, BLOCK)):
        blocks = [SampleBlock(ch, T0_NS + a * step, rate, sig[ch][a:a + BLOCK].copy(), k)
                  for ch in ("w:s3", "w:s4")]
        if frames:
            temp = SampleBlock("T:air", T0_NS + a * step, rate, np.full(BLOCK, 12.5), k, "K")
            pipe.feed_frame(FrameBlock.of_blocks("dev", [blocks[0], temp, blocks[1]]))
        else:
            for b in blocks:
                pipe.feed_block(b)
        while pending and pending[0] < a + BLOCK:
            i = int(pending.pop(0))
            hit = Event("axle", T0_NS + i * step, "can-node",
                        data={"detector": str(int(hits[i]))})
            for ev in [*tracker.update(hit), hit]:
                pipe.feed_event(ev)
        for ev in tracker.tick(T0_NS + (a + BLOCK) * step):
            pipe.feed_event(ev)
    return pipe
