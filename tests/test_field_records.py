"""The loop on field-like records (tests/support/field.py): a short, wide slab with partially
fixed ends, six strain gauges across the width at midspan, 512 Hz records cut to ±10 m around
the gauge line, lorries of 2, 3 and 5 axles in two lanes, a time-of-day EI trend and occasional
traffic in the other lane. The engineer declares pins and one girder-less deck.

Must show: the load distribution and the end fixity are named, the deck EI after the loop is
right, no passage is called reliable with a large error, few are left unexplained."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.errors import BridgeidError
from pipeline.identification.record import identify_passage
from pipeline.loop.campaign import (
    CampaignPassage,
    campaign_passage,
    fit_campaign,
    format_campaign,
    lane_key,
    weighted_scatter,
)
from pipeline.loop.diagnose import diagnose
from pipeline.loop.forward import ForwardModel
from pipeline.loop.trend import fit_environmental_trend
from tests.support.field import EI_DECK, KR_RATIO, LANES, SPAN, field_passage

N_PASSAGES = 30


@pytest.fixture(scope="module")
def campaign():
    """(passage, identification, diagnosis) per passage; a passage the core refuses (another
    vehicle already on the deck when the record starts: no quiet baseline) is kept aside with
    its message, as the series does."""
    out, refused = [], []
    for seed in range(N_PASSAGES):
        fp = field_passage(seed)
        try:
            res = identify_passage(fp.declared, fp.t, fp.channels)
        except BridgeidError as exc:
            refused.append((fp, str(exc)))
            continue
        out.append((fp, res, diagnose(fp.declared, fp.t, fp.channels, res)))
    return out, refused


def _deck_error(fp, d) -> tuple[float, float]:
    deck = d.deck_after()
    EI, sd = (deck[0]["EI"], deck[0]["EI_std"]) if deck else (d.EI_after, d.EI_std)
    return EI / fp.EI_true - 1, sd / fp.EI_true


def test_field_campaign_distribution_fixity_and_deck_EI(campaign):
    done, refused = campaign
    # Only a passage with another vehicle may be refused, and it says why.
    assert all(fp.other_vehicle and "not distinguishable from their noise" in why
               for fp, why in refused), refused
    rows = [(fp, d, *_deck_error(fp, d)) for fp, _, d in done]
    for fp, d, err, sd in rows:
        print(f"lane {fp.lane_y} other {int(fp.other_vehicle)} {d.effect_names} deck "
              f"{err:+.2%} ± {sd:.2%} reliable {d.EI_reliable}")
    named = [("load_distribution" in d.effect_names) for _, d, _, _ in rows]
    fixity = [any(e in d.effect_names for e in ("rotational_restraint", "clamped_ends"))
              for _, d, _, _ in rows]
    reliable = [(err, sd) for _, d, err, sd in rows if d.EI_reliable]
    unexplained = [d.unexplained for _, d, _, _ in rows]
    print(f"\nload_distribution named {np.mean(named):.0%}, end fixity {np.mean(fixity):.0%}, "
          f"unexplained {np.mean(unexplained):.0%}; reliable deck EI |error| mean "
          f"{np.mean([abs(e) for e, _ in reliable]):.2%}, max "
          f"{max(abs(e) for e, _ in reliable):.2%}")
    assert np.mean(named) >= 0.9
    assert np.mean(fixity) >= 0.8
    # other_traffic needs evidence of a second vehicle: none where there was none.
    assert not any("other_traffic" in d.effect_names for fp, d, _, _ in rows
                   if not fp.other_vehicle)
    # Refused or unexplained: the passages the loop cannot vouch for, ≤ 10 % of the campaign.
    assert (sum(unexplained) + len(refused)) / N_PASSAGES <= 0.1
    # No passage is called reliable with an error over 5 %, and the deck EI is within 2 %.
    assert all(abs(e) <= 0.05 for e, _ in reliable)
    assert np.mean([abs(e) <= 0.02 for e, _ in reliable]) >= 0.9


def test_core_deck_EI_without_the_loop_carries_the_fixity_bias(campaign):
    """Before the loop the width integral already removes the distribution, but the pinned
    model is too flexible for partially fixed ends: the deck EI is ~15 % high, which is what
    the loop's end fixity corrects."""
    errs = [res.deck[0].EI / fp.EI_true - 1 for fp, res, _ in campaign[0]
            if not fp.other_vehicle]
    assert 0.08 < np.median(errs) < 0.25


@pytest.fixture(scope="module")
def joint(campaign):
    """The campaign's joint fit of the bridge effects, members labelled by seed."""
    done, _ = campaign
    members = [campaign_passage(str(fp.seed), d, fp.declared.vehicles[0].y)
               for fp, _, d in done]
    return fit_campaign(members)


