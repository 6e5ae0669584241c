"""The decay detector's reference (:mod:`pipeline.stream.detect.detector`, step 1): mean μ and standard
deviation σ (ddof 1) per response channel of the last ``pre`` samples, and the cheap, certified
stand-in that lets the detector take one every ``ref`` samples without computing it.

Why a stand-in: the exact reference costs four passes over ``pre`` samples of every channel at
every refresh (five times the data in between, for 5 s windows taken every 1 s) — more than
everything else the detector does while idle — and while idle it is only needed to tell that a
block is calm (no sample with ``d² > k_on²``). :class:`ChunkStats` summarises each stretch of
``g`` samples once (a centre c: 0, or its first sample where the raw sums would lose the bound's
tightness; ``Σ(x − c)``, ``Σ(x − c)²``);
:func:`certified_bounds` turns the summaries of a window into sample bounds (lo, hi) that are *proven* to lie inside the bounds
the exact reference would give, from standard floating-point error bounds:

- the exact window mean x̄ = Σ_b (g·c_b + S_b)/n, S_b = Σ(x − c_b) known to within the
  summation error of s_b; numpy's μ = fl(Σx)/n is within ``(n+2)·u·max|x|`` of x̄;
- the window's sum of squares about *any* centre is ≥ Σ_b SS_b (the within-chunk sums,
  SS_b = Σ(x − c_b)² − S_b²/g), so numpy's σ ≥ sqrt(Σ_b SS_b/(n − 1))·(1 − (n+16)u);
- a sample y with |y − μ| ≤ k_on·σ·(1 − 4u) has fl(d)² ≤ fl(k_on²).

u = 2⁻⁵³. Every bound is widened by a factor 2 and a few u more than the analysis needs, so the
rounding of evaluating the bounds themselves is covered. A block inside the certified bounds is
calm under the exact reference; any other block makes the detector compute the exact reference
(:func:`reference_stats`, bit for bit what numpy's mean/std give) and decide per sample.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.stream.ring import RingBuffer

U = 2.0**-53
"""Unit roundoff of float64."""
MAX_CHUNKS = 64
"""A window of more chunks than this is not summarised (the stand-in would cost too much)."""


def reference_stats(window: np.ndarray, sigma_floor: float,
                    overwrite: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (ddof 1) per row of a C-contiguous (channels, pre) window; σ floored > 0.

    The same operations as ``window.mean(axis=1)`` and ``window.std(axis=1, ddof=1)``, so the
    same bits, without computing the mean twice; ``overwrite`` lets the window hold the
    deviations (no temporary of the window's size).
    """
    n = window.shape[1]
    mu = np.add.reduce(window, axis=1) / n
    dev = np.subtract(window, mu[:, None], out=window if overwrite else None)
    np.multiply(dev, dev, out=dev)
    sig = np.maximum(np.sqrt(np.add.reduce(dev, axis=1) / (n - 1)), sigma_floor)
    return mu, np.where(sig > 0, sig, np.finfo(np.float64).tiny)


class Reference:
    """One reference, taken at sample ``start`` over samples ``start − pre … start − 1``.

    ``mu``/``sig`` are None until computed (:meth:`pipeline.stream.detect.detector.DecayDetector`
    computes them from its ring when needed); ``lo``/``hi`` are the per-channel calm bounds,
    certified ones before, exact ones (characteristic.onset_bounds) after. ``until``: start of the
    next reference taken (None while none is).
    """

    __slots__ = ("hi", "lo", "mu", "sig", "start", "until")

    def __init__(self, start: int, lo: np.ndarray | None, hi: np.ndarray | None) -> None:
        self.start = start
        self.mu: np.ndarray | None = None
        self.sig: np.ndarray | None = None
        self.lo, self.hi = lo, hi
        self.until: int | None = None


