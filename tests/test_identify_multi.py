"""FE multi-parameter identification (seed §5, eq. 29).

The truth is simulated on a site whose spans carry different EI ([[structure.segments]], one per
span); the identification runs on the design site (uniform EI, no segments) asking for
``EI_span``. Requests the sensors cannot answer are refused with an IdentifiabilityError that
names the parameters: too few equations, and an exact confounding (EI with the lateral factor η:
every prediction depends on η/EI only) however many sensors there are.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_site, vehicle

from pipeline.core.errors import IdentifiabilityError
from pipeline.identification.estimate import (
    Parameter,
    apply_parameters,
    fit_parameters,
    log_jacobian,
    predict_integrals,
)
from pipeline.identification.record import identify_passage
from pipeline.sim.scenario import SensorErrors, SimulationOptions, simulate_site
from pipeline.structure.beam import Support, build_beam, consistent_load, uniform_load
from pipeline.structure.influence import SensorSpec
from pipeline.structure.site_model import site_beam

EI_DESIGN, MASS = 5.0e8, 3.0e4
SPANS = [8.0, 10.0, 8.0]
TRUE = [4.5e8, 5.0e8, 6.0e8]
SENSORS = [{"id": "a", "x": 4.0}, {"id": "b", "x": 13.0}, {"id": "c", "x": 22.0}]
TRUCK = [vehicle("T", 10.0, 0.5, [(1.0e5, 0.0), (1.5e5, 3.0)])]


def _truth_site():
    ends = np.concatenate([[0.0], np.cumsum(SPANS)])
    segments = [{"x_start": float(a), "x_end": float(b), "EI": ei}
                for a, b, ei in zip(ends[:-1], ends[1:], TRUE)]
    return make_site(SPANS, SENSORS, TRUCK, EI=EI_DESIGN, mass=MASS, damping=0.03,
                     segments=segments, elements_per_span=10)


@pytest.fixture(scope="module")
def record():
    site = _truth_site()
    # The simulator takes per-span EI from the segments (scaled by EI/EI_design, here 1).
    assert sorted(set(site_beam(site, EI_DESIGN).EI)) == TRUE
    return simulate_site(site, SimulationOptions(rate_hz=100.0, pre=3.0))


def _design(sensors=SENSORS, params=("EI_span",)):
    return make_site(SPANS, list(sensors), TRUCK, EI=EI_DESIGN, mass=MASS, damping=0.03,
                     elements_per_span=10, identify={"parameters": list(params)})


def test_per_span_ei_from_three_sensors(record):
    res = identify_passage(_design(), record.t, record.channels)
    assert "FE least squares" in res.method
    for i, ei in enumerate(TRUE):
        value, _, unit = res.params[f"EI_span{i + 1}"]
        assert abs(value / ei - 1) < 0.01, (i, value / ei - 1)
        assert unit == "N m^2"
    # A single EI cannot explain the three sensors: each sensor alone sees another stiffness.
    single = identify_passage(_design(params=("EI",)), record.t, record.channels)
    per_sensor = np.array([s.EI for s in single.per_sensor])
    assert per_sensor.max() / per_sensor.min() > 1.1


def test_per_span_ei_with_noise_reports_covariance(record):
    site = _truth_site()
    errs = SensorErrors(noise_std=2.0e-5)
    rec = simulate_site(site, SimulationOptions(rate_hz=100.0, pre=5.0, seed=4,
                                                sensor_errors={s: errs for s in "abc"}))
    res = identify_passage(_design(), rec.t, rec.channels)
    for i, ei in enumerate(TRUE):
        value, std, _ = res.params[f"EI_span{i + 1}"]
        assert 0 < std < 0.1 * ei
        assert abs(value - ei) < 4 * std, (i, value, std)


@pytest.mark.parametrize("sensors, params, names", [
    (SENSORS[:1], ("EI_span",), ("EI_span1", "EI_span2", "EI_span3")),
    (SENSORS[:2], ("EI_span",), ("EI_span1", "EI_span2", "EI_span3")),
    (SENSORS[:1], ("EI", "eta"), ("EI", "eta")),
])
def test_too_few_sensors_refused(record, sensors, params, names):
    with pytest.raises(IdentifiabilityError) as exc:
        identify_passage(_design(sensors, params), record.t, record.channels)
    msg = str(exc.value)
    for n in names:
        assert n in msg
    assert "add sensors" in msg


def test_ei_and_lateral_factor_confounded_refused(record):
    # Three sensors give three equations, but W = η·A/EI at every sensor: only η/EI is seen.
    with pytest.raises(IdentifiabilityError) as exc:
        identify_passage(_design(SENSORS, ("EI", "eta")), record.t, record.channels)
    msg = str(exc.value)
    assert "EI" in msg and "eta" in msg and "not identifiable" in msg


def test_two_parameters_from_proportional_passages_refused():
    # One sensor, two passages of the same load shape (R0 of the second = 2 × the first): two
    # equations, but proportional rows, so EI and the bearing spring cannot be separated.
    beam = build_beam([10.0], 1.0e9, 1.0, [Support(0.0, 5.0e7), Support(10.0)],
                      elements_per_span=10, points=[5.0])
    sensors = [SensorSpec("m", 5.0)]
    params = [Parameter("EI", "EI_group", 1.0e9, elements=tuple(range(10))),
              Parameter("k_v:0", "k_v", 5.0e7, index=0, unit="N/m")]
    R0 = np.stack([uniform_load(beam), 2.0 * uniform_load(beam)], axis=1)
    W = np.array([[1.0e-3, 2.0e-3]])
    with pytest.raises(IdentifiabilityError) as exc:
        fit_parameters(beam, sensors, params, R0, np.zeros((1, 2)), W, np.full((1, 2), 1e-6))
    assert "EI" in str(exc.value) and "k_v:0" in str(exc.value)


def test_exact_jacobian_matches_finite_differences():
    supports = [Support(0.0, None, 2.0e9), Support(8.0, 3.0e7), Support(18.0),
                Support(26.0, 5.0e7, 1.0e9)]
    beam = build_beam(SPANS, EI_DESIGN, MASS, supports, elements_per_span=6,
                      points=[4.0, 8.0, 13.0, 22.0])
    sensors = [SensorSpec("a", 4.0), SensorSpec("e", 13.0, "strain", 0.4),
               SensorSpec("p", 8.0, "strain", -0.3), SensorSpec("c", 22.0)]
    mid = 0.5 * (beam.nodes[:-1] + beam.nodes[1:])
    groups = [tuple(int(i) for i in np.nonzero((mid > a) & (mid < b))[0])
              for a, b in ((0, 8), (8, 18), (18, 26))]
    params = [Parameter(f"EI_span{i + 1}", "EI_group", EI_DESIGN, elements=g)
              for i, g in enumerate(groups)]
    params += [Parameter("k_v:1", "k_v", 3.0e7, index=1),
               Parameter("k_r:3", "k_r", 1.0e9, index=3), Parameter("eta", "eta", 0.9)]
    s = np.linspace(0.0, 26.0, 300)
    R0 = np.stack([consistent_load(beam, s, 0.01 * (1 + k)) for k in range(2)], axis=1)
    corr = np.random.default_rng(1).normal(0, 1e-3, (len(sensors), 2))
    vals = np.array([p.value for p in params]) * np.array([0.9, 1.1, 1.2, 0.7, 1.5, 1.0])
    J = log_jacobian(beam, sensors, params, vals, R0, corr)

    def pred(x):
        b, eta = apply_parameters(beam, params, np.exp(x))
        return (eta * predict_integrals(b, sensors, R0, corr)).ravel()

    x = np.log(vals)
    h = 1e-5
    J_fd = np.stack([(pred(x + h * e) - pred(x - h * e)) / (2 * h) for e in np.eye(len(x))],
                    axis=1)
    assert np.max(np.abs(J - J_fd)) / np.max(np.abs(J)) < 1e-6
