"""Speed and entry time from axle hits in a file (h: columns): two detectors, one detector with
the declared spacings, the declared axles checked against the hits, and bridgeid identify using
them."""

from __future__ import annotations

import json
import re
from dataclasses import replace

import numpy as np
import pytest

from pipeline.app.cli import main
from pipeline.core.csvdata import read_csv, write_csv
from pipeline.core.errors import DataError
from pipeline.core.site.config import Axle, AxleDetector, Vehicle, parse_site
from pipeline.identification.axle_hits import hit_times, measure_vehicle, measure_vehicles
from pipeline.sim.streams import axle_hit_flags
from pipeline.sim.tracks import vehicle_tracks
from tests.support.campaign import campaign_site_toml, write_campaign

RATE = 100.0
DT = 1.0 / RATE


def _vehicle(offsets, speed=13.7, entry=1.23) -> Vehicle:
    return Vehicle(id="T", speed=speed, entry_time=entry, lateral_factor=1.0,
                   axles=tuple(Axle(id=f"a{k}", load=1e5, offset=o)
                               for k, o in enumerate(offsets)))


def _hits(vehicle: Vehicle, xs, phase: float = 0.0) -> np.ndarray:
    """Hit times (s, detectors × axles) as a detector sampled at RATE records them."""
    t = np.arange(-6.0, 6.0, DT) + phase * DT
    tracks = vehicle_tracks(t, vehicle)
    return np.array([hit_times(t, axle_hit_flags(t, tracks, x), "h") for x in xs])


def test_a_hit_is_the_leading_edge_less_half_a_sample():
    t = np.arange(0.0, 1.0, DT)
    flags = np.zeros_like(t)
    flags[30:34] = 1.0
    flags[60] = 2.0
    assert np.allclose(hit_times(t, flags, "h:1"), [0.295, 0.595])
    with pytest.raises(DataError, match=r"h:1: a hit is on at the record's first sample"):
        hit_times(t, np.ones_like(t), "h:1")


def test_two_detectors_measure_speed_and_entry_with_an_honest_sigma():
    rng = np.random.default_rng(7)
    dets = [AxleDetector("1", -30.0), AxleDetector("2", -5.0)]
    errs_v, errs_t = [], []
    for _ in range(200):
        v = _vehicle((0.0, 4.5), float(rng.uniform(8, 25)), float(rng.uniform(0.5, 2)))
        m = measure_vehicle(v, dets, _hits(v, [-30.0, -5.0], rng.uniform()), DT)
        errs_v.append((m.fit.speed - v.speed) / m.fit.speed_std)
        errs_t.append((m.fit.entry_time - v.entry_time) / m.fit.entry_time_std)
        assert m.method == "two detectors"
        assert abs(m.fit.speed / v.speed - 1) < 0.01
        assert abs(m.fit.spacings[1] - 4.5) < v.speed * DT
        assert m.fit.residual_max <= DT
    within = np.mean(np.abs(errs_v) < 2), np.mean(np.abs(errs_t) < 2)
    spread = np.std(errs_v), np.std(errs_t)
    print(f"\n200 passages, two detectors 25 m apart at 100 Hz: within 2σ speed {within[0]:.0%}, "
          f"entry {within[1]:.0%}; error ÷ σ spread {spread[0]:.2f}, {spread[1]:.2f}")
    assert min(within) >= 0.9
    assert min(spread) > 0.3  # σ not grossly conservative either


def test_one_detector_and_the_declared_spacings():
    v = _vehicle((0.0, 3.6, 10.8, 12.1), speed=16.2, entry=0.7)  # a tractor and semi-trailer
    m = measure_vehicle(v, [AxleDetector("1", -5.0)], _hits(v, [-5.0]), DT)
    assert m.method == "one detector and the declared axle spacings"
    assert m.fit.dof == 2 and m.fit.residual_max <= DT
    print(f"\none detector, 4 axles over 12.1 m at 100 Hz: {m.fit.speed:.3f} ± "
          f"{m.fit.speed_std:.2g} m/s (true 16.2), residual {m.fit.residual_rms * 1e3:.2f} ms")
    assert abs(m.fit.speed - 16.2) < 2 * m.fit.speed_std < 0.03 * 16.2
    assert abs(m.fit.entry_time - 0.7) < 3 * m.fit.entry_time_std
    # Two axles: the spacing is the speed's scale, nothing checks it, and the result says so.
    v2 = _vehicle((0.0, 4.5), speed=16.2, entry=0.7)
    m2 = measure_vehicle(v2, [AxleDetector("1", -5.0)], _hits(v2, [-5.0]), DT)
    assert m2.fit.dof == 0 and "nothing to check it" in m2.notes[0]
    with pytest.raises(DataError, match="speed cannot be measured"):
        measure_vehicle(_vehicle((0.0,)), [AxleDetector("1", -5.0)],
                        _hits(_vehicle((0.0,)), [-5.0]), DT)


