"""The live pipeline's series (pipeline/stream/live_series.py): as closed-loop passages arrive,
the bridge's effects are fitted jointly over the recent ones and the trend follows their joint
EIs; a passage whose own loop names no bridge effect costs no joint solve."""

from __future__ import annotations

import numpy as np

from pipeline.core.site.config import parse_site
from pipeline.identification.record import identify_passage
from pipeline.loop.diagnose import diagnose
from pipeline.sim.scenario import SimulationOptions, simulate_site
from pipeline.stream.live_series import LiveSeries
from tests.support.scenarios import EI_TRUE, NOISE, RATE, SPAN, site_toml

K_R = 0.75 * EI_TRUE / SPAN  # N m/rad at both ends: the same bridge for every passage


def _diagnosed(seed: int, restrained: bool):
    declared = parse_site(site_toml(), "<declared: pinned>")
    true = parse_site(site_toml(supports=[
        {"x": 0.0, "kind": "pin", "k_r": K_R}, {"x": SPAN, "kind": "pin", "k_r": K_R}]),
        "<true>") if restrained else declared
    rec = simulate_site(true, SimulationOptions(EI=EI_TRUE, rate_hz=RATE, pre=5.0, seed=seed,
                                                noise_std=NOISE))
    ident = identify_passage(declared, rec.t, rec.channels)
    return diagnose(declared, rec.t, rec.channels, ident)


def _add(series: LiveSeries, i: int, d) -> dict:
    js = d.to_json()
    return series.add(f"passage {i}", d, js["EI_after"], js["EI_std"], hour=8.0 + 0.5 * i,
                      temperature=None, lane_y=None)


def test_the_restraint_every_passage_shows_is_fitted_once_over_the_series():
    series = LiveSeries()
    outs, own = [], []
    for i, seed in enumerate(range(4), start=1):
        d = _diagnosed(seed, restrained=True)
        assert "rotational_restraint" in d.effect_names, d.effect_names
        own.append(d)
        outs.append(_add(series, i, d))
    assert outs[0]["campaign"] is None  # one passage: nothing is shared yet
    assert [o["environmental_trend"] is None for o in outs] == [True, True, True, False]
    cf = outs[-1]["campaign"]
    assert cf["shared_effects"] == ["rotational_restraint"], cf
    assert [p["label"] for p in cf["passages"]] == [f"passage {i}" for i in range(1, 5)]
    k = [q for q in cf["params"] if q["effect"] == "rotational_restraint"]
    assert k and not any(q["at_bound"] for q in k)
    for q in k:
        assert abs(q["value"] - K_R) < 4 * q["std"], (q, K_R)
    for p in cf["passages"]:
        assert abs(p["EI"] - EI_TRUE) < 3 * p["EI_std"], p
    # One k_r from four passages is better determined than each passage's own.
    own_std = [sd for d in own for e in d.to_json()["effects"]
               if e["name"] == "rotational_restraint" for sd in e["params_std"].values()]
    assert len(own_std) == 4 and k[0]["std"] < min(own_std)
    # The trend is fitted to the joint EIs, not to each passage's own.
    assert [(pt.EI, pt.EI_std) for pt in series._points] == [
        (p["EI"], p["EI_std"]) for p in cf["passages"]]
    assert outs[-1]["environmental_trend"]["covariate"] == "time_of_day"


def test_passages_without_a_bridge_effect_cost_no_joint_solve():
    series = LiveSeries()
    for i, seed in enumerate(range(2), start=1):
        out = _add(series, i, _diagnosed(seed, restrained=False))
        assert out["campaign"] is None
    assert np.isfinite(series._points[-1].EI)


def test_the_terminal_line_shows_the_series_fit():
    from pipeline.app.summary import format_result_line

    r = {"passage": 2, "stage": "diagnosis", "status": "ok", "EI": 1.2e10, "effects": [],
         "residual_before": 1.0, "residual_after": 0.5, "EI_before": 1.1e10, "EI_after": 1.2e10,
         "EI_std": 1e7, "campaign": {"shared_effects": ["rotational_restraint"], "passages": [
             {"label": "passage 1", "EI": 1.19e10, "EI_std": 8e6},
             {"label": "passage 2", "EI": 1.21e10, "EI_std": 8e6}]}}
    line = format_result_line(r, truth=1.2e10)
    assert line.endswith("\n    series: rotational_restraint shared by the last 2 passages; "
                         "EI joint 1.21000e+10 ± 8.00e+06 (truth +0.833%, +12.50σ)"), line
    assert "series:" not in format_result_line({**r, "campaign": None})


def test_the_trend_follows_the_decks_ei_when_every_passage_has_it():
    """Where every passage has the deck's EI (gauge lines across the width), the trend is
    fitted to it, the quantity that does not move with the lane; when one passage lacks it the
    whole trend stays on the line EI (never a mixture)."""
    diagnosed = [_diagnosed(seed, restrained=False) for seed in range(4)]
    for missing in (None, 3):
        series = LiveSeries(joint_fit=False)
        for i, d in enumerate(diagnosed):
            js = d.to_json()
            deck = None if i == missing else (1.25 * js["EI_after"], 1.25 * js["EI_std"])
            out = series.add(f"passage {i}", d, js["EI_after"], js["EI_std"], hour=8.0 + i,
                             temperature=None, lane_y=None, deck=deck)
        trend = out["environmental_trend"]
        line = np.mean([d.to_json()["EI_after"] for d in diagnosed])
        want, quantity = (1.25 * line, "deck") if missing is None else (line, "line")
        assert trend["EI_quantity"] == quantity
        assert abs(trend["EI_ref"] / want - 1) < 0.01, (trend["EI_ref"], want)