def test_campaign_fit_shares_the_distribution_per_lane_and_the_end_fixity(campaign, joint):
    """Over the campaign the load distribution (one set of shares per lane) and the end fixity
    are bridge effects: fitted once, with the shares of each lane within 1 % of the truth (gauge
    factor × lane share, geometric mean 1) and k_r within 10 %; the deck EI of every passage of
    the joint fit within 2 %; only passages with another vehicle are left out."""
    done, _ = campaign
    by_seed = {str(fp.seed): fp for fp, _, _ in done}
    print("\n".join(format_campaign(joint)))
    assert set(joint.shared) == {"load_distribution", "rotational_restraint"}
    assert all(by_seed[lb].other_vehicle for lb in set(by_seed) - set(joint.labels))
    for lane in LANES:
        fp = next(by_seed[lb] for lb in joint.labels if by_seed[lb].lane_y == lane)
        truth = fp.shares / np.exp(np.mean(np.log(fp.shares)))
        fitted = np.ones(len(truth))
        fitted[1:] = [q.value for q in joint.params if q.group == lane_key(lane)]
        fitted[0] = 1.0 / np.prod(fitted[1:])
        assert np.max(np.abs(fitted / truth - 1)) < 0.01, (lane, fitted, truth)
    (k_r,) = [q for q in joint.params if q.name == "k_r"]
    assert abs(k_r.value / (KR_RATIO * EI_DECK / SPAN) - 1) < 0.10
    errors = [deck[0]["EI"] / by_seed[lb].EI_true - 1 for lb, deck in zip(joint.labels,
                                                                           joint.decks)]
    print("deck EI errors after the joint fit:", np.round(np.array(errors) * 100, 2))
    assert max(abs(e) for e in errors) <= 0.02


def test_detrended_campaign_scatter_is_that_of_the_campaign_without_the_trend(campaign, joint):
    """The time-of-day trend fitted to the joint EIs leaves a scatter ≤ 1.5 × that of the same
    passages without the trend (the same seeds with trend 0, fitted jointly the same way; their
    own-loop fits serve as the starts)."""
    done, _ = campaign
    by_seed = {str(fp.seed): (fp, d) for fp, _, d in done}
    hours = [by_seed[lb][0].hour for lb in joint.labels]
    trend = fit_environmental_trend(joint.EI, joint.EI_std, hours=hours)
    flat = []
    for lb in joint.labels:
        fp0 = field_passage(int(lb), trend=0.0)
        ident = identify_passage(fp0.declared, fp0.t, fp0.channels)
        p0 = ForwardModel.build(fp0.declared, fp0.t, fp0.channels, ident)
        flat.append(CampaignPassage(lb, p0, by_seed[lb][1].final, lane_key(fp0.lane_y)))
    flat_fit = fit_campaign(flat)
    without = weighted_scatter(flat_fit.EI, flat_fit.EI_std)
    print(f"scatter: raw {trend.scatter_raw:.3%}, detrended {trend.scatter_corrected:.3%}, "
          f"campaign without the trend {without:.3%}")
    assert trend.significant
    assert trend.scatter_corrected <= 1.5 * without


def test_bridgeid_series_shares_the_bridge_effects_of_a_field_campaign(tmp_path):
    """`bridgeid series` on six field passages written as CSV files (two lanes, one with a
    second vehicle): the JSON names the shared effects, each passage's joint deck EI is within
    2 % and the passage with the other vehicle is left out of the joint fit by name."""
    import json

    from pipeline.app.series import run_series
    from tests.support.field import write_field_campaign

    site, manifest, passages = write_field_campaign(tmp_path / "campaign", range(6))
    out = tmp_path / "series.json"
    assert run_series(str(manifest), str(site), json_out=str(out), workers=2) == 0
    js = json.loads(out.read_text())
    campaign = js["series"]["campaign"]
    assert campaign["shared_effects"] == ["load_distribution", "rotational_restraint"]
    truth = {f"p{fp.seed:03d}.csv": fp for fp in passages}
    joint = [p for p in js["passages"] if "EI_joint" in p]
    assert {p["file"] for p in js["passages"]} - {p["file"] for p in joint} == {
        name for name, fp in truth.items() if fp.other_vehicle}
    for p in joint:
        err = p["deck_joint"][0]["EI"] / truth[p["file"]].EI_true - 1
        assert abs(err) <= 0.02, (p["file"], err)
    left_out = [n for n in campaign["notes"] if n.startswith("left out")]
    assert len(left_out) == 1 and "row " in left_out[0]
    # The left-out passage has no deck EI (its residual stayed unexplained): the trend stays
    # on the line EI of every passage, never a mixture.
    assert not any("deck's EI" in n for n in js["series"]["notes"]), js["series"]["notes"]


def test_the_series_trend_is_fitted_to_the_decks_ei_when_every_passage_has_it(tmp_path):
    """Five field passages without a second vehicle: each has its deck EI from the joint fit,
    so the trend is fitted to it (the note says so) and its EI_ref lies with the decks' EIs,
    not with the gauge lines' share-weighted ones."""
    import json

    from pipeline.app.series import run_series
    from tests.support.field import write_field_campaign

    site, manifest, passages = write_field_campaign(tmp_path / "campaign", (0, 1, 2, 3, 5))
    assert not any(fp.other_vehicle for fp in passages)
    out = tmp_path / "series.json"
    assert run_series(str(manifest), str(site), json_out=str(out), workers=1) == 0
    js = json.loads(out.read_text())
    assert any("deck's EI" in n for n in js["series"]["notes"]), js["series"]["notes"]
    deck = np.mean([p["deck_joint"][0]["EI"] for p in js["passages"]])
    line = np.mean([p["EI_joint"] for p in js["passages"]])
    ref = js["series"]["combined"]["EI_ref"]
    assert abs(ref - deck) < abs(ref - line), (ref, deck, line)
