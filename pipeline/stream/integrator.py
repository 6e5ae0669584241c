"""Running time integral ∫y dt of uniformly sampled channels (docs/method.md §6.3), chunk-invariant.

What is implemented
-------------------
The trapezoidal rule on a uniform grid, ``∫y dt = Δt·(Σ y_i − (y_0 + y_{N−1})/2)``, so the only
state a stream needs is the running sum, the first sample and the last sample (the seam between
blocks is handled by keeping the last sample). To make the result independent of how the stream
is cut into blocks *to the last bit*, the sum is taken in a fixed order: samples are grouped into
tiles of ``TILE`` consecutive samples counted from the window start, each tile is summed by numpy's
pairwise summation over a contiguous row, and the tile sums are added in order with Neumaier
(compensated) summation. A block boundary therefore never changes which additions are done.

For the baseline a + b(t − t_ref) to be subtracted analytically afterwards (docs/method.md §5.1 "Offset
and drift"), the result also carries ``T = ∫1 dt = (N−1)Δt`` and ``∫(t − t_ref) dt``; on a uniform
grid the trapezoidal rule is exact for linear functions, so both are closed forms of N and the
first/last sample times: no extra running sums are needed. ``W = ∫y dt − a·T − b·∫(t−t_ref)dt``,
which is ``∫y dt − a·T − b·T²/2`` when ``t_ref`` is the window start.

Units: times in integer ns, rate in Hz, the integral in (unit of y)·s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.block import SampleBlock
from pipeline.core.errors import DataError
from pipeline.stream._grid import index_at_or_after, index_at_or_before, sample_time_ns

TILE = 1024
"""Samples per tile of the fixed summation order (a power of two keeps tiles SIMD-aligned)."""


@dataclass(frozen=True)
class IntegralResult:
    """The trapezoidal ∫y dt of one channel over the samples from ``start_ns`` to ``end_ns``.

    Attributes
    ----------
    integral : float
        ∫y dt, (unit of y)·s (m·s for a displacement).
    n : int
        Samples used.
    rate_hz : float
        Sample rate, Hz.
    start_ns, end_ns : int
        Times of the first and last sample used, integer ns (equal when n == 1; both −1 when
        n == 0). The duration T = (n − 1)/rate_hz.
    """

    integral: float
    n: int
    rate_hz: float
    start_ns: int
    end_ns: int

    @property
    def duration(self) -> float:
        """T = ∫1 dt over the samples used, s."""
        return max(self.n - 1, 0) / self.rate_hz

    def moment(self, t_ref_ns: int) -> float:
        """∫(t − t_ref) dt over the samples used (exact for the trapezoidal rule).

        Parameters
        ----------
        t_ref_ns : int
            The reference time, integer ns.

        Returns
        -------
        float
            s²; 0 for fewer than 2 samples.
        """
        if self.n < 2:
            return 0.0
        mid_minus_ref = (self.start_ns + self.end_ns - 2 * int(t_ref_ns)) * 0.5e-9
        return self.duration * mid_minus_ref

    def corrected(self, offset: float, drift: float = 0.0, t_ref_ns: int | None = None) -> float:
        """W = ∫y dt − a·T − b·∫(t − t_ref) dt for the baseline a + b(t − t_ref)
        (docs/method.md §5.1).

        Parameters
        ----------
        offset : float
            a, in units of y.
        drift : float
            b, in units of y per s.
        t_ref_ns : int, optional
            t_ref, integer ns; default ``start_ns``, where ∫(t − t_ref) dt = T²/2.

        Returns
        -------
        float
            W, (unit of y)·s.
        """
        t_ref = self.start_ns if t_ref_ns is None else t_ref_ns
        return self.integral - offset * self.duration - drift * self.moment(t_ref)


def _neumaier_add(s: np.ndarray, c: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One step of Neumaier's compensated summation, elementwise (returns new sum, compensation)."""
    t = s + v
    c = c + np.where(np.abs(s) >= np.abs(v), (s - t) + v, (v - t) + s)
    return t, c


