"""A wide deck with a gauge line across it: each gauge carries its own share of the lorry, so
one sensor alone gives EI/η; the width integral of the line gives the deck's EI
(pipeline/identification/deck.py), and the loop names the distribution (effect load_distribution)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.core.errors import ConfigError
from pipeline.core.site.config import parse_site
from pipeline.identification.deck import width_weights
from pipeline.identification.record import identify_passage
from pipeline.loop.diagnose import diagnose
from pipeline.sim.scenario import SensorErrors, SimulationOptions, simulate_site
from tests.support.scenarios import EI_TRUE, MASS, NOISE, SPAN

WIDTH = 10.0
GAUGES_Y = (1.0, 3.0, 5.0, 7.0, 9.0)


def deck_toml(width=WIDTH, ys=GAUGES_Y, extra_sensor=True) -> str:
    out = ["[site]", 'name = "wide-deck"', "[structure]", f"spans = [{SPAN!r}]",
           f"mass_per_length = {MASS!r}", f"EI_design = {EI_TRUE!r}", "damping_ratio = 0.02",
           "elements_per_span = 16", f"width = {width!r}"]
    for i, y in enumerate(ys):
        out += ["[[sensors]]", f'id = "g{i + 1}"', f"x = {SPAN / 2!r}", f"y = {y!r}"]
    if extra_sensor:
        out += ["[[sensors]]", 'id = "q1"', "x = 6.0"]
    out += ["[[vehicles]]", 'id = "T"', "speed = 15.0", "entry_time = 1.0",
            "[[vehicles.axles]]", 'id = "Ta1"', "load = 150000.0", "offset = 0.0",
            "[[vehicles.axles]]", 'id = "Ta2"', "load = 250000.0", "offset = 4.5"]
    return "\n".join(out) + "\n"


def share(y: np.ndarray, lane_y: float, peak=1.0, c=3.0) -> np.ndarray:
    """A lorry's share across the width: a bump at its lane on a uniform part, width mean 1
    exactly (normalised by the closed-form integral)."""
    bump = lambda u: peak * np.exp(-((u - lane_y) / c) ** 2)
    mean = 1.0 + peak * c * math.sqrt(math.pi) / 2 * (
        math.erf((WIDTH - lane_y) / c) + math.erf(lane_y / c)) / WIDTH
    return (1.0 + bump(np.asarray(y))) / mean


def simulate(lane_y: float, seed: int):
    site = parse_site(deck_toml(), "<wide deck>")
    d = share(np.array(GAUGES_Y), lane_y)
    errs = {f"g{i + 1}": SensorErrors(noise_std=NOISE, gain=float(d[i])) for i in range(5)}
    # The sensor at 6 m (no y) sees the whole lorry as the beam does.
    errs["q1"] = SensorErrors(noise_std=NOISE)
    opts = SimulationOptions(EI=EI_TRUE, rate_hz=100.0, pre=5.0, seed=seed, noise_std=NOISE,
                             sensor_errors=errs)
    return site, simulate_site(site, opts), d


def test_width_weights_sum_to_one_and_hold_the_outer_values_to_the_edges():
    q = width_weights(np.array([1.0, 3.0, 5.0, 7.0, 9.0]), 10.0)
    assert q.sum() == pytest.approx(1.0, abs=1e-15)
    assert q == pytest.approx([0.2] * 5)
    q = width_weights(np.array([2.0, 4.0, 9.0]), 10.0)
    assert q == pytest.approx([0.3, 0.35, 0.35])


@pytest.mark.parametrize("lane_y", [3.0, 7.5])
def test_deck_EI_from_the_width_integral_while_each_gauge_gives_EI_over_its_share(lane_y):
    errs, spreads = [], []
    for seed in range(3):
        site, rec, d = simulate(lane_y, seed)
        res = identify_passage(site, rec.t, rec.channels)
        per = {s.id: s.EI for s in res.per_sensor}
        line = res.deck[0]
        assert line.sensors == ("g1", "g2", "g3", "g4", "g5")
        gauges = np.array([per[f"g{i + 1}"] for i in range(5)])
        # One gauge alone gives EI/η_i: off by the share, tens of per cent.
        assert np.allclose(gauges / EI_TRUE, 1.0 / d, rtol=0.01)
        spreads.append(np.ptp(gauges) / EI_TRUE)
        errs.append(line.EI / EI_TRUE - 1)
        assert line.shares == pytest.approx(dict(zip(line.sensors, d)), rel=0.02)
        assert res.to_json()["deck"][0]["EI"] == line.EI
    print(f"\nlane y = {lane_y}: gauge EI spread {np.mean(spreads):.0%}, deck EI errors "
          f"{', '.join(f'{e:+.3%}' for e in errs)}")
    assert min(spreads) > 0.3
    assert max(abs(e) for e in errs) < 0.02


def test_the_loop_names_the_load_distribution_of_a_gauge_line():
    site, rec, d = simulate(3.0, 0)
    res = identify_passage(site, rec.t, rec.channels)
    diag = diagnose(site, rec.t, rec.channels, res)
    assert diag.effect_names[:1] == ("load_distribution",)
    js = diag.to_json()
    eff = js["effects"][0]
    shares = np.array([eff["params"][f"share:g{i + 1}"] for i in range(5)])
    ratio = shares / np.exp(np.mean(np.log(shares)))
    assert ratio == pytest.approx(d / np.exp(np.mean(np.log(d))), rel=0.01)
    assert js["diagnosis"]["lowpass_hz"] > 0
    assert set(js["diagnosis"]["residual_samples"]) == {"g1", "g2", "g3", "g4", "g5", "q1"}


@pytest.mark.parametrize("edit, match", [
    (lambda s: s.replace(f"width = {WIDTH!r}\n", ""), r"sensors\[0\]\.y: .*needs structure.width"),
    (lambda s: s.replace("y = 9.0", "y = 12.0"), r"sensors\[4\]\.y: outside the deck's width"),
])
def test_positions_across_the_deck_are_checked(edit, match):
    with pytest.raises(ConfigError, match=match):
        parse_site(edit(deck_toml()), "<edited>")


def test_measured_influence_lines_show_the_fixity_the_pinned_model_lacks(tmp_path):
    """A field-like passage (partially fixed ends, declared pins): the influence lines read from
    the passage agree with the model after the loop (rotational restraint found) and not with
    the pinned model before it; the report shows them."""
    from pipeline.loop.influence_estimate import measured_influence_lines
    from pipeline.loop.report import write_report
    from tests.support.field import field_passage

    fp = field_passage(3)
    res = identify_passage(fp.declared, fp.t, fp.channels)
    d = diagnose(fp.declared, fp.t, fp.channels, res)
    assert "rotational_restraint" in d.effect_names
    after = measured_influence_lines(d.passage, d.final.state)
    before = measured_influence_lines(d.passage, d.base.state)
    for a, b in zip(after, before):
        assert a.misfit() < 5.0 and b.misfit() > a.misfit(), (a.sensor, a.misfit(), b.misfit())
        assert np.all(a.std > 0)
    md = write_report(d, res, tmp_path / "rep").read_text()
    assert "## Influence lines" in md and (tmp_path / "rep" / "influence.png").stat().st_size
