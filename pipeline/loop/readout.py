"""The forward model as the residual reads it, straight from the nodal fields (docs/method.md §7.1).

The residual (:meth:`pipeline.loop.forward.ForwardModel.residual_vector`) reads a prediction
r (n_t, n_s) through one linear map of time only,

    T r = [ w·r ; LP(r)[td] ]                  (1 + n_td, n_s)

(w: the identification's window weights, giving the predicted W₀; LP: the zero-phase low-pass;
td: the decimated residual grid). The prediction is linear in the tracks' operators,

    r = Σ_k η_k [ O_k U + z (P_k m_k)/EI_e − G² O_k V − (G O_k Φ) diag(2ζ/ω³) Ψᵀ ]

(O_k: the sparse (n_t, n_dof) operator of track k for unit η; U = K⁻¹Q and V = K⁻¹MU: the
fields; Φ: the damping modes, Ψ = QᵀΦ; G: the time derivative of ``numpy.gradient``; m_k: the
clamped-end moment of a strain gauge's element along the track). So T is applied to each track's
operators once (T O_k, T G² O_k, T G O_k Φ), and a model evaluation costs a factorisation, the
solves and products of (1 + n_td)-row matrices: not the record's length n_t, and the same
prediction to rounding (``tests/test_loop_readout.py``).

How each kind of state is read:

- the passage's own load paths: through their cached T·O (:meth:`Readout.read`);
- a track the fit moves (speed_profile, other_traffic), new at every evaluation: computed where
  its axle is on the beam and read through T's columns there; on a record sampled far above
  what T keeps (``COARSE_PER_FC``·f_c, at least ``COARSE_MIN_HZ``) on every m-th sample only,
  read through T folded with cubic-convolution interpolation C (Keys, a = −½; error of order
  (h·f)³, low-passed further by T);
- a time lag (time_lag, the entry time): linear interpolation between whole-sample shifts S_k
  (:func:`delayed`), T S_k being T's columns shifted. A lagged state whose structure is new at
  every evaluation (a spring, a weakened segment) is read from the fields through T S_k O_k;
  any other lagged state is filtered at full rate per sensor and whole-sample shift, kept and
  mixed for any lag within the sample and rescaled for any EI (:meth:`Readout._lagged`);
- every state, when T does not pay or does not fit ((1 + n_td)·n_dof over ``READ_RATIO``·n_t,
  or more than ``MAX_READ_ENTRIES`` entries): the full-rate prediction, filtered.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import replace

import numpy as np
import scipy.sparse

from pipeline.loop.load_paths import (
    PART_EXPONENTS,
    kept,
    parts_key,
    scales_with_EI,
    structure_key,
    tracks_key,
)
from pipeline.loop.zero_phase import filtfilt, filtfilt_rows
from pipeline.structure.beam import path_response, path_shapes
from pipeline.structure.influence import clamped_end_moment

#: T is used while (1 + n_td)·n_dof ≤ READ_RATIO·n_t (a full-rate evaluation costs some tens of
#: operations per sample and sensor, a read one (1 + n_td)·n_dof per sensor).
READ_RATIO = 50.0
#: At most this many entries in T (8 bytes each: 100 MB).
MAX_READ_ENTRIES = 12_500_000
#: Rows of T computed per filter pass (bounds the pass's working memory).
ROW_CHUNK = 64
#: Structures whose read predictions are kept (finite differences in shares reuse one).
MAX_STRUCTURES = 8
#: Shifts kept per sensor and structure for lagged states (a fit's lags settle in a few).
MAX_SHIFTS = 16
#: A moved track is computed on a coarse grid of at least this rate (Hz) ...
COARSE_MIN_HZ = 100.0
#: ... and at least this many times the low-pass cut-off f_c.
COARSE_PER_FC = 50.0


def cubic_interpolation(n: int, m: int, outside: bool = False) -> scipy.sparse.csr_matrix:
    """(n, n_c) matrix C of cubic-convolution interpolation (Keys, a = −½) from the samples
    0, m, 2m, … to the samples 0 … n − 1: row t holds the weights of the four coarse samples
    around t (those before 0 or past the record dropped: a moved track is read this way only
    where it is off the beam near the record's ends, so they stand for zeros). ``outside``:
    kept instead, as (n, n_c + 3) with the coarse samples −1 … n_c + 1 (column j + 1 for j),
    for a load path known beyond the record."""
    n_c = (n - 1) // m + 1
    t = np.arange(n)
    j = t // m
    x = (t - j * m) / m  # position between coarse samples j and j + 1
    w = np.stack([((-0.5 * x + 1.0) * x - 0.5) * x,          # Keys kernel at x + 1
                  (1.5 * x - 2.5) * x * x + 1.0,             # at x
                  ((-1.5 * x + 2.0) * x + 0.5) * x,          # at 1 − x
                  (0.5 * x - 0.5) * x * x], axis=1)          # at 2 − x
    cols = j[:, None] + np.arange(-1, 3)[None, :]
    rows = np.broadcast_to(t[:, None], cols.shape)
    if outside:
        return scipy.sparse.csr_matrix((w.ravel(), (rows.ravel(), cols.ravel() + 1)),
                                       shape=(n, n_c + 3))
    keep = (cols >= 0) & (cols < n_c)
    return scipy.sparse.csr_matrix((w[keep], (rows[keep], cols[keep])), shape=(n, n_c))


def time_gradient(f: np.ndarray, dx: float) -> np.ndarray:
    """``numpy.gradient(f, dx, axis=0)`` (central differences, one-sided first-order at the
    ends), with numpy's own operations, without its per-call axis handling."""
    out = np.empty_like(f)
    out[1:-1] = (f[2:] - f[:-2]) / (2.0 * dx)
    out[0] = (f[1] - f[0]) / dx
    out[-1] = (f[-1] - f[-2]) / dx
    return out


def shifted(x: np.ndarray, k: int) -> np.ndarray:
    """x delayed by k samples (k of either sign), zeros shifted in: S_k x, S_k x[j] = x[j − k]."""
    n = len(x)
    out = np.zeros_like(x)
    if k >= 0:
        out[k:] = x[:max(n - k, 0)]
    elif -k < n:
        out[:n + k] = x[-k:]
    return out


def delayed(x: np.ndarray, lag: float, dx: float) -> np.ndarray:
    """x(t − lag) on a uniform grid of step dx, by linear interpolation between the samples of x
    taken as zero outside the record: with k = ⌊lag/dx⌋ and α = lag/dx − k,

        delayed = (1 − α) S_k x + α S_{k+1} x          (:func:`shifted`)

    (numpy.interp(t − lag, t, x, left=0, right=0) but for the one sample at each end whose time
    t − lag falls less than a sample outside the record: interpolated towards zero there, not
    cut to it). Linear in x and in α: the readout filters the two shifts once and mixes them."""
    q = lag / dx
    k = math.floor(q)
    a = q - k
    out = shifted(x, k)
    if a:
        out *= 1.0 - a
        out += a * shifted(x, k + 1)
    return out


def gradient_matrix(n: int, dx: float) -> scipy.sparse.csr_matrix:
    """(n, n) matrix of ``numpy.gradient`` along axis 0: central differences inside, one-sided
    first-order at the ends (spacing dx, s)."""
    c = 1.0 / (2.0 * dx)
    rows = np.concatenate([[0, 0], np.repeat(np.arange(1, n - 1), 2), [n - 1, n - 1]])
    cols = np.concatenate([[0, 1], np.stack([np.arange(n - 2), np.arange(2, n)], 1).ravel(),
                           [n - 2, n - 1]])
    vals = np.concatenate([[-1.0 / dx, 1.0 / dx], np.tile([-c, c], n - 2),
                           [-1.0 / dx, 1.0 / dx]])
    return scipy.sparse.csr_matrix((vals, (rows, cols)), shape=(n, n))


class Readout:
    """T applied to the passage's tracks, and the read prediction T r of a model state.

    ``p`` is the :class:`~pipeline.loop.forward.ForwardModel`; the read matrix T
    (1 + n_td, n_t) is built on first use."""

    def __init__(self, p):
        # The model holds its readout: a plain reference back would make a cycle, and a long
        # record's model (T alone is n_t·(1 + n_td) floats: 49 MB for a minute at 1 kHz) would
        # then stay in memory until the cyclic collector ran, passage after passage.
        self.p = weakref.proxy(p)
        n_read, n_t = 1 + p.n_td, len(p.t)
        #: Whether states are read from the fields at all (module docstring).
        self.usable = n_read * n_t <= MAX_READ_ENTRIES and \
            n_read * p.beam.n_dof <= READ_RATIO * n_t
        self._Tt: np.ndarray | None = None  # Tᵀ, (n_t, 1 + n_td), C-contiguous
        self._G: scipy.sparse.csr_matrix | None = None
        self._tracks: dict = {}
        self._shifted_tracks: dict = {}  # _track with a shift
        self._sums: dict = {}
        self._structures: dict = {}
        self._shifts: dict = {}  # _shift_entry
        self._shapes: dict = {}  # _shapes_of
        #: Coarse step (samples) for moved tracks; 1 computes them at every sample.
        rate = 1.0 / p.dt
        self.coarse_step = max(1, int(rate / max(COARSE_MIN_HZ, COARSE_PER_FC * p.f_c) + 1e-9))
        self._coarse: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._coarse_outside: np.ndarray | None = None
        # The passage's own load paths (the arrays stay referenced by p.tracks).
        self._own = {(id(tr.s), id(tr.P)) for tr in p.tracks}

    @property
    def Tt(self) -> np.ndarray:
        """Tᵀ (n_t, 1 + n_td), kept transposed so that products with sparse operators run
        over their non-zeros; built on first use, ``ROW_CHUNK`` rows of T per filter pass."""
        if self._Tt is None:
            p = self.p
            Tt = np.empty((len(p.t), 1 + p.n_td))
            Tt[:, 0] = p.weights
            for k in range(0, p.n_td, ROW_CHUNK):
                idx = p.td_index[k:k + ROW_CHUNK]
                Tt[:, 1 + k:1 + k + len(idx)] = filtfilt_rows(p.sos, len(p.t), idx).T
            self._Tt = Tt
            self._G = gradient_matrix(len(p.t), p.dt)
        return self._Tt

    def _apply(self, X) -> np.ndarray:
        """T X for a sparse (n_t, k) X, (1 + n_td, k), as (Xᵀ Tᵀ)ᵀ."""
        return np.asarray((X.T @ self.Tt).T)

    @property
    def coarse(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """((T C)ᵀ, (T G C)ᵀ, (T G² C)ᵀ), each (n_c, 1 + n_td), built on first use."""
        if self._coarse is None:
            self._fold_coarse()
        return self._coarse

    @property
    def coarse_outside(self) -> np.ndarray:
        """(T C)ᵀ with the coarse samples −1 … n_c + 1, (n_c + 3, 1 + n_td) (row j + 1 for
        coarse sample j): :attr:`coarse`'s first matrix and the rows of the three coarse
        samples beyond the record's ends, for a load path known there (the start grid's)."""
        if self._coarse is None:
            self._fold_coarse()
        return self._coarse_outside

    def _fold_coarse(self) -> None:
        """T folded with the interpolation from the coarse samples, once for both: C is the
        interpolation with the samples beyond the record (C_out) without its outer columns."""
        Tt = self.Tt
        C_out = cubic_interpolation(len(self.p.t), self.coarse_step, outside=True)
        self._coarse_outside = np.ascontiguousarray(C_out.T @ Tt)
        GC = self._G @ C_out[:, 1:-2]
        self._coarse = (self._coarse_outside[1:-2],
                        *(np.ascontiguousarray(X.T @ Tt) for X in (GC, self._G @ GC)))

    def _track(self, track, shift: int = 0) -> tuple[np.ndarray, ...]:
        """(T S O, T S G² O, T S G O Φ, T S (P m) per gauge) of one track at unit η, S the
        shift by ``shift`` samples (T S: T's columns shifted); the unshifted ones kept for
        good, the shifted ones for the last ``MAX_SHIFTS`` per track."""
        key = (id(track.s), id(track.P), shift)
        cache = self._tracks if not shift else self._shifted_tracks
        hit = cache.get(key)
        if hit is not None and hit[0] is track.s and hit[1] is track.P:
            return hit[2]
        p = self.p
        Tt = self.Tt
        op = p.operator(replace(track, eta=1.0))
        G_op = self._G @ op
        ops = [op, self._G @ G_op, G_op]
        if shift:
            S = scipy.sparse.eye(len(p.t), len(p.t), k=-shift, format="csr")  # (S x)[j] = x[j − k]
            ops = [S @ X for X in ops]
        read = [self._apply(ops[0]), self._apply(ops[1]), self._apply(ops[2]) @ p.modes_shapes]
        corr = np.zeros((Tt.shape[1], p.n_sensors))
        P = np.broadcast_to(track.P, track.s.shape)
        for i, ce in enumerate(p.corr_el):
            if ce is not None:
                m = shifted(P * p._end_moment(track, ce), shift)
                nz = np.nonzero(m)[0]
                corr[:, i] = m[nz] @ Tt[nz]
        read.append(corr)
        if shift and len(cache) >= MAX_SHIFTS * max(1, len(self._own)):
            cache.pop(next(iter(cache)))
        cache[key] = (track.s, track.P, tuple(read))
        return cache[key][2]

    def _summed(self, tracks, shift: int = 0) -> tuple[np.ndarray, ...]:
        """Σ η_k of the tracks' read operators (shifted by ``shift`` samples), kept for the last
        few track sets and shifts."""
        def total():
            out = None
            for tr in tracks:
                part = [tr.eta * a for a in self._track(tr, shift)]
                out = part if out is None else [a + b for a, b in zip(out, part)]
            return tuple(out)

        return kept(self._sums, (tracks_key(tracks), shift), tracks, total, MAX_STRUCTURES)

    def covers(self, state) -> bool:
        """Whether the state is read from the fields: T is usable and the state has no lag.
        The passage's own load paths are read through their cached T·O; a track the fit moves
        (a speed change, an undeclared vehicle: new at every evaluation) by
        :meth:`_read_moved`, over the samples where its axle is on the beam."""
        return self.usable and not np.any(state.lag)

    def own(self, track) -> bool:
        """Whether the track runs on one of the passage's own load paths (any η)."""
        return (id(track.s), id(track.P)) in self._own

    def read(self, state) -> np.ndarray:
        """The read prediction T r of a model state.

        Parameters
        ----------
        state : ModelState
            The structure, tracks, lags and shares of one evaluation of the fit.

        Returns
        -------
        ndarray, shape (1 + n_td, n_s)
            Row 0 the predicted W₀ (m·s or strain·s per sensor), then the low-passed
            prediction on the residual grid.

        Notes
        -----
        From the fields for a state this :meth:`covers`, else from the full-rate prediction
        one sensor's column at a time (:meth:`_lagged`): a column depends on the structure,
        the tracks and that sensor's lag only, and the share scales it (T is linear), so a
        finite difference in one lag or in the shares reads no new column.
        """
        if self.covers(state):
            r = kept(self._structures, structure_key(state), state.tracks,
                     lambda: self._structural(state), MAX_STRUCTURES)
        elif self._lag_from_fields(state):
            r = self._lagged_fields(state)
        else:
            r = self._lagged(state)
        return r * state.share[None, :] if state.share is not None else r

    def _lag_from_fields(self, state) -> bool:
        """Whether a lagged state is read from the fields through T S_k (module docstring):
        its structure cannot be rescaled from another EI's (a spring, element factors: a fit
        of them makes a new structure at every evaluation, which the full-rate path filters
        anew each time) and every track is the passage's own. T S_k O costs a product with T
        per shift, once; the full-rate path costs a filter pass per structure."""
        rescalable = scales_with_EI(state) and bool(np.all(state.el_factor == 1.0))
        return self.usable and not rescalable and all(self.own(tr) for tr in state.tracks)

    def _lagged_fields(self, state) -> np.ndarray:
        """T r of a lagged state from the fields: column i = (1 − α) R_k[:, i] + α R_{k+1}[:, i]
        with R_k = T S_k r read as :meth:`_structural` reads T r (``shift`` k), kept per
        structure and shift (a finite difference in a lag stays within its sample)."""
        want = self._lag_samples(state)
        shifts = sorted({j for _, k, a in want for j in ((k, k + 1) if a else (k,))})
        R = {k: kept(self._structures, (structure_key(state), k), state.tracks,
                     lambda k=k: self._structural(state, k), MAX_STRUCTURES)
             for k in shifts}
        return self._mixed(want, lambda i, k: R[k][:, i])

    def _lag_samples(self, state) -> list[tuple[int, int, float]]:
        """(sensor, k, α) of each sensor's lag τ = (k + α)·dt, k whole and 0 ≤ α < 1."""
        out = []
        for i, lag in enumerate(state.lag):
            q = float(lag) / self.p.dt
            k = math.floor(q)
            out.append((i, k, q - k))
        return out

    def _mixed(self, want, read) -> np.ndarray:
        """Each sensor's lagged column, (1 − α) read(i, k) + α read(i, k + 1) for its
        (i, k, α) of :meth:`_lag_samples` (read(i, k): T S_k r of sensor i)."""
        out = np.empty((1 + self.p.n_td, self.p.n_sensors))
        for i, k, a in want:
            out[:, i] = read(i, k) if not a else (1.0 - a) * read(i, k) + a * read(i, k + 1)
        return out

    def _lagged(self, state) -> np.ndarray:
        """T r of a state read at full rate (a lag, or T not in use), each sensor's column from
        filtered shifts of its prediction. With the lag τ = (k + α)·dt the lagged prediction is
        (1 − α) S_k r + α S_{k+1} r (:func:`delayed`), and T and the shifts are linear, so

            column i = (1 − α) R(i, k) + α R(i, k + 1),   R(i, k) = T S_k r_i,

        each R filtered once per structure and kept: a finite difference in a lag stays within
        a sample interval and reads no new column. Where the structure scales with EI, and a
        second EI of it is asked for, R is kept per part instead, R_m(i, k) = EI^(e_m) T S_k
        part_m(i) (quasi-static, inertia, damping; ``PART_EXPONENTS``), and

            R(i, k) = Σ_m c_m EI^(−e_m) R_m(i, k),   c = (+1, −1, −1),

        for any EI: a lag fit (or the entry time) then filters a few (sensor, shift) pairs in
        all (17 on a minute at 1 kHz), not a column per sensor and evaluation."""
        p = self.p
        entry = self._shift_entry(state)
        split = scales_with_EI(state) and state.EI != entry["EI"]
        parts, totals = entry["parts"], entry["totals"]
        want = self._lag_samples(state)
        need = {(i, j) for i, k, a in want for j in ((k, k + 1) if a else (k,))}
        # totals hold the first EI's reads: a second EI reads parts only
        missing = sorted(ik for ik in need if ik not in parts and (split or ik not in totals))
        if missing:
            if len(parts) + len(totals) + len(missing) > MAX_SHIFTS * p.n_sensors:
                parts.clear()  # lags that wander over many samples: keep the latest only
                totals.clear()
                missing = sorted(need)
            self._filter_shifts(state, split, parts, totals, missing)
        c = np.array([1.0, -1.0, -1.0]) * state.EI ** -PART_EXPONENTS

        def read(i: int, k: int) -> np.ndarray:
            R = parts.get((i, k))
            return c @ R if R is not None else totals[(i, k)]

        return self._mixed(want, read)

    def _shift_entry(self, state) -> dict:
        """The kept reads of shifts for this state's structure and load paths (up to EI's
        scale where it scales with EI): ``totals`` per (sensor, shift) at the EI first asked
        for, ``parts`` per (sensor, shift) for any EI, and that first EI."""
        return kept(self._shifts, parts_key(state), state.tracks,
                    lambda: {"EI": state.EI, "parts": {}, "totals": {}}, MAX_STRUCTURES)

    def _filter_shifts(self, state, split: bool, parts: dict, totals: dict,
                       missing: list) -> None:
        """The W₀ weights and the zero-phase low-pass on the residual grid of each missing
        (sensor, shift): of the three parts scaled by EI^(e_m) into ``parts`` (3, 1 + n_td)
        when ``split``, else of the prediction into ``totals`` (1 + n_td,)."""
        p = self.p
        qs, acc, damp, r = p._structural_parts(state)
        arrays = (qs, acc, damp) if split else (r,)
        scale = state.EI ** PART_EXPONENTS if split else np.ones(1)
        width = len(arrays)
        block = np.empty((len(p.t), width * len(missing)))
        for j, (i, k) in enumerate(missing):
            for m, x in enumerate(arrays):
                block[:, width * j + m] = scale[m] * shifted(x[:, i], k)
        # W₀ by einsum, not BLAS: a threaded gemv over n_t samples spin-waits on a busy
        # machine (README, "What is in the way": 28 ms instead of 5 µs).
        read = np.vstack([np.einsum("t,tk->k", p.weights, block),
                          filtfilt(p.sos, block)[p.td_index]])
        for j, (i, k) in enumerate(missing):
            if split:
                parts[(i, k)] = read[:, 3 * j:3 * j + 3].T
            else:
                totals[(i, k)] = read[:, j]

    def _structural(self, state, shift: int = 0) -> np.ndarray:
        """T S_k r of the state's structure and tracks before lags and shares (k = ``shift``,
        own tracks only where k ≠ 0; S_0 = 1)."""
        p = self.p
        U, V, EI_el = p.fields(state)
        damp = p.damping_map(state.EI)
        own = [tr for tr in state.tracks if self.own(tr)]
        assert not shift or len(own) == len(state.tracks)
        r = np.zeros((1 + p.n_td, p.n_sensors))
        if own:
            read_op, read_acc, read_damp, corr = self._summed(own, shift)
            qs = read_op @ U
            for i, ce in enumerate(p.corr_el):
                if ce is not None:
                    qs[:, i] += (p.corr_z[i] / EI_el[ce[0]]) * corr[:, i]
            r = qs - read_acc @ V - read_damp @ damp
        for tr in state.tracks:
            if not self.own(tr):
                r = r + self._read_moved(tr, U, V, EI_el, damp)
        r.flags.writeable = False
        return r

    def _shapes_of(self, s: np.ndarray) -> tuple:
        """:func:`path_shapes` of a moved track's samples, kept for the last few paths: a
        finite-difference step in EI, a share or a load reads the same path with other fields
        (the path is recognised by its values, so a track built anew with them is found)."""
        key = (len(s), float(s[0]), float(s[-1]))
        hit = self._shapes.get(key)
        if hit is not None and np.array_equal(hit[0], s):
            return hit[1]
        if len(self._shapes) >= 8:
            self._shapes.pop(next(iter(self._shapes)))
        shapes = path_shapes(self.p.beam, s)
        self._shapes[key] = (s.copy(), shapes)
        return shapes

    def _read_moved(self, tr, U, V, EI_el, damp) -> np.ndarray:
        """T r of one moved track, from its samples on the beam padded by 3: the prediction is
        zero outside them and the time derivatives G, G² reach 1 and 2 samples out, so the
        one-sided ends of the derivatives on the padded range fall on zeros, as on the record.
        With a coarse step m > 1, and the track off the beam for 2m samples at the record's
        start and 3m at its end, from every m-th sample over its range and the coarse samples
        around, read through the folded T C, T G C, T G² C (module docstring)."""
        p = self.p
        nodes = p.beam.nodes
        on = np.nonzero((tr.s >= nodes[0]) & (tr.s <= nodes[-1]))[0]
        if not len(on):
            return np.zeros((1 + p.n_td, p.n_sensors))
        m = self.coarse_step
        if m > 1 and on[0] >= 2 * m and on[-1] + 3 * m <= len(p.t) - 1:
            # the coarse samples whose interpolation reaches the track's, all in the record
            j = slice(on[0] // m - 1, on[-1] // m + 3)
            qs, inert, pm = self._moved_parts(tr, np.arange(j.start, j.stop) * m, U, V, EI_el)
            c0, c1, c2 = self.coarse
            return c0[j].T @ qs - c2[j].T @ inert - (c1[j].T @ pm) @ damp
        a, b = max(on[0] - 3, 0), min(on[-1] + 4, len(p.t))
        qs, inert, pm = self._moved_parts(tr, np.arange(a, b), U, V, EI_el)
        dt = p.dt
        r = qs - time_gradient(time_gradient(inert, dt), dt) - time_gradient(pm, dt) @ damp
        return self.Tt[a:b].T @ r

    def _moved_parts(self, tr, idx: np.ndarray, U, V, EI_el):
        """(quasi-static reading, inertia field reading, modal loads) of a moved track at the
        samples ``idx``."""
        p = self.p
        n_s = p.n_sensors
        s = tr.s[idx]
        load = tr.eta * np.broadcast_to(tr.P, tr.s.shape)[idx]
        out = path_response(p.beam, s, load, np.concatenate([U, V, p.modes_shapes], axis=1),
                            self._shapes_of(s))
        qs = out[:, :n_s]
        for i, ce in enumerate(p.corr_el):
            if ce is not None:
                qs[:, i] += (p.corr_z[i] / EI_el[ce[0]]) * load * clamped_end_moment(
                    p.beam, ce[0], ce[1], s)
        return qs, out[:, n_s:2 * n_s], out[:, 2 * n_s:]
