"""A field-realistic scenario: calibration passages over a short, wide slab bridge as B-WIM
records them (the conditions the loop must work in on real records, docs/method.md §3.8, §7).

The deck: one 8 m span, 12 m wide, EI_deck 6e9 N m², mass 15 t/m, ends partially fixed
(k_r = 0.5 EI/L, the engineer declares pins). Six strain gauges across the width at midspan
(y = 1 … 11 m, z = 0.25 m), gauge factors spread ±5 %, a fresh offset per passage, 512 Hz,
0.2 µε noise. Lorries of 2, 3 and 5 axles in lane 1 (y = 3.5 m) or lane 2 (y = 8.5 m); each
gauge carries the lorry's share at its y (a bump at the lane on a uniform part, width mean 1).
Records are cut to ±10 m around the gauge line, as a B-WIM system stores them. EI follows a
time-of-day trend; occasionally a second vehicle crosses in the other lane.

``field_passage(seed)`` returns the declared site (pins, the weighed lorry at its measured
speed and entry time, ``lateral_factor`` 1, the deck's width and the gauges' y) and the record.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pipeline.core.site.config import SiteConfig, Vehicle, parse_site
from pipeline.sim.dynamics import choose_modes, simulate_response
from pipeline.sim.tracks import vehicle_tracks
from pipeline.structure.site_model import site_beam

SPAN = 8.0
WIDTH = 12.0
MASS = 15000.0
EI_DECK = 6.0e9
KR_RATIO = 0.5  # k_r·L/EI at both ends (true); declared: pins
GAUGES_Y = (1.0, 3.0, 5.0, 7.0, 9.0, 11.0)
Z = 0.25
RATE = 512.0
NOISE = 2.0e-7  # strain
LANES = (3.5, 8.5)
CUT_M = 10.0
TREND_PER_H = -0.03  # relative EI change per hour of the day
# The installation's gauge factors, ±5 % around a mean of exactly 1: a common gain is the
# calibration and cannot be told from EI (it enters as gain/EI), the spread is what the loop sees.
_gf = np.random.default_rng(4242).uniform(0.95, 1.05, 6)
GAUGE_FACTORS = _gf / _gf.mean()
LORRIES = (  # (load N, offset m) per axle
    ((70e3, 0.0), (110e3, 3.8)),
    ((65e3, 0.0), (95e3, 3.6), (95e3, 4.9)),
    ((60e3, 0.0), (90e3, 3.2), (70e3, 8.9), (70e3, 10.2), (70e3, 11.5)),
)


def share(y: np.ndarray, lane_y: float, peak: float = 1.2, c: float = 3.0) -> np.ndarray:
    """The lorry's share across the width at the gauges' y (m), width mean exactly 1."""
    mean = 1.0 + peak * c * math.sqrt(math.pi) / 2 * (
        math.erf((WIDTH - lane_y) / c) + math.erf(lane_y / c)) / WIDTH
    return (1.0 + peak * np.exp(-((np.asarray(y) - lane_y) / c) ** 2)) / mean


def site_text(axles, speed: float, entry: float, *, fixity: float | None = None,
              lane_y: float | None = None) -> str:
    """The site as the engineer declares it (pins) or, with ``fixity`` (k_r·L/EI), the true one;
    ``lane_y``: the lorry's lane across the deck (m), as the engineer notes it."""
    return deck_text(fixity) + vehicle_text("L", axles, speed, entry, lane_y)


def deck_text(fixity: float | None = None) -> str:
    """The site without vehicles: the slab, its supports and the gauges."""
    out = ["[site]", 'name = "slab"', "[structure]", f"spans = [{SPAN!r}]",
           f"mass_per_length = {MASS!r}", f"EI_design = {EI_DECK!r}", "damping_ratio = 0.03",
           "elements_per_span = 16", f"width = {WIDTH!r}"]
    if fixity is not None:
        kr = fixity * EI_DECK / SPAN
        for x in (0.0, SPAN):
            out += ["[[structure.supports]]", f"x = {x!r}", 'kind = "pin"', f"k_r = {kr!r}"]
    for i, y in enumerate(GAUGES_Y):
        out += ["[[sensors]]", f'id = "g{i + 1}"', f"x = {SPAN / 2!r}", 'quantity = "strain"',
                f"z = {Z!r}", f"y = {y!r}"]
    return "\n".join(out) + "\n"


def vehicle_text(vid: str, axles, speed: float, entry: float, lane_y: float | None) -> str:
    """One ``[[vehicles]]`` table; axles as (load N, offset m), ids ``<vid>a<k>``."""
    out = ["[[vehicles]]", f'id = "{vid}"', f"speed = {speed!r}", f"entry_time = {entry!r}"]
    if lane_y is not None:
        out.append(f"y = {lane_y!r}")
    for j, (load, off) in enumerate(axles):
        out += ["[[vehicles.axles]]", f'id = "{vid}a{j + 1}"', f"load = {load!r}",
                f"offset = {off!r}"]
    return "\n".join(out) + "\n"


