"""The loop's exactness shortcuts against the plain computation (forward model and effects)."""

from __future__ import annotations

import numpy as np
import scipy.sparse

from pipeline.core.site.config import parse_site
from pipeline.identification.record import identify_passage
from pipeline.loop.effects import _accelerated, library
from pipeline.loop.forward import ForwardModel
from pipeline.sim.scenario import simulate_site
from pipeline.sim.tracks import AxleTrack
from pipeline.structure.beam import hermite_shape, path_response
from tests.support.scenarios import _opts, site_toml


def _passage() -> ForwardModel:
    site = parse_site(site_toml(spans=(20.0, 24.0), sensors=(8.0, 30.0)), "<exact>")
    rec = simulate_site(site, _opts(2))
    ident = identify_passage(site, rec.t, rec.channels)
    return ForwardModel.build(site, rec.t, rec.channels, ident)


def test_track_operator_built_on_the_beam_only_is_the_plain_operator():
    p = _passage()
    for tr in p.tracks + [AxleTrack("x", "x", 9.0 * (p.t - p.t[0]) - 30.0, p.tracks[0].P, 0.8)]:
        dofs, N = hermite_shape(p.beam, tr.s)  # every sample, off the beam included
        load = tr.eta * np.broadcast_to(tr.P, tr.s.shape)
        rows = np.repeat(np.arange(len(p.t)), 4)
        plain = scipy.sparse.csr_matrix(((N * load[:, None]).ravel(), (rows, dofs.ravel())),
                                        shape=(len(p.t), p.beam.n_dof))
        assert (p.operator(tr) != plain).nnz == 0


def test_load_paths_an_effect_derives_are_the_plain_ones_made_once():
    p = _passage()
    lib = {e.name: e for e in library()}
    sp, ot = lib["speed_profile"], lib["other_traffic"]
    veh = p.site.vehicles[0]

    def apply(effect, values):
        st = p.base_state(p.EI0)
        effect.apply(p, st, np.asarray(values, float))
        return st.tracks

    for dv, acc in ((0.4, -1.2), (-0.3, 0.5)):
        first, again = apply(sp, [dv, acc]), apply(sp, [dv, acc])
        s = _accelerated(p.t - veh.entry_time, veh.speed + dv, acc, sp.v_min)
        for a, b, base in zip(first, again, p.tracks):
            assert a.s is b.s  # the same array: the model's caches hold arrays by identity
            assert np.array_equal(a.s, s - base.offset) and a.P is base.P
    for te, v, P in ((1.0, 12.0, 2e4), (1.5, 12.0, 2e4)):
        first, again = apply(ot, [te, v, P])[-1], apply(ot, [te, v, P])[-1]
        assert first is again
        assert np.array_equal(first.s, v * (p.t - te)) and np.all(first.P == P)
    assert apply(ot, [1.0, 12.0, 2e4])[-1].s is not apply(ot, [1.5, 12.0, 2e4])[-1].s


def test_moved_tracks_gathered_along_their_path_are_the_operator_products():
    """A moved track is read by path_response, not by an operator: the same numbers."""
    p = _passage()
    X = np.random.default_rng(4).standard_normal((p.beam.n_dof, 5))
    moved = AxleTrack("x", "x", 9.0 * (p.t - p.t[0]) - 30.0, 1e4 * (1 + 0.1 * np.sin(p.t)), 0.8)
    for tr in p.tracks + [moved]:
        plain = p.operator(tr) @ X
        got = path_response(p.beam, tr.s, tr.eta * np.broadcast_to(tr.P, tr.s.shape), X)
        np.testing.assert_allclose(got, plain, rtol=1e-12, atol=1e-12 * np.abs(plain).max())
    both = p._along_tracks(p.tracks + [moved], X)
    plain = sum(p.operator(tr) @ X for tr in p.tracks + [moved])
    np.testing.assert_allclose(both, plain, rtol=1e-12, atol=1e-12 * np.abs(plain).max())

