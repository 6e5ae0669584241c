"""The read path of the forward model (pipeline/loop/readout.py) against the plain computation:
the same residual to rounding, for every kind of model state the library makes."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.site.config import parse_site
from pipeline.identification.record import identify_passage
from pipeline.loop.effects import library
from pipeline.loop.forward import ForwardModel, lowpass_sos
from pipeline.loop.readout import ROW_CHUNK, delayed, gradient_matrix, time_gradient
from pipeline.loop.start_grid import grid_columns
from pipeline.loop.zero_phase import filtfilt, filtfilt_rows
from pipeline.sim.scenario import simulate_site
from tests.support.field import field_passage
from tests.support.scenarios import _opts, site_toml


@pytest.mark.parametrize("n, f_c", [(40, 5.0), (301, 1.0), (2000, 0.8)])
def test_rows_of_the_zero_phase_filter_are_its_matrix(n, f_c):
    sos = lowpass_sos(f_c, 100.0)
    idx = np.arange(2, n - 2, 7)
    x = np.random.default_rng(n).standard_normal((n, 3))
    ref = filtfilt(sos, x)[idx]
    got = filtfilt_rows(sos, n, idx) @ x
    assert np.abs(got - ref).max() < 1e-12 * np.abs(ref).max()


def test_gradient_matrix_is_the_time_gradient():
    x = np.random.default_rng(1).standard_normal((50, 2))
    np.testing.assert_allclose(gradient_matrix(50, 0.01) @ x, time_gradient(x, 0.01),
                               rtol=1e-12, atol=1e-12)


def test_delayed_is_linear_interpolation_of_the_record_zero_outside_it():
    """Lags of any size and sign, whole samples and fractions, beyond the record's length:
    numpy.interp of the record with a zero sample added at each end."""
    rng = np.random.default_rng(4)
    for _ in range(2000):
        n = int(rng.integers(1, 60))
        dx = float(rng.uniform(1e-3, 0.1))
        x = rng.standard_normal(n)
        q = int(rng.integers(-n - 3, n + 3)) if rng.random() < 0.3 else rng.uniform(-1.5, 1.5) * n
        lag = q * dx
        pos = np.arange(n) - lag / dx  # each sample's time t − lag, in samples
        ref = np.interp(pos, np.arange(-1, n + 1), np.concatenate([[0.0], x, [0.0]]),
                        left=0.0, right=0.0)
        np.testing.assert_allclose(delayed(x, lag, dx), ref, rtol=0, atol=1e-12)


def test_full_rate_parts_rescaled_from_another_EI_are_the_computed_ones():
    """Rigid or clamped supports: the parts scale as EI⁻¹, EI⁻², EI^(−3/2); with a spring they
    are computed anew."""
    for p in _passages():
        lib = {e.name: e for e in library()}
        ref = p.base_state(0.9 * p.EI0)
        clamped = p.base_state(0.9 * p.EI0)
        lib["clamped_ends"].apply(p, clamped, np.zeros(0))
        sprung = p.base_state(0.9 * p.EI0)
        lib["rotational_restraint"].apply(p, sprung, np.array(
            [q.init for q in lib["rotational_restraint"].params(p)]))
        for st in (ref, clamped, sprung):
            p._structural_parts(st)  # the reference
            st.EI = 1.17 * p.EI0
            got = p._structural_parts(st)
            exact = p._compute_structural_parts(st)
            for g, e in zip(got, exact):
                np.testing.assert_allclose(g, e, rtol=0, atol=1e-9 * np.abs(e).max())
            assert any(k[0] == "scaled" for k in p._parts) and np.abs(exact[2]).max() > 0


def _states(p: ForwardModel):
    """The passage's base state and, for each identifiable effect, a state with it applied
    away from its initial values (lags included: those must take the full-rate path)."""
    yield "base", p.base_state(1.03 * p.EI0)
    for e in library():
        if not e.identifiable(p)[0]:
            continue
        st = p.base_state(1.03 * p.EI0)
        vals = [q.init * 1.3 if q.log else q.init + 0.37 * q.scale for q in e.params(p)]
        e.apply(p, st, np.array(vals))
        yield e.name, st
    lib = {e.name: e for e in library()}
    # Moved tracks on the beam at the record's ends: a vehicle slowing to walking pace stays on
    # it to the end; an undeclared one is on it from the start.
    st = p.base_state(p.EI0)
    lib["speed_profile"].apply(p, st, np.tile([-0.5 * p.site.vehicles[0].speed, -6.0],
                                              len(p.site.vehicles)))
    yield "speed_profile", st
    st = p.base_state(p.EI0)
    lib["other_traffic"].apply(p, st, np.array([p.t[0] - 0.3, 12.0, 3e4]))
    yield "other_traffic", st
    # Lags of either sign, beyond a sample's, with a moved track on the beam at the record's
    # end and an undeclared vehicle on it from the start: the lagged range reaches both ends.
    lagged = lib["time_lag"].params(p)
    st = p.base_state(p.EI0)
    lib["speed_profile"].apply(p, st, np.tile([-0.5 * p.site.vehicles[0].speed, -6.0],
                                              len(p.site.vehicles)))
    lib["other_traffic"].apply(p, st, np.array([p.t[0] - 0.3, 12.0, 3e4]))
    lib["time_lag"].apply(p, st, np.linspace(-0.031, 0.047, len(lagged)))
    yield "time_lag", st


def _passages():
    fp = field_passage(3)  # strain gauges: the clamped-end-moment correction is read too
    site = parse_site(site_toml(spans=(20.0, 24.0), sensors=(8.0, 30.0)), "<readout>")
    rec = simulate_site(site, _opts(2))
    for declared, t, channels in ((fp.declared, fp.t, fp.channels),
                                  (site, rec.t, rec.channels)):
        ident = identify_passage(declared, t, channels)
        yield ForwardModel.build(declared, t, channels, ident)


def test_read_residual_is_the_full_rate_residual_for_every_effect():
    seen = set()
    passages = list(_passages())
    assert max(p.n_td for p in passages) > ROW_CHUNK  # T built over several filter passes
    for p in passages:
        for name, st in _states(p):
            plain = p.residual_from_prediction(p.predict(st), st.drift_free)
            got = p.residual_vector(st)
            assert got.shape == plain.shape
            # σ units: rounding of sums in another order, and of K's factor at another EI
            # where the plain prediction is rescaled from one (1e-8 on these W₀ rows), far
            # below any decision's scale
            assert np.abs(got - plain).max() < 1e-7, name
            seen.add((name, p._readout.covers(st)))
    # The read path did the work for every state but those with a lag.
    assert ("rotational_restraint", True) in seen and ("load_distribution", True) in seen
    assert ("speed_profile", True) in seen and ("other_traffic", True) in seen
    assert ("time_lag", False) in seen


def test_cached_columns_follow_one_lag_and_the_shares():
    """The full-rate read keeps a column per (sensor, lag): a step in one lag or in a share, as
    a finite-difference Jacobian takes, must read what the plain computation gives."""
    fp = field_passage(3)
    ident = identify_passage(fp.declared, fp.t, fp.channels)
    p = ForwardModel.build(fp.declared, fp.t, fp.channels, ident)
    lib = {e.name: e for e in library()}
    st = p.base_state(p.EI0)
    lib["time_lag"].apply(p, st, np.full(p.n_sensors, 0.004))
    p.residual_vector(st)
    for step in range(3):
        st.lag = st.lag.copy()
        st.lag[step] += 1e-3
        st.share = np.linspace(0.9, 1.1, p.n_sensors) * (1 + 0.01 * step)
        plain = p.residual_from_prediction(p.predict(st), st.drift_free)
        assert np.abs(p.residual_vector(st) - plain).max() < 1e-7


def test_lagged_reads_kept_per_shift_follow_EI_the_lags_and_a_spring():
    """A lag fit's path: one EI (the prediction's shifts filtered), a second EI (the parts'
    shifts filtered and rescaled from then on), lags within and across sample intervals, and a
    spring (no scaling with EI): each read is what the plain computation gives."""
    lib = {e.name: e for e in library()}
    for p in _passages():
        n_lag = len(lib["time_lag"].params(p))
        steps = [(1.00, 0.3), (1.05, 0.3), (1.05, 0.3 + 1e-6), (0.97, 1.7), (0.97, -2.2),
                 (1.00, 0.3)]
        for spring in (False, True):
            for f_EI, lag_samples in steps:
                st = p.base_state(f_EI * p.EI0)
                if spring:
                    lib["rotational_restraint"].apply(p, st, np.array(
                        [q.init for q in lib["rotational_restraint"].params(p)]))
                lags = lag_samples * p.dt * np.linspace(0.5, 1.5, n_lag)
                lib["time_lag"].apply(p, st, lags)
                plain = p.residual_from_prediction(p.predict(st), st.drift_free)
                assert np.abs(p.residual_vector(st) - plain).max() < 1e-7, (spring, f_EI)
        entries = [e for _, e in p.readout._shifts.values()]
        assert any(e["parts"] for e in entries) and any(e["totals"] for e in entries)


def test_a_readout_that_does_not_pay_reads_every_state_at_full_rate():
    p = next(_passages())
    p.readout.usable = False  # as for a residual grid nearly as fine as the record
    for name, st in _states(p):
        assert not p.readout.covers(st)
        plain = p.residual_from_prediction(p.predict(st), st.drift_free)
        assert np.abs(p.residual_vector(st) - plain).max() < 1e-7, name
    assert p.readout._Tt is None  # T never built


def test_other_traffic_start_grid_read_by_T_is_the_filtered_one():
    p = next(_passages())
    U, _, _ = p.fields(p.base_state(p.EI0))
    nodes = [(p.t[0] - 0.5, 10.0), (p.window.start, 15.0), (p.window.start + 0.2, 28.0),
             (p.t[-1] + 1.0, 6.0)]  # the last never reaches the beam
    read = grid_columns(p, nodes, U)
    p.readout.usable = False
    plain = grid_columns(p, nodes, U)
    assert np.abs(read).max() > 0 and not np.any(read[:, -1])
    np.testing.assert_allclose(read, plain, rtol=0, atol=1e-10 * np.abs(plain).max())



def test_moved_tracks_read_on_a_coarse_grid_match_every_sample():
    """At 1 kHz a moved track (speed_profile, other_traffic) is computed on every m-th sample
    (m = 9 here) and read through T folded with the cubic interpolation: against every sample,
    0.0007 and 0.0012 σ apart on the W₀ rows, 0.028 and 0.013 σ on the time rows (bounded
    here at 0.005 and 0.05 σ); the start grid's columns 2·10⁻⁵ of their size apart (5·10⁻⁵
    for a node cut by the record's end). Moved tracks on the beam at the record's ends are read
    at every sample: no difference."""
    from pipeline.sim.scenario import SimulationOptions

    site = parse_site(site_toml(spans=(20.0, 24.0), sensors=(8.0, 30.0)), "<coarse>")
    rec = simulate_site(site, SimulationOptions(rate_hz=1000.0, pre=3.0, tail=6.0,
                                                noise_std=2e-5, seed=5))
    ident = identify_passage(site, rec.t, rec.channels)
    p = ForwardModel.build(site, rec.t, rec.channels, ident)
    ro = p.readout
    m = ro.coarse_step
    assert m >= 5 and ro.usable
    worst = {}
    for name, st in _states(p):
        if not any(not ro.own(tr) for tr in st.tracks) or np.any(st.lag):
            continue  # a lagged state reads its moved tracks at every sample
        ro._structures.clear()
        ro.coarse_step = 1
        exact = p.residual_vector(st)
        ro._structures.clear()
        ro.coarse_step = m
        got = p.residual_vector(st)
        d = np.abs(got - exact)
        w0, td = d[:p.n_sensors].max(), d[p.n_sensors:].max()
        worst[name] = max(worst.get(name, 0.0), td)
        assert w0 < 5e-3 and td < 0.05, (name, w0, td)
    assert set(worst) == {"speed_profile", "other_traffic"}
    assert ro._coarse is not None  # the folded matrices were used
    U, _, _ = p.fields(p.base_state(p.EI0))
    # a shift, off the grid, cut by the record's start, cut by its end (a shift and off it):
    # the cut ones too are read on the coarse grid, through coarse samples beyond the ends
    nodes = [(p.window.start - 0.4, 10.0), (p.window.start + 0.2, 15.0),
             (p.window.start + 0.2013, 15.0), (p.t[0] - 0.5, 20.0), (p.t[-1] - 1.0, 20.0),
             (p.t[-1] - 0.7003, 20.0)]
    coarse = grid_columns(p, nodes, U)
    ro.coarse_step = 1
    exact = grid_columns(p, nodes, U)
    assert np.all(np.abs(exact).max(axis=0) > 0)  # every node reaches the beam
    np.testing.assert_allclose(coarse, exact, rtol=0, atol=1e-3 * np.abs(exact).max())


def test_the_start_grid_finds_the_samples_on_the_beam_as_the_comparison_does():
    from pipeline.loop.start_grid import _on_beam

    rng = np.random.default_rng(0)
    for _ in range(500):
        n = int(rng.integers(2, 500))
        dt = float(rng.choice([1e-3, 1 / 512, 0.01]))
        t = rng.uniform(-5, 5) + np.arange(n) * dt
        v, te = rng.uniform(3, 40), rng.uniform(t[0] - 3, t[-1] + 1)
        ends = np.array([0.0, rng.uniform(5, 70)])
        s = v * (t - te)
        np.testing.assert_array_equal(_on_beam(t, v, te, ends),
                                      np.nonzero((s >= ends[0]) & (s <= ends[1]))[0])


def test_a_model_and_its_readout_are_freed_without_the_cyclic_collector():
    """A long record's model holds T and the folded matrices (tens of MB): dropping the last
    reference must free it at once, not at the collector's next full pass."""
    import gc
    import weakref

    p = next(_passages())
    p.residual_vector(p.base_state(p.EI0))
    assert p.readout._Tt is not None
    model = weakref.ref(p)
    gc.disable()
    try:
        del p
        assert model() is None
    finally:
        gc.enable()


