"""Declared against measured: a braking truck, a wrong entry time, a lorry heavier
than declared are findings with their size and σ; a passage as declared has none."""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest

from pipeline.app.summary import format_identification
from pipeline.core.site.config import parse_site
from pipeline.identification.record import identify_passage
from pipeline.sim.scenario import SimulationOptions, simulate_site

SITE = """
[site]
name = "findings"
[structure]
spans = [30.0]
mass_per_length = 8000.0
EI_design = 2e10
damping_ratio = 0.03
elements_per_span = 10
[[sensors]]
id = "mid"
x = 15.0
quantity = "displacement"
[[vehicles]]
id = "T"
speed = 15.0
entry_time = 2.0
[[vehicles.axles]]
id = "Ta1"
load = 100000.0
offset = 0.0
[[vehicles.axles]]
id = "Ta2"
load = 180000.0
offset = 4.5
"""
DECEL = 1.5  # m/s², from the entry on


@pytest.fixture(scope="module")
def site():
    return parse_site(SITE, "<findings>")


def braking(v0: float, te: float, decel: float):
    def x(t):
        tau = np.asarray(t) - te
        t_stop = v0 / decel
        tb = np.clip(tau, 0.0, t_stop)
        return np.where(tau < 0, v0 * tau, v0 * tb - 0.5 * decel * tb * tb)
    return x


def _kinds(res):
    return {f.kind: f for f in res.findings}


def test_a_braking_truck_is_a_finding_with_its_deceleration(site):
    v = site.vehicles[0]
    opts = SimulationOptions(rate_hz=100.0, pre=3.0, noise_std=1e-5, measure_positions=True,
                             seed=5)
    rec = simulate_site(site, opts, positions={"T": braking(v.speed, v.entry_time, DECEL)})
    res = identify_passage(site, rec.t, rec.channels)
    found = _kinds(res)
    assert set(found) == {"speed", "acceleration"}, [f.text for f in res.findings]
    a = found["acceleration"]
    assert a.measured == pytest.approx(-DECEL, rel=0.1) and a.std < 0.05 * DECEL
    assert re.search(r"braked on the structure: 14\.\d\d → 11\.\d\d m/s", a.text), a.text
    s = found["speed"]
    assert s.declared == 15.0 and 11.0 < s.measured < 15.0
    text = format_identification(site, res)
    assert "finding: vehicle T braked on the structure" in text
    assert res.to_json()["findings"][0]["kind"] in ("speed", "acceleration")


def test_a_passage_as_declared_has_no_finding(site):
    """Constant speed, the declared entry, measured axle loads with a 10 % dynamic part around
    the declared static loads: no finding over 12 seeds (3σ: a false alarm in ~0.3 %)."""
    for seed in range(12):
        opts = SimulationOptions(rate_hz=100.0, pre=3.0, noise_std=1e-5, load_rel_std=0.1,
                                 measure_axle_loads=True, measure_positions=True, seed=seed)
        rec = simulate_site(site, opts)
        res = identify_passage(site, rec.t, rec.channels)
        assert res.findings == [], (seed, [f.text for f in res.findings])


def test_a_wrong_entry_time_and_a_heavier_axle_are_findings(site):
    opts = SimulationOptions(rate_hz=100.0, pre=3.0, noise_std=1e-5, load_rel_std=0.1,
                             measure_axle_loads=True, measure_positions=True, seed=3)
    rec = simulate_site(site, opts)
    v = site.vehicles[0]
    # the site file says 0.5 s later, and the rear axle 20 % lighter than it is
    axles = (v.axles[0], replace(v.axles[1], load=0.8 * v.axles[1].load))
    wrong = replace(site, vehicles=(replace(v, entry_time=2.5, axles=axles),))
    found = _kinds(identify_passage(wrong, rec.t, rec.channels))
    assert set(found) == {"entry_time", "axle_load"}, list(found)
    assert found["entry_time"].measured == pytest.approx(2.0, abs=0.01)
    load = found["axle_load"]
    assert load.subject == "Ta2" and load.measured == pytest.approx(180000.0, rel=0.03)
    assert abs(load.measured - 180000.0) < 3 * load.std + 0.01 * 180000.0
