"""Issue #4 "Must show": each library effect injected by the simulator (the declared site does
not mention it) is found, and EI after the loop is right (≥ 20 seeds per effect); clean data
adds no effect (≥ 40 seeds)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.loop_table import run
from tests.support.scenarios import SCENARIOS

N_SEEDS = 20


@pytest.mark.parametrize("name", SCENARIOS)
def test_injected_effect_is_found_and_EI_corrected(name):
    out = [run(name, seed) for seed in range(N_SEEDS)]
    first = [o.chosen[0] if o.chosen else "" for o in out]
    hit = np.mean([f == name for f in first])
    err_b = np.array([abs(o.err_before) for o in out])
    err_a = np.array([abs(o.err_after) for o in out])
    std_a = np.array([o.std_after for o in out])
    ok = (err_a <= 0.01) | (err_a <= 2 * std_a)
    print(f"\n{name}: chosen first {hit:.0%}, exact {np.mean([o.chosen == (name,) for o in out]):.0%}"
          f"; |EI err| before mean {err_b.mean():.3%} after mean {err_a.mean():.3%} "
          f"(max {err_a.max():.3%}); within 1 % or 2σ: {ok.mean():.0%}; "
          f"ratio {err_b.mean() / err_a.mean():.1f}×; unexplained {sum(o.unexplained for o in out)}")
    assert hit >= 0.9, first
    assert ok.mean() >= 0.9, err_a
    if name == "time_lag":
        # A lag shifts the history but not W₀: the core's EI is already right, so there is
        # no 5× to show. What must hold: the loop does not make EI worse.
        assert err_a.mean() <= max(err_b.mean(), 0.002)
    else:
        assert err_b.mean() >= 5 * err_a.mean()


def test_clean_data_adds_no_effect():
    out = [run("clean", seed) for seed in range(40)]
    none = np.mean([o.chosen == () for o in out])
    unexplained = np.mean([o.unexplained for o in out])
    print(f"\nclean: no effect added in {none:.0%}, unexplained {unexplained:.0%}")
    assert none >= 0.95, [o.chosen for o in out]
    assert unexplained <= 0.05
    # No other vehicle was there: other_traffic needs evidence (its load at ≥ 3σ, no
    # parameter at a bound), so it is never fitted to noise.
    assert not any("other_traffic" in o.chosen for o in out), [o.chosen for o in out]


def test_gauge_line_shares_are_found_as_load_distribution():
    """Three sensors across the deck at midspan with shares 0.7–1.3 (not declared): the loop
    names load_distribution and EI is that of the line's mean share."""
    out = [run("load_distribution", seed) for seed in range(10)]
    print("\nload_distribution:", [(o.chosen, f"{o.err_after:+.3%}") for o in out])
    assert sum(o.chosen[:1] == ("load_distribution",) for o in out) >= 9, [o.chosen for o in out]
    assert all(abs(o.err_after) <= max(0.01, 2 * o.std_after) for o in out)
    assert not any(o.unexplained for o in out)


def test_rotational_restraint_at_its_bound_becomes_the_clamped_end_model():
    """A deck built into its abutments (k_r·L/EI in 2e3..2e4): k_r alone runs to where its σ
    exceeds it, so the strict acceptance refuses it and the clamped-end model (no parameter)
    is chosen, with an identified EI."""
    out = [run("clamped_ends", seed) for seed in range(5)]
    print("\nclamped_ends:", [(o.chosen, f"{o.err_after:+.2%}") for o in out])
    assert all(o.chosen[:1] == ("clamped_ends",) for o in out), [o.chosen for o in out]
    assert all("rotational_restraint" not in o.chosen for o in out)
    assert all(abs(o.err_after) <= max(0.01, 2 * o.std_after) for o in out)
    assert all(abs(o.err_before) > 1.0 for o in out)  # the pinned model is far off


def test_an_effect_accepted_in_a_pair_shows_its_own_delta_bic():
    """A drift on every sensor and a lag on one: neither alone removes 90 % of the excess χ²,
    the pair does. Each effect's ΔBIC is its own (what it adds beside the other one); the
    pair's ΔBIC is said beside it, not in its place."""
    from pipeline.core.site.config import parse_site
    from pipeline.identification.record import identify_passage
    from pipeline.loop.diagnose import diagnose, format_diagnosis
    from pipeline.loop.effects import library
    from pipeline.sim.scenario import SensorErrors, SimulationOptions, simulate_site
    from tests.support.scenarios import EI_TRUE, NOISE, RATE, site_toml

    site = parse_site(site_toml(), "site.toml")
    errs = {s: SensorErrors(noise_std=NOISE, drift=2.5e-5, lag=0.06 if s == "s2" else 0.0)
            for s in ("s1", "s2", "s3")}
    rec = simulate_site(site, SimulationOptions(EI=EI_TRUE, rate_hz=RATE, pre=5.0, seed=0,
                                                sensor_errors=errs))
    ident = identify_passage(site, rec.t, rec.channels)
    lib = [e for e in library() if e.name in ("baseline_drift", "time_lag")]
    d = diagnose(site, rec.t, rec.channels, ident, effects=lib)
    singles = {c.name: c for c in d.rounds[0]}
    (pair,) = d.rounds[1]
    assert pair.name == "baseline_drift+time_lag" and d.effect_names == ("baseline_drift",
                                                                         "time_lag")
    js = {e["name"]: e["criterion"] for e in d.to_json()["effects"]}
    for name, other in (("baseline_drift", "time_lag"), ("time_lag", "baseline_drift")):
        own = singles[other].fit.bic - d.final.bic
        assert js[name]["delta_bic"] == pytest.approx(own)
        assert js[name]["pair_delta_bic"] == pytest.approx(pair.delta_bic)
    assert js["baseline_drift"]["delta_bic"] != js["time_lag"]["delta_bic"]
    text = format_diagnosis(d)
    print("\n" + text)
    assert (f"effect time_lag (ΔBIC {js['time_lag']['delta_bic']:.1f}; accepted as a pair, "
            f"ΔBIC {pair.delta_bic:.1f})") in text