def write_field_campaign(directory: Path, seeds) -> tuple[Path, Path, list]:
    """The field passages of ``seeds`` as a campaign for ``bridgeid series``: site.toml (the
    deck and one vehicle ``L<seed>`` per passage, with its lane y), one CSV per passage, and
    passages.csv (start: the passage's hour of 2026-06-01, UTC). Returns (site, manifest,
    passages)."""
    from pipeline.core.csvdata import write_csv

    directory.mkdir(parents=True, exist_ok=True)
    passages = [field_passage(seed) for seed in seeds]
    text = deck_text()
    rows = ["file,start,vehicle"]
    for fp in passages:
        v = fp.declared.vehicles[0]
        text += vehicle_text(f"L{fp.seed}", [(a.load, a.offset) for a in v.axles], v.speed,
                             v.entry_time, v.y)
        name = f"p{fp.seed:03d}.csv"
        write_csv(directory / name, fp.t, fp.channels)
        hh, rest = divmod(fp.hour * 3600.0 - v.entry_time, 3600.0)
        mm, ss = divmod(rest, 60.0)
        rows.append(f"{name},2026-06-01T{int(hh):02d}:{int(mm):02d}:{ss:09.6f}Z,L{fp.seed}")
    (directory / "site.toml").write_text(text)
    (directory / "passages.csv").write_text("\n".join(rows) + "\n")
    return directory / "site.toml", directory / "passages.csv", passages


@dataclass(frozen=True)
class FieldPassage:
    """The declared site, the record (t in s, channels ``e:g<k>``), and the truth."""

    declared: SiteConfig
    t: np.ndarray
    channels: dict[str, np.ndarray]
    EI_true: float
    lane_y: float
    hour: float
    other_vehicle: bool
    shares: np.ndarray
    seed: int


def field_passage(seed: int, *, lane: int | None = None, other_rate: float = 0.1,
                  fixity: float = KR_RATIO, trend: float = TREND_PER_H) -> FieldPassage:
    """One calibration passage, reproducible from the seed."""
    rng = np.random.default_rng(50_000 + seed)
    lane_y = LANES[int(rng.integers(2)) if lane is None else lane]
    axles = LORRIES[int(rng.integers(len(LORRIES)))]
    speed = float(rng.uniform(12.0, 22.0))
    hour = float(rng.uniform(8.0, 17.0))
    EI = EI_DECK * (1.0 + trend * (hour - 12.0))
    length = max(o for _, o in axles)
    x_gauge = SPAN / 2
    entry = (CUT_M - x_gauge) / speed  # record starts with the front axle CUT_M before the gauges
    t = np.arange(0.0, (x_gauge + CUT_M + length + CUT_M) / speed, 1.0 / RATE)
    true = parse_site(site_text(axles, speed, entry, fixity=fixity), "<true>")
    declared = parse_site(site_text(axles, speed, entry, lane_y=lane_y), "<declared>")
    beam = site_beam(true, EI)
    modes = choose_modes(beam, RATE)
    y = np.array(GAUGES_Y)

    def response(vehicle: Vehicle, lane_of: float) -> np.ndarray:
        tracks = vehicle_tracks(t, vehicle)
        r = simulate_response(beam, list(true.sensors), t, tracks, damping_ratio=0.03,
                              modes=modes)
        return np.stack([r.values[s.id] for s in true.sensors], axis=1) * share(y, lane_of)

    total = response(true.vehicles[0], lane_y)
    other = bool(rng.uniform() < other_rate)
    if other:
        other_lane = LANES[1] if lane_y == LANES[0] else LANES[0]
        v2 = Vehicle(id="X", speed=float(rng.uniform(12.0, 22.0)),
                     entry_time=float(rng.uniform(-0.2, 0.6)), lateral_factor=1.0,
                     axles=tuple(replace(a, id=f"X{a.id}") for a in true.vehicles[0].axles[:2]))
        total = total + response(v2, other_lane)
    gauge_factor = GAUGE_FACTORS
    offset = rng.normal(0.0, 5e-6, len(y))
    noise = NOISE * rng.standard_normal(total.shape)
    reading = total * gauge_factor + offset + noise
    channels = {f"e:{s.id}": reading[:, i] for i, s in enumerate(declared.sensors)}
    return FieldPassage(declared, t, channels, EI, lane_y, hour, other,
                        share(y, lane_y) * gauge_factor, seed)


__all__ = ["FieldPassage", "field_passage", "share"]
