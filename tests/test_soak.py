"""Soak, short version: simulated passages at 10× real time through the whole
product (simulated devices → acquisition → Zenoh → pipeline process → MCAP): every passage
identified, every published block logged, the pipeline's memory bounded. The long version is
``bridgeid soak --minutes 30``."""

from __future__ import annotations

from pipeline.app.soak import soak


def test_soak_short():
    r = soak(4)
    assert r.identified == r.passages == 4, r.statuses
    assert r.seq_complete and r.blocks_logged == r.blocks_published > 0
    assert r.rss_mb and max(r.rss_mb) < 600.0, max(r.rss_mb)