def test_hits_that_do_not_match_the_declared_spacings_are_an_error_naming_the_numbers():
    true = _vehicle((0.0, 6.01))
    declared = _vehicle((0.0, 6.99))
    dets = [AxleDetector("1", -30.0), AxleDetector("2", -5.0)]
    with pytest.raises(DataError) as exc:
        measure_vehicle(declared, dets, _hits(true, [-30.0, -5.0]), DT)
    msg = str(exc.value)
    print("\n" + msg)
    assert re.search(r"spacings from the front axle (5\.9\d|6\.0\d) m measured, 6\.99 m "
                     r"declared", msg) and "> the sample interval 10 ms" in msg
    # One detector, three axles: the ratio of the spacings is checked.
    with pytest.raises(DataError, match=r"6\.99, 8\.00 m declared"):
        measure_vehicle(_vehicle((0.0, 6.99, 8.0)), dets[1:],
                        _hits(_vehicle((0.0, 6.01, 8.0)), [-5.0]), DT)


def test_bad_h_columns_are_errors_naming_the_channel():
    site = parse_site(campaign_site_toml(), "site.toml")
    v = replace(site.vehicles[0], speed=12.0)
    t = np.arange(-5.0, 5.0, DT)
    tracks = vehicle_tracks(t, v)
    flags = axle_hit_flags(t, tracks, -5.0)
    with pytest.raises(DataError, match=r"channel h:9: no \[\[axle_detectors\]\] with id '9'"):
        measure_vehicles(site, t, {"h:9": flags})
    extra = flags.copy()
    extra[-3] = 1.0
    with pytest.raises(DataError, match=r"channel h:2: 3 axle hits, but the site's vehicles "
                                        r"have 2 axles in all: T \(2\)"):
        measure_vehicles(site, t, {"h:1": axle_hit_flags(t, tracks, -30.0), "h:2": extra})
    assert measure_vehicles(site, t, {"w:s1": t}) is None


def test_identify_uses_the_measured_speed_and_entry_time(tmp_path, capsys):
    site_path, _, truth = write_campaign(tmp_path, 1, seed=3)
    p = truth[0]
    out = tmp_path / "out.json"
    assert main(["identify", str(tmp_path / p.file), "--config", str(site_path),
                 "--json", str(out), "--no-diagnose"]) == 0
    text = capsys.readouterr().out
    js = json.loads(out.read_text())
    hit = js["axle_hits"][0]
    print(f"\ntrue speed {p.speed:.4f} m/s, entry {p.entry_time:.4f} s; {text.splitlines()[-1]}")
    assert "axle hits: vehicle T: speed" in text and "declared 15 m/s, 1 s" in text
    assert abs(hit["speed"] / p.speed - 1) < 0.01
    assert abs(hit["entry_time"] - p.entry_time) <= 0.5 / RATE + 1e-9
    assert hit["declared"] == {"speed": 15.0, "entry_time": 1.0, "spacings": [0.0, 4.5]}
    assert hit["speed_differs"] and any(f["kind"] == "speed" for f in js["findings"])
    assert abs(js["EI"] / p.EI - 1) < 0.01
    # The same record without its h: columns is identified at the declared 15 m/s: far off.
    rec = read_csv(tmp_path / p.file)
    bare = tmp_path / "bare.csv"
    write_csv(bare, rec.t, {k: v for k, v in rec.channels.items() if not k.startswith("h:")})
    assert main(["identify", str(bare), "--config", str(site_path), "--json", str(out),
                 "--no-diagnose"]) == 0
    declared = json.loads(out.read_text())
    assert declared["axle_hits"] is None
    assert abs(declared["EI"] / p.EI - 1) > 0.03
