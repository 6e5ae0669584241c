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
from pipeline.app.passage import analyse
from pipeline.core.csvdata import read_csv, write_csv
from pipeline.core.errors import ConfigError, DataError
from pipeline.core.site.config import Axle, AxleDetector, Vehicle, parse_site
from pipeline.identification.axle_hits import hit_times, measure_vehicle, measure_vehicles
from pipeline.sim.scenario import SimulationOptions, simulate_site
from pipeline.sim.streams import axle_hit_flags, hit_columns
from pipeline.sim.tracks import vehicle_tracks
from tests.support.campaign import campaign_site_toml, write_campaign
from tests.support.scenarios import EI_TRUE, NOISE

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
                     r"declared", msg) and "more than the max(0.5 m, 10%)" in msg
    assert re.search(r"the spacing of axles 1 and 2 is (5\.9\d|6\.0\d) m measured", msg)
    # One detector, three axles: the ratio of the spacings is checked (the speed is their scale,
    # so a spacing 1.5 m short reads as the declared spacings scaled, 1.0 m off).
    with pytest.raises(DataError, match=r"6\.99, 8\.00 m declared"):
        measure_vehicle(_vehicle((0.0, 6.99, 8.0)), dets[1:],
                        _hits(_vehicle((0.0, 5.5, 8.0)), [-5.0]), DT)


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
    # The source says what was used: the declared load at the speed the hits measured.
    assert "load Ta1: declared load, measured speed (axle hits)" in text
    assert js["load_sources"]["Ta2"] == "declared load, measured speed (axle hits)"
    assert abs(hit["speed"] / p.speed - 1) < 0.01
    assert abs(hit["entry_time"] - p.entry_time) <= 0.5 / RATE + 1e-9
    assert hit["declared"] == {"speed": 15.0, "entry_time": 1.0, "spacings": [0.0, 4.5],
                               "spacing_std": 0.05}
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


# ---- the geometry as field data is (issue #27) ---------------------------------------------

@pytest.mark.parametrize("fires", ["at_or_after", "nearest"])
def test_the_hit_time_is_unbiased_for_either_firing_convention(fires):
    """Arrivals at random phases (and exactly on the grid, as round simulated numbers put
    them): the simulated detector stamps the declared sample and the reader undoes it."""
    rng = np.random.default_rng(11)
    t = np.arange(0.0, 4.0, DT)
    errs = []
    for arrival in np.concatenate([rng.uniform(1.0, 3.0, 400), [1.5, 2.0]]):
        v = _vehicle((0.0,), speed=10.0, entry=float(arrival))
        flags = axle_hit_flags(t, vehicle_tracks(t, v), 0.0, fires=fires)
        (hit,) = hit_times(t, flags, "h:1", fires)
        errs.append(hit - arrival)
    errs = np.array(errs)
    print(f"\n{fires}: hit error mean {errs.mean() * 1e3:+.3f} ms, std {errs.std() * 1e3:.3f} ms "
          f"(Δt/√12 = {DT / np.sqrt(12) * 1e3:.3f} ms), max {np.abs(errs).max() * 1e3:.3f} ms")
    assert abs(errs.mean()) < 0.1 * DT  # unbiased (the half-sample bias was 0.5 Δt)
    assert np.abs(errs).max() <= 0.5 * DT + 1e-9
    assert abs(errs.std() / (DT / np.sqrt(12)) - 1) < 0.1
    # On the grid: "at or after" fires at that very sample, "nearest" too.
    flags = axle_hit_flags(t, vehicle_tracks(t, _vehicle((0.0,), 10.0, 2.0)), 0.0, fires=fires)
    assert t[np.flatnonzero(flags)[0]] == pytest.approx(2.0)


def test_the_site_file_declares_the_firing_convention_and_the_spacing_uncertainty():
    text = campaign_site_toml().replace('x = -5.0\n', 'x = -5.0\nfires = "nearest"\n')
    site = parse_site(text.replace('entry_time = 1.0\n', 'entry_time = 1.0\nspacing_std = 0.1\n'),
                      "site.toml")
    assert [d.fires for d in site.axle_detectors] == ["at_or_after", "nearest"]
    assert site.vehicles[0].spacing_std == 0.1
    assert parse_site(campaign_site_toml()).vehicles[0].spacing_std == 0.05
    with pytest.raises(ConfigError, match=r"site.toml: axle_detectors\[1\]\.fires: unknown fires "
                                          r"'first' \(expected one of 'at_or_after', 'nearest'\)"):
        parse_site(text.replace('"nearest"', '"first"'), "site.toml")
    with pytest.raises(ConfigError, match=r"vehicles\[0\]\.spacing_std"):
        parse_site(text.replace('entry_time = 1.0\n', 'entry_time = 1.0\nspacing_std = -1\n'),
                   "site.toml")


