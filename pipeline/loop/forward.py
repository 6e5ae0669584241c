"""Forward model of one passage for closing the loop (docs/method.md §7.1).

Given parameters (EI and the parameters of the effects in the model) the model predicts, at every
response sensor i and every sample t, the reading

    r_i(t) = Σ_k η_k P_k(t) g_i(s_k(t); θ)                  quasi-static (influence lines)
             − [Qᵀ K⁻¹ M q̈_qs(t)]_i                           first-order inertia correction
             − Σ_n ψ_in (2ζ/ω_n³) ṗ_n(t)                      first-order damping correction
             + a_i + b_i (t − t_start)                        baseline (effect baseline_drift)

evaluated at t − τ_i (effect time_lag). q_qs = K⁻¹ f(t) is the quasi-static nodal field,
ψ_in the reading of mode n and p_n = φ_nᵀ f the modal load. Both corrections follow from
M q̈ + C q̇ + K q = f expanded about q_qs to first order in (load frequency / f₁)²; they make the
prediction comparable with the measurement below f₁. The passage integral of the prediction,
Σ c_j r_i(t_j) with the identification's window weights c_j, is the predicted W₀ (= Qᵀ K⁻¹ R₀ of
the core, since the corrections integrate to zero over a passage that starts and ends at rest).

Everything that does not depend on θ is precomputed in :class:`Passage`: the relative beam, the
sensor load vectors, the mass matrix, the banded assembly pattern, the measured channels with
the pre-event offset removed, their low-passed version and the noise statistics. One model
evaluation costs one banded Cholesky factorisation, 2 + n_modes solves with n_s right-hand sides
and, for the residual, products with the tracks' operators as the residual reads them
(:mod:`pipeline.loop.readout`): its cost does not grow with the record's length.

Units: SI (m, N, s, N m²); strain sensors read strain (1).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg
import scipy.signal
import scipy.sparse

from pipeline.core.site.config import SiteConfig
from pipeline.identification.integrals import Window, fit_baseline, window_weights
from pipeline.identification.record import Identification, load_times, response_channels
from pipeline.loop.banded_stiffness import BandedStiffness
from pipeline.loop.free_vibration import measured_f1
from pipeline.loop.load_paths import (
    PART_EXPONENTS,
    kept,
    load_paths,
    parts_key,
    same_tracks,
    scales_with_EI,
    structure_key,
    track_arrays,
    tracks_key,
)
from pipeline.loop.model_state import ModelState, PredictionParts
from pipeline.loop.readout import Readout, delayed, time_gradient
from pipeline.loop.zero_phase import filtfilt, noise_gain
from pipeline.sim.tracks import AxleTrack
from pipeline.structure.beam import Beam, eigenmodes, hermite_shape, mass_matrix, path_response
from pipeline.structure.influence import SensorSpec, clamped_end_moment, sensor_load_vectors
from pipeline.structure.site_model import site_beam

#: Low-pass cut-off as a fraction of the fundamental frequency f₁ (zero-phase Butterworth).
FC_RATIO = 0.5
#: Order of the Butterworth low-pass (applied forwards and backwards: twice the attenuation).
LP_ORDER = 4
#: Model-error floor: relative to each sensor's peak quasi-static response, added in quadrature
#: to the low-passed noise σ of the time-domain residual. The forward model is first order in
#: (load frequency / f₁)² and uses the design mass; this floor keeps its second-order error
#: from reading as an effect. Stated, not tuned per test.
MODEL_FLOOR = 5.0e-4
#: Minimum number of elements per span of the diagnosis mesh.
MIN_ELEMENTS = 40
#: Modes used in the first-order damping correction.
N_DAMPING_MODES = 3


def lowpass_sos(f_c: float, rate_hz: float) -> np.ndarray:
    """Butterworth low-pass (second-order sections), cut-off f_c (Hz)."""
    return scipy.signal.butter(LP_ORDER, min(f_c, 0.45 * rate_hz), btype="lowpass",
                               fs=rate_hz, output="sos")


def lowpass(sos: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Zero-phase filter along axis 0 (applied to measurement and prediction alike)."""
    return filtfilt(sos, x)


