"""Soak: simulated passages at 10× real time through the whole product, memory watched.

The demo site's simulated serial and CAN devices stream a long series of passages (one simulated
cycle of ``interval`` s, tiled, each copy with fresh noise) through the acquisition, Zenoh on
loopback and the pipeline process into MCAP. The pipeline process's resident memory is sampled
from /proc every few seconds; at the end the log is read back to check that every published
block is in it (sequence numbers complete) and every passage was identified.

The loop (diagnosis) is off by default: at 10× real time a passage comes every 7 s of wall
time and a diagnosis of one takes about as long, so its queue would only grow (``--diagnose``
keeps it on).

    bridgeid soak --minutes 30      # the long version (README)
    bridgeid soak --passages 6      # what tests/test_soak.py runs
"""

from __future__ import annotations

import math
import tempfile
import threading
import time
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import numpy as np

from pipeline.app.supervise import run_with_child_pipeline
from pipeline.core.site.config import parse_site
from pipeline.sim.streams import passage_series
from replay.reader import open_log

PACE = 10.0


@dataclass(frozen=True)
class SoakReport:
    """What a soak run saw: passages offered and identified, blocks published and logged (and
    whether every channel's sequence numbers are complete), RSS samples of the pipeline (MB)."""

    passages: int
    identified: int
    blocks_published: int
    blocks_logged: int
    seq_complete: bool
    rss_mb: list[float]
    wall_s: float
    statuses: list[str]

    @property
    def rss_growth_mb(self) -> float:
        """Median RSS of the last quarter minus that of the second quarter (after warm-up)."""
        r = self.rss_mb
        if len(r) < 8:
            return float("nan")
        q = len(r) // 4
        return float(np.median(r[-q:]) - np.median(r[q:2 * q]))


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def soak(passages: int, *, pace: float = PACE, log_dir: str | None = None,
         seed: int = 11, diagnose: bool = False) -> SoakReport:
    """Run ``passages`` simulated passages at ``pace`` × real time; see the module docstring."""
    text = resources.files("pipeline.sites").joinpath("demo.toml").read_text("utf-8")
    text = text.replace("pace = 20.0", f"pace = {pace}")
    site = parse_site(text, "<soak: demo.toml>")
    opts = site.simulation
    # One clean cycle of `interval` s (quiet lead-in, the passage, its decay), tiled; each copy
    # gets fresh noise, the axle hits repeat.
    one = passage_series(site, replace(opts, passages=1, noise_std=0.0, tail=opts.interval))
    n_cycle = round(opts.interval * one.rate_hz)
    # The quiet lead-in of a cycle closes the series: the last passage's decay hold may end
    # just after its cycle does (as each passage's does, into the next cycle's lead-in).
    first_hit = int(np.argmax(one.signals[next(k for k in one.signals if k.startswith("axle:"))]
                              >= 0)) if any(k.startswith("axle:") for k in one.signals) else 0
    n_tail = max(first_hit - round(1.0 * one.rate_hz), 0)
    rng = np.random.default_rng(seed)
    signals = {}
    for name, y in one.signals.items():
        tiled = np.concatenate([np.tile(y[:n_cycle], passages), y[:n_tail]])
        if not name.startswith("axle:"):
            tiled = tiled + opts.noise_std * rng.standard_normal(len(tiled))
        signals[name] = tiled
    samples_rss: list[float] = []
    stop = threading.Event()
    tmp = None
    if log_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="bridgeid-soak-")
        log_dir = tmp.name
    t0 = time.monotonic()

    holder: dict = {}

    def sampler():
        while not stop.wait(2.0):
            child = holder.get("child")
            if child is not None:
                rss = _rss_mb(child.proc.pid)
                if rss is not None:
                    samples_rss.append(rss)

    th = threading.Thread(target=sampler, daemon=True)
    th.start()
    try:
        child, counters = run_with_child_pipeline(
            site, text, signals=signals, log_dir=log_dir, passages=passages,
            timeout=passages * opts.interval / pace * 3 + 120,
            on_child=lambda c: holder.__setitem__("child", c), diagnose=diagnose)
    finally:
        stop.set()
        th.join(5.0)
    wall = time.monotonic() - t0
    seqs: dict[str, list[int]] = {}
    for path in sorted(Path(log_dir).glob("*.mcap")):
        with open_log(path) as log:
            for msg in log.messages(kinds=("raw", "frame"), decode=True):
                d = msg.decoded
                for ch in (d.channels if msg.kind == "frame" else (d.channel,)):
                    seqs.setdefault(ch, []).append(d.seq)
    complete = all(sorted(seqs.get(ch, [])) == list(range(n)) for ch, n in counters.blocks.items())
    ok = [r for r in child.results if r.get("stage") == "identify" and r.get("status") == "ok"]
    statuses = [f"{r.get('status')}" + (f" ({r.get('reason')})" if r.get("reason") else "")
                for r in child.results if r.get("stage") == "identify"]
    report = SoakReport(passages, len(ok), sum(counters.blocks.values()),
                        sum(len(v) for v in seqs.values()), complete, samples_rss, wall, statuses)
    if tmp is not None:
        tmp.cleanup()
    return report


def run_soak(minutes: float | None, passages: int, pace: float | None, diagnose: bool) -> int:
    """``bridgeid soak``: run :func:`soak` and print its report. Exit 0 when every passage was
    identified and every published block was logged, else 1."""
    pace = PACE if pace is None else pace
    interval = 70.0
    if minutes is not None:
        passages = max(1, math.floor(minutes * 60 * pace / interval))
    r = soak(passages, pace=pace, diagnose=diagnose)
    print(f"soak: {r.passages} passages at {pace:g}× real time in {r.wall_s:.0f} s: "
          f"{r.identified} identified; blocks published {r.blocks_published}, logged "
          f"{r.blocks_logged}, sequence numbers complete: {r.seq_complete}")
    if r.identified != r.passages:
        print("results: " + "; ".join(r.statuses))
    if r.rss_mb:
        print(f"pipeline RSS: first {r.rss_mb[0]:.1f} MB, max {max(r.rss_mb):.1f} MB, last "
              f"{r.rss_mb[-1]:.1f} MB over {len(r.rss_mb)} samples; growth (last quarter − "
              f"second quarter, medians) {r.rss_growth_mb:+.1f} MB")
    return 0 if r.identified == r.passages and r.seq_complete else 1


def run(args) -> int:
    return run_soak(args.minutes, args.passages, args.pace, args.diagnose)