def test_spacings_a_few_cm_off_are_field_data_and_a_metre_off_is_another_vehicle():
    """A 5-axle lorry at 512 Hz as the real campaign: declared spacings off by N(0, 5 cm), the
    hits' measured spacings are used and said; one spacing 1 m off is refused."""
    rng = np.random.default_rng(27)
    dets = [AxleDetector("1", -30.0), AxleDetector("2", -5.0)]
    true_offsets = (0.0, 3.8, 9.8, 11.1, 12.4)
    dt = 1.0 / 512
    worst = 0.0
    for _ in range(30):
        v = _vehicle(true_offsets, float(rng.uniform(10, 20)), float(rng.uniform(0.5, 2)))
        declared = _vehicle((0.0, *(o + rng.normal(0, 0.05) for o in true_offsets[1:])),
                            v.speed, v.entry_time)
        t = np.arange(-6.0, 6.0, dt) + rng.uniform() * dt
        tracks = vehicle_tracks(t, v)
        times = np.array([hit_times(t, axle_hit_flags(t, tracks, d.x), "h") for d in dets])
        m = measure_vehicle(declared, dets, times, dt)
        worst = max(worst, max(abs(a - b) for a, b in zip(m.fit.spacings, true_offsets)))
        assert abs(m.fit.speed / v.speed - 1) < 0.005
    print(f"\n30 lorries, spacings declared ± 5 cm: measured within {worst * 100:.1f} cm of the "
          "truth")
    assert worst < 0.03
    # The findings say declared against measured when they differ beyond both uncertainties.
    declared = _vehicle((0.0, 3.8, 9.8 + 0.12, 11.1, 12.4), v.speed, v.entry_time)
    m = measure_vehicle(declared, dets, times, dt)
    (spacing,) = [f for f in m.findings() if f.kind == "axle_spacing"]
    assert spacing.subject == "T axle 3" and abs(spacing.measured - 9.8) < 0.03
    assert "declared 9.92 ± 0.05 m: the measured spacing is used" in spacing.text
    with pytest.raises(DataError, match=r"the spacing of axles 2 and 3 is 6\.0\d m measured, "
                                        r"7\.00 m declared, more than the max\(0\.5 m, 10%\)"):
        measure_vehicle(_vehicle((0.0, 3.8, 10.8, 11.1, 12.4)), dets, times, dt)
    with pytest.raises(DataError, match=r"channel h:2: 4 axle hits, but the site's vehicles "
                                        r"have 5 axles"):
        site = parse_site(campaign_site_toml(), "site.toml")
        site = replace(site, vehicles=(replace(declared, entry_time=v.entry_time),))
        measure_vehicles(site, t, {"h:1": axle_hit_flags(t, tracks, -30.0),
                                   "h:2": axle_hit_flags(t, tracks[:-1], -5.0)})  # one missed


def test_a_speed_change_the_hits_resolve_is_fitted_not_refused():
    """Three detectors, a lorry slowing by 2 % per 30 m: the old constant-speed check refused it
    (residual beyond a sample); now x(t) = v₀τ + ½aτ² is fitted and a is a finding."""
    dets = [AxleDetector("1", -40.0), AxleDetector("2", -20.0), AxleDetector("3", 0.0)]
    v = replace(_vehicle((0.0, 3.6, 10.8, 12.1), speed=15.0, entry=1.0),
                acceleration=-0.15)
    dt = 1.0 / 512
    t = np.arange(-6.0, 6.0, dt) + 0.37 * dt
    tracks = vehicle_tracks(t, v)
    times = np.array([hit_times(t, axle_hit_flags(t, tracks, d.x), "h") for d in dets])
    m = measure_vehicle(replace(v, acceleration=0.0), dets, times, dt)
    f = m.fit
    print(f"\n{m.text()}")
    assert f.accelerates and abs(f.acceleration + 0.15) < 3 * f.acceleration_std < 0.05
    assert abs(f.speed - 15.0) < 3 * f.speed_std and abs(f.entry_time - 1.0) < 3e-4
    assert f.residual_max <= dt
    assert any(x.kind == "acceleration" for x in m.findings())


def _clean_site_text() -> str:
    """The campaign site with noise in its [simulation]: what `simulate --csv` writes from."""
    return campaign_site_toml() + f"[simulation]\nnoise_std = {NOISE!r}\n"