@dataclass
class ForwardModel:
    """The θ-independent data of one passage and the forward model on it.

    Build with :meth:`ForwardModel.build`. Arrays are (n_t, n_s) with sensors in the order of
    ``sensors``; ``y`` is the measurement minus its pre-event offset (the core's baseline).
    """

    site: SiteConfig
    t: np.ndarray
    sensors: list[SensorSpec]
    channel_names: list[str]
    y: np.ndarray
    y_lp: np.ndarray
    weights: np.ndarray
    window: Window
    W_meas: np.ndarray
    W_std: np.ndarray
    sigma: np.ndarray  # raw noise σ per sensor
    sigma_lp: np.ndarray  # low-passed noise σ per sensor
    sigma_td: np.ndarray  # σ of the time-domain residual (noise and model floor)
    td_index: np.ndarray  # decimated sample indices used in the time-domain residual
    quiet_pre: np.ndarray  # bool on td_index
    quiet_post: np.ndarray
    sos: np.ndarray
    f1_hz: float
    f_c: float
    EI0: float
    beam: Beam
    stiff: BandedStiffness
    Q: np.ndarray
    corr_z: np.ndarray  # per sensor z for strain (0 for displacement)
    corr_el: list  # per sensor (element, end) of the strain correction, or None
    M: object
    modes_shapes: np.ndarray
    modes_omega: np.ndarray  # at EI0
    zeta: float
    tracks: list[AxleTrack]
    positions_measured: dict[str, bool]
    base_k_v: list
    base_k_r: list
    meta: dict = field(default_factory=dict)
    _ops: dict = field(default_factory=dict, repr=False)
    _parts: dict = field(default_factory=dict, repr=False)
    _basis: np.ndarray | None = field(default=None, repr=False)
    _psi: np.ndarray | None = field(default=None, repr=False)
    _readout: Readout | None = field(default=None, repr=False)
    _derived: dict = field(default_factory=dict, repr=False)  # effect_base.derived

    # --- construction ------------------------------------------------------------------------
    @classmethod
    def build(cls, site: SiteConfig, t: np.ndarray, channels: dict[str, np.ndarray],
              ident: Identification) -> ForwardModel:
        """Precompute everything θ-independent from the record and its core identification."""
        t = np.asarray(t, float)
        dt = float(t[1] - t[0])
        rate = 1.0 / dt
        responses = response_channels(site, channels)
        sensors = [s for s, _ in responses]
        names = [n for _, n in responses]
        window = ident.window
        quiet = (t >= window.start - site.identify.pre_window) & (t < window.start)
        y = np.empty((len(t), len(sensors)))
        sigma = np.empty(len(sensors))
        rate_var = np.empty(len(sensors))
        for i, name in enumerate(names):
            base = fit_baseline(t[quiet], channels[name][quiet], window.start, channel=name)
            y[:, i] = channels[name] - base.offset
            # The noise level from a fit with a slope: a drift must not read as noise.
            noise = fit_baseline(t[quiet], channels[name][quiet], window.start, drift=True,
                                 channel=name)
            sigma[i], rate_var[i] = noise.sigma, noise.rate_var
        w = window_weights(t, window)
        W_meas = w @ y
        W_std = np.array([next(s.W0_std for s in ident.per_sensor if s.id == sen.id)
                          for sen in sensors])
        # Noise-free records: a relative floor instead of σ = 0 (no division by zero).
        W_std = np.maximum(W_std, 1e-6 * np.abs(W_meas) + 1e-300)
        f1 = ident.f1_hz
        f1_found = measured_f1(t, y, load_times(site, t, channels)[1], window.end, f1)
        f1_meas = f1_found.hz
        # The cut-off follows the lower of the model's and the measured fundamental: an
        # undeclared soft bearing lowers f₁, and free vibration must not leak through.
        f_c = FC_RATIO * min(f1, f1_meas or f1)
        sos = lowpass_sos(f_c, rate)
        y_lp = lowpass(sos, y)
        gain = noise_gain(sos)
        # Long-run variance rate S covers coloured noise too (S = σ²Δt for white noise).
        sigma_lp = np.sqrt(np.maximum(rate_var, sigma**2 * dt) * gain / dt)
        step = max(1, int(np.floor(rate / (2.0 * f_c))))
        edge = int(np.ceil(0.5 / f_c / dt))  # filter start-up at the record ends
        td_index = np.arange(edge, len(t) - edge, step)
        t_td = t[td_index]
        # A mesh at least MIN_ELEMENTS per span: a stiffness loss is smeared over the elements
        # it covers (compliance average), so finer elements model it closer.
        st = site.structure
        fine = replace(site, structure=replace(st, elements_per_span=max(
            st.elements_per_span, MIN_ELEMENTS)))
        beam = site_beam(fine, 1.0)
        Q, meta = sensor_load_vectors(beam, sensors)
        corr_el = [(m[0], m[1]) if m[2] else None for m in meta]
        corr_z = np.array([s.z if s.quantity == "strain" else 0.0 for s in sensors])
        EI0 = float(ident.EI)
        n_modes = min(N_DAMPING_MODES, beam.n_dof - 2)
        modes = eigenmodes(beam.with_EI(beam.EI * EI0), n_modes)
        tracks, measured = load_paths(site, t, channels, quiet)
        st = site.structure
        p = cls(site=site, t=t, sensors=sensors, channel_names=names, y=y, y_lp=y_lp, weights=w,
                window=window, W_meas=W_meas, W_std=W_std, sigma=sigma, sigma_lp=sigma_lp,
                sigma_td=sigma_lp.copy(), td_index=td_index, quiet_pre=t_td < window.start,
                quiet_post=t_td > window.end, sos=sos, f1_hz=f1, f_c=f_c, EI0=EI0, beam=beam,
                stiff=BandedStiffness(beam), Q=Q, corr_z=corr_z, corr_el=corr_el,
                M=mass_matrix(beam), modes_shapes=modes.shapes, modes_omega=modes.omega,
                zeta=st.damping_ratio, tracks=tracks, positions_measured=measured,
                base_k_v=[s.k_v for s in st.supports], base_k_r=[s.k_r for s in st.supports])
        p.meta["f1_measured_hz"] = f1_meas
        p.meta["f1_note"] = f1_found.note
        p._psi = Q.T @ modes.shapes
        tt = t - window.start
        p._basis = np.stack([
            np.concatenate([[w.sum()], lowpass(sos, np.ones(len(t)))[td_index]]),
            np.concatenate([[w @ tt], lowpass(sos, tt)[td_index]])], axis=1)
        # Model-error floor from the peak of the identified quasi-static response.
        r0 = p.predict(p.base_state(EI0))
        peak = np.abs(r0).max(axis=0)
        p.sigma_td = np.sqrt(sigma_lp**2 + (MODEL_FLOOR * peak) ** 2) + 1e-300
        p.meta["peak"] = peak
        return p

    # --- model states ------------------------------------------------------------------------
    def base_state(self, EI: float) -> ModelState:
        """The model as configured (no effect) at the given EI."""
        n_s = len(self.sensors)
        return ModelState(EI, np.ones(len(self.beam.EI)), list(self.base_k_v),
                          list(self.base_k_r),
                          list(self.tracks),
                          np.zeros(n_s))

    @property
    def readout(self) -> Readout:
        """How the residual reads the model (:mod:`pipeline.loop.readout`), made on first use."""
        if self._readout is None:
            self._readout = Readout(self)
        return self._readout

    def __getstate__(self) -> dict:
        """Pickled and copied without the readout: it refers to its model weakly (a proxy,
        which pickle would follow into a second, half-built model) and is a cache of T and
        its folded matrices, tens of MB at 1 kHz, made again on first use."""
        state = self.__dict__.copy()
        state["_readout"] = None
        return state

    @property
    def n_sensors(self) -> int:
        return len(self.sensors)

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])

    # --- prediction --------------------------------------------------------------------------
    def fields(self, state: ModelState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(U, V, EI_el): sensor influence fields U = K⁻¹Q, inertia fields V = K⁻¹ M U."""
        EI_el = state.EI * self.beam.EI * state.el_factor
        fac = self.stiff.factor(EI_el, state.k_v, state.k_r)
        U = self.stiff.solve(fac, self.Q)
        V = self.stiff.solve(fac, self.M @ U)
        return U, V, EI_el

    def operator(self, track: AxleTrack) -> scipy.sparse.csr_matrix:
        """Sparse (n_t, n_dof) operator: row t holds η P(t) N(s(t)), so operator @ X gives
        Σ η P N·X along the track. Cached for the θ-independent tracks."""
        key = (id(track.s), id(track.P), track.eta)
        hit = self._ops.get(key)
        if hit is not None and hit[0] is track.s and hit[1] is track.P:
            return hit[2]
        # Shapes only where the axle is on the beam: a long record holds it there briefly.
        nodes = self.beam.nodes
        near = np.nonzero((track.s >= nodes[0]) & (track.s <= nodes[-1]))[0]
        dofs, N = hermite_shape(self.beam, track.s[near])
        load = track.eta * np.broadcast_to(track.P, track.s.shape)[near]
        nz = np.any(N != 0, axis=1)
        rows = np.repeat(near[nz], 4)
        op = scipy.sparse.csr_matrix(((N[nz] * load[nz, None]).ravel(), (rows,
                                      dofs[nz].ravel())), shape=(len(self.t), self.beam.n_dof))
        if len(self._ops) < 128:
            self._ops[key] = (track.s, track.P, op)
        return op

    def _summed_operator(self, tracks: list[AxleTrack]) -> scipy.sparse.csr_matrix:
        """Σ of the tracks' operators, cached for the same tracks (the fit varies EI and the
        structure far more often than the load paths)."""
        key = tracks_key(tracks)
        hit = self._ops.get(key)
        if hit is not None and same_tracks(hit[0], tracks):
            return hit[1]
        op = None
        for tr in tracks:
            o = self.operator(tr)
            op = o if op is None else op + o
        if len(self._ops) < 128:
            self._ops[key] = (track_arrays(tracks), op)
        return op

    def _along_tracks(self, tracks: list[AxleTrack], X: np.ndarray) -> np.ndarray:
        """Σ over the tracks of η P N·X, (n_t, k): the passage's own load paths by their cached
        operators, a moved one (new at every evaluation) gathered along its path."""
        own = [tr for tr in tracks if self.readout.own(tr)]
        out = self._summed_operator(own) @ X if own else np.zeros((len(self.t), X.shape[1]))
        for tr in tracks:
            if not self.readout.own(tr):
                out += path_response(self.beam, tr.s, tr.eta * np.broadcast_to(tr.P, tr.s.shape), X)
        return out

    def _end_moment(self, track: AxleTrack, ce: tuple[int, int]) -> np.ndarray:
        """clamped_end_moment of a strain gauge's element along a track, cached per track."""
        key = ("cem", id(track.s), ce)
        hit = self._ops.get(key)
        if hit is not None and hit[0] is track.s:
            return hit[1]
        m = clamped_end_moment(self.beam, ce[0], ce[1], track.s)
        if len(self._ops) < 128:
            self._ops[key] = (track.s, m)
        return m

    def predict(self, state: ModelState) -> np.ndarray:
        """Predicted readings (n_t, n_s) without the per-sensor offsets and drifts (those are
        fitted linearly, see :meth:`residual_vector`)."""
        return self.predict_parts(state).total

    def predict_parts(self, state: ModelState) -> PredictionParts:
        """The prediction and its terms: quasi-static, inertia, damping (each (n_t, n_s))."""
        qs, acc, damp, r = self._structural_parts(state)
        r = r.copy()
        if np.any(state.lag):
            for i, lag in enumerate(state.lag):
                if lag:
                    r[:, i] = delayed(r[:, i], lag, self.dt)
        if state.share is not None:
            c = state.share[None, :]
            return PredictionParts(r * c, qs * c, -acc * c, -damp * c)
        return PredictionParts(r, qs.copy(), -acc, -damp)

    def _structural_parts(self, state: ModelState):
        """(quasi-static, inertia, damping, total) before the per-sensor lag and share, cached
        for the last few structures and load paths: a finite-difference Jacobian perturbs the
        lag and share parameters one at a time around one structure, and those need no new
        solve. The cache holds the tracks' arrays, so an ``id`` cannot be reused while cached."""
        return kept(self._parts, structure_key(state), state.tracks,
                    lambda: self._scaled_parts(state), 8)

    def _scaled_parts(self, state: ModelState):
        """The structural parts, from those of the same structure at another EI where it
        :func:`~pipeline.loop.load_paths.scales_with_EI`: with a = EI_ref/EI the quasi-static
        part scales as a, the inertia as a² and the damping as a^(3/2), exactly (the strain
        gauges' end-moment term ∝ 1/EI_el ∝ a; ``PART_EXPONENTS``). A fit that moves EI
        alone (a lag fit, the entry time) then needs the full-rate prediction once."""
        if not scales_with_EI(state):
            return self._compute_structural_parts(state)
        key = parts_key(state)
        EI_ref, ref = kept(self._parts, key, state.tracks,
                           lambda: (state.EI, self._compute_structural_parts(state)[:3]), 8)
        self._parts[key] = self._parts.pop(key)  # the most recently used: evicted last
        qs, acc, damp = ((EI_ref / state.EI) ** e * x for e, x in zip(PART_EXPONENTS, ref))
        r = qs - acc - damp
        for x in (qs, acc, damp, r):
            x.flags.writeable = False
        return qs, acc, damp, r

    def damping_map(self, EI: float) -> np.ndarray:
        """diag(2ζ/ω³) Ψᵀ at reference EI (N m²), (n_modes, n_s): the modal loads' time
        derivative times this is the first-order damping term of the prediction (ω scales
        as √(EI/EI0))."""
        omega = self.modes_omega * np.sqrt(EI / self.EI0)
        return (2.0 * self.zeta / omega**3)[:, None] * self._psi.T

    def _compute_structural_parts(self, state: ModelState):
        U, V, EI_el = self.fields(state)
        n_s = self.n_sensors
        stacked = np.concatenate([U, V, self.modes_shapes], axis=1)
        out = self._along_tracks(state.tracks, stacked)
        qs = out[:, :n_s]
        inert = out[:, n_s:2 * n_s]
        pm = out[:, 2 * n_s:]
        gauges = [(i, ce) for i, ce in enumerate(self.corr_el) if ce is not None]
        if gauges:
            for tr in state.tracks:
                load = tr.eta * np.broadcast_to(tr.P, tr.s.shape)
                for i, ce in gauges:
                    qs[:, i] += (self.corr_z[i] / EI_el[ce[0]]) * load * self._end_moment(
                        tr, ce)
        dt = self.dt
        acc = time_gradient(time_gradient(inert, dt), dt)
        damp = time_gradient(pm, dt) @ self.damping_map(state.EI)
        r = qs - acc - damp
        for a in (qs, acc, damp, r):
            a.flags.writeable = False
        return qs, acc, damp, r

    def residual_vector(self, state: ModelState) -> np.ndarray:
        """Stacked weighted residual: W₀ per sensor in σ units, then the low-passed time-domain
        residual on the decimated grid in units of σ_td (sensor-major), with each sensor's
        offset (and drift, when ``state.drift_free``) eliminated by linear least squares. Read
        through :class:`pipeline.loop.readout.Readout`."""
        read = self.readout.read(state)
        return self._project(read[0], read[1:], state.drift_free, False)[0]

    def residual_from_prediction(self, r: np.ndarray, drift_free: bool = False) -> np.ndarray:
        """The residual vector of a prediction (see :meth:`residual_vector`)."""
        return self._residual(r, drift_free, False)[0]

    def residual_and_coefficients(self, r: np.ndarray, drift_free: bool = False
                                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(residual vector, coef, coef_std) of a prediction: coef and coef_std (n_s, 2) hold
        each sensor's fitted offset (unit) and drift (unit/s) and their standard deviations."""
        return self._residual(r, drift_free, True)

    def _residual(self, r: np.ndarray, drift_free: bool, with_std: bool):
        return self._project(self.weights @ r, lowpass(self.sos, r)[self.td_index], drift_free,
                             with_std)

    def _project(self, W_pred: np.ndarray, td_pred: np.ndarray, drift_free: bool,
                 with_std: bool):
        """The residual of a predicted W₀ (n_s,) and low-passed prediction (n_td, n_s), the
        offsets (and drifts) projected out: (vector, coef, coef_std)."""
        W_res = (self.W_meas - W_pred) / self.W_std  # (n_s,)
        td = (self.y_lp[self.td_index] - td_pred) / self.sigma_td
        res = np.concatenate([W_res[None, :], td], axis=0)  # (1 + n_td, n_s)
        A, N = self._offset_columns(drift_free)
        rhs = np.einsum("sij,is->sj", A, res)
        sol = np.linalg.solve(N, rhs[:, :, None])[:, :, 0]
        res = res - np.einsum("sij,sj->is", A, sol)
        coef = np.zeros((self.n_sensors, 2))
        coef_std = np.zeros((self.n_sensors, 2))
        nb = A.shape[2]
        coef[:, :nb] = sol
        if with_std:
            coef_std[:, :nb] = np.sqrt(np.diagonal(np.linalg.inv(N), axis1=1, axis2=2))
        return res.T.ravel(), coef, coef_std

    def _offset_columns(self, drift_free: bool) -> tuple[np.ndarray, np.ndarray]:
        """(A, N) of the per-sensor offset (and drift) columns in σ units, (n_s, 1 + n_td, nb),
        and their normal matrices, (n_s, nb, nb): the same for every prediction, made once."""
        hit = self._ops.get(("offset columns", drift_free))
        if hit is None:
            B = self._basis if drift_free else self._basis[:, :1]  # (1 + n_td, nb) unscaled
            scale = np.concatenate([1.0 / self.W_std[None, :], np.broadcast_to(
                1.0 / self.sigma_td, (self.n_td, self.n_sensors))], axis=0)  # (1 + n_td, n_s)
            A = B[None, :, :] * scale.T[:, :, None]
            hit = self._ops[("offset columns", drift_free)] = (A, np.einsum("sij,sik->sjk", A, A))
        return hit

    def lowpass_columns(self, x: np.ndarray) -> np.ndarray:
        """The passage's low-pass along time (axis 0) of any array (n_t, ...)."""
        return lowpass(self.sos, x)

    @property
    def n_td(self) -> int:
        return len(self.td_index)