class RunningIntegrator:
    """Streaming trapezoidal ∫y dt of ``n_channels`` channels sharing one sample grid.

    ``update`` takes a SampleBlock (one channel), a 1-D array (one channel) or a 2-D array of
    shape (n_channels, n) and returns ``self``; :attr:`value` is the live integral per channel,
    :meth:`result` the named result of one channel. Samples outside the window are counted in
    ``skipped``; ``n`` counts those integrated.

    Parameters
    ----------
    rate_hz : float
        Sample rate, Hz.
    t0_ns : int, optional
        Time of the first sample that will be fed, integer ns; needed for raw arrays with a
        window (a SampleBlock's ``start_ns`` sets it, or is checked against it).
    n_channels : int
        Channels per update.
    window : (int, int), optional
        ``(start_ns, end_ns)``, inclusive: only samples with start_ns <= t <= end_ns are
        integrated.

    Raises
    ------
    ValueError
        ``rate_hz`` not > 0 or ``n_channels`` < 1.
    """

    def __init__(
        self,
        rate_hz: float,
        t0_ns: int | None = None,
        n_channels: int = 1,
        window: tuple[int, int] | None = None,
    ) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        if n_channels < 1:
            raise ValueError(f"n_channels must be >= 1, got {n_channels}")
        self.rate_hz = float(rate_hz)
        self.n_channels = n_channels
        self.window = window
        self._t0_ns = None if t0_ns is None else int(t0_ns)
        self._fed = 0  # samples fed (absolute index of the next sample)
        self._lo = 0  # first absolute index inside the window
        self._hi: int | None = None  # last absolute index inside the window (inclusive)
        if self._t0_ns is not None:
            self._set_window_indices()
        self._tile = np.empty((n_channels, TILE))
        self._fill = 0
        self._s = np.zeros(n_channels)
        self._c = np.zeros(n_channels)
        self._first = np.zeros(n_channels)
        self._last = np.zeros(n_channels)
        self.n = 0  # samples integrated
        self.skipped = 0  # samples fed outside the window

    def _set_window_indices(self) -> None:
        if self.window is None:
            return
        w0, w1 = (int(v) for v in self.window)
        self._lo = max(0, index_at_or_after(self._t0_ns, self.rate_hz, w0))
        self._hi = index_at_or_before(self._t0_ns, self.rate_hz, w1)

    # -- feeding -----------------------------------------------------------------------------
    def update(self, x: SampleBlock | np.ndarray) -> RunningIntegrator:
        """Integrate the next samples (contiguous with the previous ones).

        Parameters
        ----------
        x : SampleBlock or numpy.ndarray
            A block of one channel, a 1-D array (one channel) or a (n_channels, n) array;
            integer arrays are converted to float64, never truncated.

        Returns
        -------
        RunningIntegrator
            ``self``.

        Raises
        ------
        DataError
            A block with more than one integrator channel, another rate, or a start not where
            the previous samples ended (gap or overlap); an array of the wrong shape; raw
            arrays to a windowed integrator without ``t0_ns``.
        """
        if isinstance(x, SampleBlock):
            block = x
            if self.n_channels != 1:
                raise DataError(
                    f"channel {block.channel!r}: a SampleBlock holds one channel, the integrator "
                    f"has {self.n_channels}")
            if abs(block.rate_hz - self.rate_hz) > 1e-9 * self.rate_hz:
                raise DataError(f"channel {block.channel!r}: rate {block.rate_hz} Hz, integrator "
                                f"expects {self.rate_hz} Hz")
            if self._t0_ns is None:
                self._t0_ns = block.start_ns
                self._set_window_indices()
            expect = sample_time_ns(self._t0_ns, self.rate_hz, self._fed)
            if abs(block.start_ns - expect) * self.rate_hz > 0.5e9:
                raise DataError(f"channel {block.channel!r}: block seq {block.seq} starts at "
                                f"{block.start_ns} ns, expected {expect} ns (gap or overlap)")
            arr = block.values[np.newaxis, :]
        else:
            arr = np.asarray(x)
            if arr.dtype != np.float64:
                arr = arr.astype(np.float64)  # integer counts must not truncate
            if arr.ndim == 1:
                if self.n_channels != 1:
                    raise DataError(f"1-D array given to an integrator of {self.n_channels} "
                                    "channels; pass shape (n_channels, n)")
                arr = arr[np.newaxis, :]
            elif arr.ndim != 2 or arr.shape[0] != self.n_channels:
                raise DataError(f"expected shape ({self.n_channels}, n), got {arr.shape}")
            if self._t0_ns is None and self.window is not None:
                raise DataError("a windowed integrator fed raw arrays needs t0_ns")
        self._feed(arr)
        return self

    def _feed(self, arr: np.ndarray) -> None:
        m = arr.shape[1]
        if m == 0:
            return
        a = self._fed
        self._fed += m
        # Restrict to the window [lo, hi] in absolute indices.
        i0 = max(self._lo - a, 0)
        i1 = m if self._hi is None else min(m, self._hi - a + 1)
        if i1 <= i0:
            self.skipped += m
            return
        self.skipped += m - (i1 - i0)
        y = arr[:, i0:i1]
        k = y.shape[1]
        if self.n == 0:
            self._first = y[:, 0].copy()
        self._last = y[:, -1].copy()
        self.n += k
        pos = 0
        if self._fill:
            take = min(TILE - self._fill, k)
            self._tile[:, self._fill:self._fill + take] = y[:, :take]
            self._fill += take
            pos = take
            if self._fill == TILE:
                self._s, self._c = _neumaier_add(self._s, self._c, self._tile.sum(axis=1))
                self._fill = 0
        nfull = (k - pos) // TILE
        if nfull:
            # Same per-row pairwise sums as the tile buffer gives (checked in the tests).
            sums = y[:, pos:pos + nfull * TILE].reshape(self.n_channels, nfull, TILE).sum(axis=2)
            s, c = self._s, self._c
            for j in range(nfull):
                s, c = _neumaier_add(s, c, sums[:, j])
            self._s, self._c = s, c
            pos += nfull * TILE
        rest = k - pos
        if rest:
            self._tile[:, :rest] = y[:, pos:]
            self._fill = rest

    # -- reading -----------------------------------------------------------------------------
    @property
    def value(self) -> np.ndarray:
        """The live ∫y dt per channel, shape (n_channels,), (unit of y)·s."""
        if self.n == 0:
            return np.zeros(self.n_channels)
        s, c = self._s, self._c
        if self._fill:
            s, c = _neumaier_add(s, c, self._tile[:, : self._fill].sum(axis=1))
        total = s + c
        return (total - 0.5 * (self._first + self._last)) / self.rate_hz

    @property
    def done(self) -> bool:
        """True once the stream has passed the end of the window."""
        return self._hi is not None and self._fed > self._hi

    def result(self, channel: int = 0) -> IntegralResult:
        """The named result of one channel.

        Parameters
        ----------
        channel : int
            Index into the channel axis.

        Returns
        -------
        IntegralResult

        Raises
        ------
        DataError
            Samples were fed as raw arrays without ``t0_ns`` (no sample times).
        """
        if self.n == 0:
            return IntegralResult(0.0, 0, self.rate_hz, -1, -1)
        if self._t0_ns is None:
            raise DataError("integrator fed raw arrays without t0_ns has no sample times")
        return IntegralResult(
            integral=float(self.value[channel]),
            n=self.n,
            rate_hz=self.rate_hz,
            start_ns=sample_time_ns(self._t0_ns, self.rate_hz, self._lo),
            end_ns=sample_time_ns(self._t0_ns, self.rate_hz, self._last_index()),
        )

    def _last_index(self) -> int:
        last = self._fed - 1
        return last if self._hi is None else min(last, self._hi)

    def results(self) -> list[IntegralResult]:
        """The named results of every channel, in channel order (as :meth:`result`)."""
        return [self.result(i) for i in range(self.n_channels)]


def integrate(
    t0_ns: int, rate_hz: float, y: np.ndarray, window: tuple[int, int] | None = None
) -> IntegralResult:
    """Batch twin of :class:`RunningIntegrator` for one channel: the trapezoidal ∫y dt,
    bit for bit the streaming result.

    Parameters
    ----------
    t0_ns : int
        Time of ``y[0]``, integer ns.
    rate_hz : float
        Sample rate, Hz.
    y : numpy.ndarray
        1-D samples.
    window : (int, int), optional
        ``(start_ns, end_ns)``, inclusive, selecting the samples integrated.

    Returns
    -------
    IntegralResult

    Raises
    ------
    DataError
        ``y`` is not 1-D.
    """
    y = np.asarray(y)
    if y.ndim != 1:
        raise DataError(f"integrate expects a 1-D array, got shape {y.shape}")
    return RunningIntegrator(rate_hz, t0_ns, 1, window).update(y).result(0)