def test_a_clean_simulated_csv_with_hits_adds_no_effect(tmp_path, capsys):
    """`simulate --csv` writes h: columns by the detectors' convention; `identify` refines the
    hits' timing in the base model and adds nothing (it added a time lag of −Δt/2, or a
    speed profile, when the simulator and the reader disagreed on when a detector fires)."""
    site = tmp_path / "site.toml"
    site.write_text(_clean_site_text())
    added = {}
    for seed in range(20):
        csv_path, out = tmp_path / f"clean{seed}.csv", tmp_path / f"clean{seed}.json"
        assert main(["simulate", "--config", str(site), "--csv", str(csv_path),
                     "--seed", str(seed)]) == 0
        assert main(["identify", str(csv_path), "--config", str(site), "--json",
                     str(out)]) == 0
        js = json.loads(out.read_text())
        if seed == 0:  # the terminal's headline is the JSON's EI, before and after said
            text = capsys.readouterr().out
            print(text)
            assert f"EI = {js['EI']:.6e} ± {js['EI_std']:.2e} N m² after the loop" in text
            assert f"{js['EI_before']:.6e} ± " in text and "before the loop" in text
            assert "the axle hits' timing refined from the response" in text
        assert set(js["base_params"]) == {"entry_time", "speed_profile"}
        added[seed] = [e["name"] for e in js["effects"]]
        assert abs(js["EI"] - EI_TRUE) < 3 * js["EI_std"]
    capsys.readouterr()
    print(f"\n20 clean records: effects added {sum(map(bool, added.values()))} "
          f"({ {k: v for k, v in added.items() if v} })")
    assert not any(added.values())


def test_field_geometry_is_identified_and_another_vehicle_refused():
    """Declared spacings off by N(0, 5 cm), the speed changing by ±2 % over the passage (too
    little for two detectors to resolve): identified, EI within 2σ after the loop; a spacing
    1 m off is refused."""
    site = parse_site(campaign_site_toml(), "site.toml")
    v = site.vehicles[0]
    for seed in (0, 3):
        rng = np.random.default_rng(seed)
        speed = float(rng.uniform(12, 18))
        acc = (1 if seed % 2 else -1) * 0.02 * speed / (60.0 / speed)  # 2 % over 60 m
        true = replace(v, speed=speed, entry_time=float(rng.uniform(0.8, 1.5)),
                       acceleration=acc)
        axles = tuple(replace(a, offset=a.offset + float(rng.normal(0, 0.05))) if a.offset
                      else a for a in v.axles)
        declared = replace(site, vehicles=(replace(v, axles=axles),))
        rec = simulate_site(site, SimulationOptions(rate_hz=200.0, pre=5.0, seed=seed,
                                                    noise_std=NOISE), vehicles=[true])
        hits, notes = hit_columns(site, rec)
        assert not notes
        done = analyse(declared, rec.t, {**rec.channels, **hits})
        js = done.to_json()
        z = (js["EI"] - EI_TRUE) / js["EI_std"]
        print(f"\nseed {seed}: a {acc:+.3f} m/s², spacing declared {axles[1].offset:.3f} m, "
              f"measured {done.hits.vehicles[0].fit.spacings[1]:.3f} m (true 4.5); EI before "
              f"the loop {js['EI_before'] / EI_TRUE - 1:+.2%}, after {z:+.2f}σ "
              f"(σ {js['EI_std'] / EI_TRUE:.2%})")
        assert not js["effects"] and not js["unexplained"]
        assert abs(z) < 2
        assert abs(done.hits.vehicles[0].fit.spacings[1] - 4.5) < abs(axles[1].offset - 4.5) \
            or abs(axles[1].offset - 4.5) < 0.03
    wrong = replace(site, vehicles=(replace(v, axles=(v.axles[0], replace(v.axles[1],
                                                                           offset=5.5))),))
    with pytest.raises(DataError, match=r"the spacing of axles 1 and 2 is 4\.\d\d m measured, "
                                        r"5\.50 m declared"):
        analyse(wrong, rec.t, {**rec.channels, **hits})


def test_one_passage_of_a_campaign_picks_its_vehicle(tmp_path, capsys):
    """A campaign's site file declares every lorry; `identify --vehicle ID` picks the one that
    crossed, as `series` does for a manifest row; without it the error says so."""
    site_path, _, truth = write_campaign(tmp_path, 1, seed=3)
    lorry = ('[[vehicles]]\nid = "U"\nspeed = 12.0\nentry_time = 1.0\n' + "".join(
        f'[[vehicles.axles]]\nid = "Ua{k}"\nload = 9e4\noffset = {o!r}\n'
        for k, o in enumerate((0.0, 3.2, 4.5))))
    site_path.write_text(site_path.read_text() + lorry)
    record = str(tmp_path / truth[0].file)
    out = tmp_path / "one.json"
    assert main(["identify", record, "--config", str(site_path), "--no-diagnose"]) == 2
    err = capsys.readouterr().err
    assert "2 axle hits, but the site's vehicles have 5 axles in all: T (2), U (3)" in err
    assert "--vehicle ID" in err
    assert main(["identify", record, "--config", str(site_path), "--vehicle", "T",
                 "--no-diagnose", "--json", str(out)]) == 0
    js = json.loads(out.read_text())
    assert [h["vehicle"] for h in js["axle_hits"]] == ["T"]
    assert abs(js["EI"] / truth[0].EI - 1) < 0.01
    capsys.readouterr()
    assert main(["identify", record, "--config", str(site_path), "--vehicle", "L9",
                 "--no-diagnose"]) == 2
    err = capsys.readouterr().err
    print("\n" + err)
    assert "--vehicle L9: no [[vehicles]] with that id" in err and "(declared: T, U)" in err