class ChunkStats:
    """Per-channel summaries of the chunks of ``g`` samples (chunk j: samples j·g … j·g+g−1)
    that tile a reference window of ``k`` chunks, kept in k slots (chunk j in slot j mod k), so
    the window taken at a multiple of g is always all the slots.

    Each chunk is reduced, when first needed, to the terms :meth:`bounds` adds up (module
    docstring): a lower bound of its within-chunk sum of squares, its sum g·c + S, the error
    bound of that sum, and a bound of its largest |x|.
    """

    def __init__(self, n_channels: int, g: int, k: int) -> None:
        self.g, self.k = g, k
        self._terms = np.zeros((4, n_channels, k))  # ss_lo, g·c + s, error of it, max |x|
        self._held = [-1] * k  # chunk index held in each slot
        self._ones = np.ones(g)
        self._scratch = np.empty((n_channels, 1, g))  # deviations of one chunk
        # Summation error factor of one chunk, doubled.
        self._gam = 2.0 * (g + 8) * U * 1.01 + 32 * U

    def bounds(self, ring: RingBuffer, stop: int, k_on: float,
               sigma_floor: float) -> tuple[np.ndarray, np.ndarray]:
        """Certified calm bounds (lo, hi) of the reference over the k chunks before sample
        ``stop`` (a multiple of g), summarising from the ring the chunks not held yet."""
        g, k = self.g, self.k
        j1 = stop // g
        missing = [j for j in range(j1 - k, j1) if self._held[j % k] != j]
        if missing:
            self._summarise(ring, missing[0], j1)
        return certified_bounds(self._terms, k * g, k_on, sigma_floor)

    def _summarise(self, ring: RingBuffer, j0: int, j1: int) -> None:
        g, kk = self.g, j1 - j0
        x = ring.view_range(j0 * g, j1 * g)  # read in place: no copy of the window
        if x is None:
            x = ring.copy_range(j0 * g, j1 * g)
        x = x.reshape(x.shape[0], kk, g)
        # Centre c = 0 first: the raw sums Σx (a BLAS product with ones) and Σx² (a fused
        # einsum) cost two passes and no subtraction. They lose the bound's tightness only
        # where |x| ≫ σ (the loss is ≈ 3·gam·Σx² against an SS of ≈ g·σ²); there the chunk is
        # summarised about its first sample instead. Either centre gives certified terms.
        s = x @ self._ones
        q = np.einsum("ijk,ijk->ij", x, x)
        if not self._tight_at_zero(q, s):
            c = x[:, :, 0].copy()
            out = self._scratch if kk == 1 else np.empty(x.shape)
            dev = np.subtract(x, c[:, :, None], out=out)
            s = dev @ self._ones
            q = np.einsum("ijk,ijk->ij", dev, dev)
        else:
            c = None
        self._store_terms(j0, j1, c, s, q)

    def _tight_at_zero(self, q: np.ndarray, s: np.ndarray) -> bool:
        """Whether the raw sums (centre 0) keep every channel's SS bound within 10⁻³ of its
        value. The error terms of :meth:`_store_terms` are below 5.02·gam·q (|s| ≤ √(g·q)),
        so it is enough that SS = q − s²/g ≥ 5020·gam·q."""
        return bool(np.all(s * s <= q * (self.g * (1.0 - 5020.0 * self._gam))))

    def _store_terms(self, j0: int, j1: int, c: np.ndarray | None, s: np.ndarray,
                     q: np.ndarray) -> None:
        """The terms of chunks j0 … j1 − 1 from their sums about the centre c (None: 0),
        S = Σ(x − c) ≈ s and Σ(x − c)² ≈ q, with the error bounds of the module docstring."""
        g, k, gam = self.g, self.k, self._gam
        one = j1 - j0 == 1
        # One chunk is written straight into its slot; several go through a temporary.
        t = self._terms[:, :, j0 % k] if one else np.empty((4,) + s.shape)
        if one:
            s, q = s[:, 0], q[:, 0]
            c = None if c is None else c[:, 0]
        rt = np.sqrt(q * (1.0 + 2.0 * gam))  # ≥ sqrt(Σ(x − c)²) ≥ max |x − c|
        err_s = rt * (gam * math.sqrt(g))  # ≥ gam · Σ|x − c| (Cauchy–Schwarz)
        abs_s = np.abs(s)
        s_hi = abs_s + err_s  # ≥ |S|, S = Σ(x − c) exactly
        np.maximum(q * (1.0 - gam) - s_hi * s_hi / g, 0.0, out=t[0])  # ≤ SS of the chunk
        if c is None:
            t[1] = s
            np.add(err_s, ((k + 4) * U) * abs_s, out=t[2])
            t[3] = rt
        else:
            abs_c = np.abs(c)
            np.add(g * c, s, out=t[1])
            np.add(err_s, ((k + 4) * U) * (g * abs_c + abs_s), out=t[2])
            np.add(abs_c, rt, out=t[3])
        if not one:
            self._terms[:, :, np.arange(j0, j1) % k] = t
        for j in range(j0, j1):
            self._held[j % k] = j


