"""The static substitute on dynamic simulations, noise-free.

A covering design instead of the full product: the first nine cases are an L9(3⁴) orthogonal
array over damping {0, 2 %, 5 %} × speed {1, 10, 30 m/s} × axles {1, 2, 3} × spans {1, 3, 5}
(every pair of levels of any two factors occurs once), plus three two-span cases. Each identified
EI must be within 0.1 % of the true EI, although the dynamic part of the response is large.

Zero damping: the response never decays, so the decay search times out at the end of the record.
The window then ends at the record's end and its last ``hold_periods`` fundamental periods are
averaged, which cancels the fundamental's truncation oscillation; the higher modes' share
(∝ 1/ωₙ² and averaged over several of their periods) is what remains.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_site, vehicle

from pipeline.core.errors import DataError
from pipeline.identification.integrals import Window
from pipeline.identification.record import identify_passage
from pipeline.sim.scenario import SimulationOptions, simulate_site

EI_TRUE, MASS = 5.0e8, 3.0e4
AXLES = [(1.0e5, 0.0), (1.5e5, 3.2), (1.2e5, 4.5)]
SPANS = {1: [10.0], 2: [8.0, 10.0], 3: [8.0, 10.0, 8.0], 5: [6.0, 8.0, 9.0, 8.0, 6.0]}

L9 = [(0, 0, 0, 0), (0, 1, 1, 1), (0, 2, 2, 2), (1, 0, 1, 2), (1, 1, 2, 0), (1, 2, 0, 1),
      (2, 0, 2, 1), (2, 1, 0, 2), (2, 2, 1, 0)]
DAMPING, SPEED, N_AXLES, N_SPANS = (0.0, 0.02, 0.05), (1.0, 10.0, 30.0), (1, 2, 3), (1, 3, 5)
CASES = [(DAMPING[a], SPEED[b], N_AXLES[c], N_SPANS[d]) for a, b, c, d in L9] + [
    (0.0, 30.0, 3, 2), (0.02, 1.0, 1, 2), (0.05, 10.0, 2, 2)]


def _sensors(spans: list[float]) -> list[dict]:
    """A displacement sensor in every span (off midspan), a strain gauge over the first pier."""
    ends = np.concatenate([[0.0], np.cumsum(spans)])
    out = [{"id": f"w{i}", "x": round(float(ends[i] + 0.45 * spans[i]), 6)}
           for i in range(len(spans))]
    if len(spans) > 1:
        out.append({"id": "e1", "x": float(ends[1]), "quantity": "strain", "z": 0.5})
    else:
        out.append({"id": "e1", "x": 0.3 * spans[0], "quantity": "strain", "z": 0.5})
    return out


@pytest.mark.parametrize("damping, speed, n_axles, n_spans", CASES)
def test_noise_free_identification_within_0p1_percent(damping, speed, n_axles, n_spans):
    spans = SPANS[n_spans]
    site = make_site(spans, _sensors(spans),
                     [vehicle("T", speed, 0.5, AXLES[:n_axles], lateral_factor=0.8)],
                     EI=EI_TRUE, mass=MASS, damping=damping, elements_per_span=8)
    # 200 Hz at 30 m/s keeps the trapezoidal quadrature of the measured response (the load
    # integral is exact for a declared speed) well inside the tolerance.
    rate = 200.0 if speed >= 30 else 100.0
    rec = simulate_site(site, SimulationOptions(rate_hz=rate, pre=3.0, damping_ratio=damping))
    res = identify_passage(site, rec.t, rec.channels)

    assert abs(res.EI / EI_TRUE - 1) <= 1e-3, (res.EI / EI_TRUE - 1, res.window)
    for sr in res.per_sensor:
        assert abs(sr.EI / EI_TRUE - 1) <= 1e-3, (sr.id, sr.EI / EI_TRUE - 1)

    # The test is not a static one: at speed the dynamic part is a large share of the response.
    dyn = max(np.max(np.abs(rec.response.values[s.id] - rec.response.quasi_static[s.id]))
              / np.max(np.abs(rec.response.quasi_static[s.id])) for s in site.sensors)
    if speed >= 10:
        assert dyn > 0.05, dyn
    if damping == 0.0:
        # Undamped: the decay search times out and says so; the tail averaged is whole
        # fundamental periods (hold_periods of them).
        assert res.window.timed_out
        assert any("did not decay" in n for n in res.notes)
        assert res.window.end == pytest.approx(rec.t[-1])
        assert res.window.tail == pytest.approx(site.identify.hold_periods / res.f1_hz,
                                                abs=2.0 / rate)


@pytest.mark.parametrize("spans", [[10.0], [8.0, 10.0]])
def test_a_vehicle_leaving_in_the_averaged_tail_is_integrated_on_the_samples(spans):
    """A declared-speed vehicle that leaves 20–200 ms into the averaged tail (as when the decay
    hold starts while the last axle is near the end support) is not refused: its load is
    integrated with the tail's weights, as the response is, within 0.1 %. One still on the
    structure at the window's end is refused, naming the vehicle."""
    site = make_site(spans, _sensors(spans),
                     [vehicle("T", 10.0, 0.5, AXLES[:2], lateral_factor=0.8)],
                     EI=EI_TRUE, mass=MASS, damping=0.05, elements_per_span=8)
    rec = simulate_site(site, SimulationOptions(rate_hz=200.0, pre=3.0, damping_ratio=0.05))
    w = identify_passage(site, rec.t, rec.channels).window
    v = site.vehicles[0]
    t_out = v.entry_time + (sum(spans) + v.length) / v.speed
    for into in (0.02, 0.06, 0.2):
        res = identify_passage(site, rec.t, rec.channels,
                               window=Window(w.start, w.end, w.end - t_out + into))
        assert abs(res.EI / EI_TRUE - 1) <= 1e-3, (into, res.EI / EI_TRUE - 1)
        assert any("in the averaged tail" in n for n in res.notes), res.notes
    with pytest.raises(DataError, match="vehicle T"):
        identify_passage(site, rec.t, rec.channels, window=Window(w.start, t_out - 0.1, 0.5))