def test_a_model_pickles_and_copies_without_its_readout_and_reads_the_same():
    """The campaign sends each passage's model to its joint fit pickled; the readout (a weak
    reference back, and a cache) is made again on the other side."""
    import copy
    import pickle

    p = next(_passages())
    st = p.base_state(1.02 * p.EI0)
    want = p.residual_vector(st)
    for other in (pickle.loads(pickle.dumps(p)), copy.copy(p), copy.deepcopy(p)):
        assert other._readout is None
        np.testing.assert_allclose(other.residual_vector(other.base_state(1.02 * p.EI0)), want,
                                   rtol=0, atol=1e-9)
        assert other.readout.p.t is other.t  # its own readout, on its own model


def test_lagged_states_of_new_structures_read_from_the_fields_are_the_plain_ones():
    """A fit of springs or a weakened segment makes a new structure at every evaluation: with a
    lag (time_lag, the entry time) such a state is read from the fields through T's columns
    shifted by whole samples, T S_k O. Lags of both signs, within and across samples (up to
    7 samples), on both passages (the strain gauges' end-moment term included): each read as
    the plain computation gives it, and through that path."""
    lib = {e.name: e for e in library()}
    for p in _passages():
        n_lag = len(lib["time_lag"].params(p))
        for name in ("support_springs", "rotational_restraint", "stiffness_loss"):
            for f_EI, lag_samples in ((1.0, 0.4), (1.02, 0.4 + 1e-6), (0.98, -3.6), (1.0, 7.2)):
                st = p.base_state(f_EI * p.EI0)
                vals = [q.init * 1.3 if q.log else q.init + 0.37 * q.scale
                        for q in lib[name].params(p)]
                lib[name].apply(p, st, np.array(vals))
                lib["time_lag"].apply(p, st, lag_samples * p.dt * np.linspace(0.5, 1.5, n_lag))
                assert p.readout._lag_from_fields(st), name
                plain = p.residual_from_prediction(p.predict(st), st.drift_free)
                assert np.abs(p.residual_vector(st) - plain).max() < 1e-7, (name, lag_samples)
        assert p.readout._shifted_tracks