def certified_bounds(terms: np.ndarray, n: int, k_on: float,
                     sigma_floor: float) -> tuple[np.ndarray, np.ndarray]:
    """Calm bounds (lo, hi) per channel, inside those of the exact reference of the n-sample
    window whose chunk terms (:class:`ChunkStats`; shape (4, channels, chunks)) are given.

    Module docstring: σ_lo = sqrt(Σ ss_lo/(n − 1))·(1 − 2(n+16)u) ≤ σ; x̄ = Σ(g·c + s)/n with
    error e_x; |μ − x̄| ≤ E_μ; hi = x̄ + r, lo = x̄ − r with r = k_on·σ_lo·(1 − 16u) − E_μ −
    slack, slack = 8u·(|x̄| + k_on·σ_lo + E_μ) for the rounding of these few operations
    (folded into the factors below). max |x| over the window is bounded by the sum of the
    chunks' bounds. Units of the samples; NaN bounds (never calm) where they are not finite.
    """
    k = terms.shape[2]
    sums = np.add.reduce(terms, axis=2)  # Σ ss_lo, Σ(g·c + s), error of it, ≥ max |x|
    ss, total = sums[0], sums[1]
    # σ_lo, with the factor (1 − 2(n+16)u) squared inside the root and 8u more for the
    # rounding of that product of constants.
    f_sig = ((1.0 - (k + 4) * U) / (n - 1)) * (1.0 - 2.0 * (n + 16) * U) ** 2 * (1.0 - 8.0 * U)
    sig_lo = np.sqrt(ss * f_sig)
    if sigma_floor > 0:
        sig_lo = np.maximum(sig_lo, sigma_floor)
    xbar = total / n
    abs_x = np.abs(xbar)
    # E_μ·(1 + 8u) + 8u·|x̄| = a_err·err + a_big·big + a_x·|x̄|; the two first in one product.
    a = np.array([0.0, 0.0, (2.0 / n) * (1.0 + 8.0 * U),
                  (2.0 * (n + 2) * 1.01 * U + 16.0 * U) * (1.0 + 8.0 * U)])
    e = np.dot(a, sums)
    e += abs_x * (16.0 * U * (1.0 + 8.0 * U) + 8.0 * U)
    r = sig_lo * (k_on * (1.0 - 16.0 * U) * (1.0 - 8.0 * U))
    r -= e
    hi, lo = xbar + r, xbar - r
    # One product tells that every bound is finite (NaN and ±inf propagate; a finite
    # product that overflows only takes the elementwise test).
    if not math.isfinite(float(np.dot(hi, lo))):
        bad = ~np.isfinite(hi + lo)
        hi, lo = np.where(bad, np.nan, hi), np.where(bad, np.nan, lo)
    return lo, hi


def chunk_size(pre: int, ref: int) -> int | None:
    """Chunk length that tiles every reference window (start a multiple of ref, length pre),
    or None when a window would need more than MAX_CHUNKS of them."""
    g = math.gcd(pre, ref)
    return g if pre // g <= MAX_CHUNKS else None
