"""A simulated measurement campaign: passages over one day, written as CSV files with axle-hit
columns, and the manifest that lists them (the input of ``bridgeid series``).

The site is the loop tests' 24 m span (tests/support/scenarios.py) with two axle detectors
before it. Each passage has its own speed and entry time (the site file declares neither
correctly: only the hits can tell them), and EI follows a daily temperature cycle:

    T(h) = 15 + 8 sin(2π (h − 9)/24) + 0.3 ε °C,      EI = EI₀ (1 + α (T − T_ref))

Each file holds ``w:s1..s3`` (m), ``h:1``, ``h:2`` (the detectors' flags from the simulated
axle positions) and ``T:air`` (°C).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, replace
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np

from pipeline.core.csvdata import write_csv
from pipeline.core.site.config import parse_site
from pipeline.sim.scenario import SimulationOptions, simulate_site
from pipeline.sim.streams import axle_hit_flags
from tests.support.scenarios import EI_TRUE, NOISE, RATE, site_toml

DETECTORS = (("1", -30.0), ("2", -5.0))  # (id, x m): 25 m apart, before the bridge
DAY = datetime(2026, 6, 1, tzinfo=UTC)


def campaign_site_toml(detectors=DETECTORS) -> str:
    """The declared site: speed 15 m/s and entry 1 s declared, axle detectors added."""
    text = site_toml()
    for det_id, x in detectors:
        text += f'[[axle_detectors]]\nid = "{det_id}"\nx = {x!r}\n'
    return text


@dataclass(frozen=True)
class CampaignPassage:
    """The truth of one passage: file, hour of day (UTC), T (°C), EI (N m²), speed (m/s),
    entry time (s)."""

    file: str
    hour: float
    T: float
    EI: float
    speed: float
    entry_time: float


def write_campaign(directory: str | Path, n: int, *, seed: int = 0, alpha: float = -0.004,
                   T_ref: float = 20.0, rate_hz: float = RATE, t_in_manifest: str = "alternate"
                   ) -> tuple[Path, Path, list[CampaignPassage]]:
    """Write site.toml, n CSV records and passages.csv into directory; returns (site path,
    manifest path, truth). t_in_manifest: "alternate" (T given on even rows, from the T:
    channel on odd ones), "all" or "none"."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    site_path = out / "site.toml"
    site_path.write_text(campaign_site_toml(), encoding="utf-8")
    site = parse_site(site_path.read_text(), str(site_path))
    rng = np.random.default_rng(40_000 + seed)
    hours = np.sort(rng.uniform(0.0, 24.0, n))
    truth, rows = [], []
    for j, h in enumerate(hours):
        T = float(15.0 + 8.0 * np.sin(2 * np.pi * (h - 9.0) / 24.0) + 0.3 * rng.standard_normal())
        EI = EI_TRUE * (1.0 + alpha * (T - T_ref))
        v = replace(site.vehicles[0], speed=float(rng.uniform(10.0, 18.0)),
                    entry_time=float(rng.uniform(0.8, 1.5)))
        opts = SimulationOptions(EI=EI, rate_hz=rate_hz, pre=5.0, seed=1000 * seed + j,
                                 noise_std=NOISE)
        rec = simulate_site(site, opts, vehicles=[v])
        channels = dict(rec.channels)
        for det_id, x in DETECTORS:
            channels[f"h:{det_id}"] = axle_hit_flags(rec.t, rec.tracks, x)
        channels["T:air"] = T + 0.05 * rng.standard_normal(len(rec.t))
        name = f"p{j:03d}.csv"
        write_csv(out / name, rec.t, channels)
        start = DAY + timedelta(hours=float(h)) - timedelta(seconds=v.entry_time)
        given = t_in_manifest == "all" or (t_in_manifest == "alternate" and j % 2 == 0)
        rows.append([name, start.isoformat().replace("+00:00", "Z"), v.id,
                     f"{T:.3f}" if given else ""])
        truth.append(CampaignPassage(name, float(h), T, EI, v.speed, v.entry_time))
    manifest = out / "passages.csv"
    with manifest.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["file", "start", "vehicle", "T"])
        w.writerows(rows)
    return site_path, manifest, truth
