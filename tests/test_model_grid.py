"""The diagnosis model on a decimated time grid (pipeline/loop/time_grid.py, docs/method.md
§7.2): on a 1 kHz record the loop reaches the same answer on its 48 Hz grid as on the full
record — the same effects (none on a clean passage), the same EI — including when the record
carries interference far above the model grid's Nyquist, which the anti-aliasing must keep out.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import pipeline.loop.time_grid as time_grid
from pipeline.core.config import parse_site
from pipeline.identify.record import identify_passage
from pipeline.loop.diagnose import diagnose
from pipeline.sim.scenario import simulate_site
from tests.support.scenarios import _opts, site_toml


def _diagnose_both(site, t, channels, monkeypatch):
    ident = identify_passage(site, t, channels)
    decimated = diagnose(site, t, channels, ident)
    with monkeypatch.context() as m:
        m.setattr(time_grid, "MODEL_RATE_RATIO", 1e12)  # q = 1: the record's own rate
        full = diagnose(site, t, channels, ident)
    return decimated, full


@pytest.mark.parametrize("hum_m", [0.0, 2e-4], ids=["clean", "180 Hz interference"])
def test_the_model_grid_gives_the_full_rate_answer(monkeypatch, hum_m):
    site = parse_site(site_toml(), "<grid>")
    rec = simulate_site(site, replace(_opts(1), rate_hz=1000.0))
    channels = {k: v + hum_m * np.sin(2 * np.pi * 180.0 * rec.t) for k, v in
                rec.channels.items()}
    dec, full = _diagnose_both(site, rec.t, channels, monkeypatch)
    assert full.passage.meta["model_rate_hz"] == pytest.approx(1000.0)
    assert dec.passage.meta["model_rate_hz"] < 60.0
    assert len(dec.passage.t) * 15 < len(full.passage.t)
    assert dec.effect_names == full.effect_names == ()
    # The loop's own fit of EI (its base model) on either grid: the two grids sample the
    # low-passed residual at different instants (so see partly different noise), hence the σ.
    a, b = dec.base, full.base
    assert abs(a.EI / b.EI - 1) < 1.5 * b.EI_std / b.EI
    assert a.residuals.nrms == pytest.approx(b.residuals.nrms, rel=0.2)
    print(f"\nmodel grid {dec.passage.meta['model_rate_hz']:.1f} Hz: fitted EI/EI(full rate) − 1 = "
          f"{a.EI / b.EI - 1:+.2e} (σ/EI {b.EI_std / b.EI:.2e}); nRMS {a.residuals.nrms:.3f} "
          f"against {b.residuals.nrms:.3f}")
