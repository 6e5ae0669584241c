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
