"""A hammer series: three blows of a drop weight in one record, each identified on its own and
combined by inverse variance (pipeline/identification/pulse_series.py).

The record is the superposition of three simulated blows 16 s apart on a linear structure (the
simulator makes one pulse per record; superposition is exact for the linear beam), with the
noise of the single-pulse test in tests/test_structure_closed_forms.py added once.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import make_site

from pipeline.core.errors import DataError
from pipeline.identification.pulse_series import identify_pulse_series
from pipeline.sim.scenario import SimulationOptions, simulate_site

L = 20.0
EI_TRUE = 5.0e9
BLOWS = (1.0, 17.0, 33.0)  # s: each blow's vibration decays (≈ 10 s) before the next


def _site():
    return make_site([L], [{"id": "p", "x": 0.3 * L}, {"id": "m", "x": 0.5 * L}],
                     pulses=[{"id": "h", "x": 0.3 * L}], EI=EI_TRUE, mass=5000.0,
                     damping=0.02, elements_per_span=20)


def _record(site, seed: int, blows=BLOWS):
    """t and channels of the blows superposed, with 5 µm and 0.5 kN white noise."""
    base = SimulationOptions(rate_hz=500.0, pre=3.0, tail=blows[-1] - blows[0] + 12.0,
                             pulse_peak=1e5, pulse_duration=0.04, seed=seed)
    recs = [simulate_site(site, replace(base, pulse_time=tp)) for tp in blows]
    n = min(len(r.t) for r in recs)
    rng = np.random.default_rng(seed)
    channels = {}
    for name in recs[0].channels:
        clean = sum(r.channels[name][:n] for r in recs)
        std = 500.0 if name.startswith("F:") else 5e-6
        channels[name] = clean + std * rng.standard_normal(n)
    return recs[0].t[:n], channels


def test_three_blows_identified_and_combined():
    site = _site()
    errs, sds, chi2 = [], [], []
    for seed in range(12):
        t, ch = _record(site, seed)
        s = identify_pulse_series(site, t, ch)
        assert len(s.pulses) == 3 and s.dof == 2
        assert s.pulse_times == pytest.approx(list(BLOWS), abs=0.05)
        for p in s.pulses:
            assert not p.window.timed_out
        # Inverse-variance combination: σ below every single blow's.
        assert s.EI_std < min(p.EI_std for p in s.pulses)
        w = np.array([1 / p.EI_std**2 for p in s.pulses])
        assert s.EI == pytest.approx(np.sum(w * [p.EI for p in s.pulses]) / w.sum(), rel=1e-12)
        errs.append(s.EI / EI_TRUE - 1)
        sds.append(s.EI_std / EI_TRUE)
        chi2.append(s.chi2)
    errs, sds = np.array(errs), np.array(sds)
    # Three blows: σ ≈ 1/√3 of one blow's (≤ 2 % for one, tests/test_structure_closed_forms.py).
    assert np.mean(sds) < 0.015
    assert np.mean(np.abs(errs / sds) <= 2) >= 10 / 12
    assert 0.5 < np.mean(chi2) / 2 < 2.0  # the blows agree within their σ


def test_a_blow_too_soon_after_the_last_is_refused_by_name():
    """The structure must be at rest before each blow: a blow 3 s after the last leaves no room
    for its quiet data (pre_window + 1 s), a one-line error naming the blows' times."""
    site = _site()
    t, ch = _record(site, 0, blows=(1.0, 17.0, 20.0))
    with pytest.raises(DataError, match=r"blows at 1.0\d+, 17.0\d+, 20.0\d+ s; each needs 5 s"):
        identify_pulse_series(site, t, ch)
