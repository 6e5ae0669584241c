"""The decay detector's reference (:mod:`pipeline.stream.detect`, step 1): mean μ and standard
deviation σ (ddof 1) per response channel of the last ``pre`` samples, and the cheap, certified
stand-in that lets the detector take one every ``ref`` samples without computing it.

Why a stand-in: the exact reference costs four passes over ``pre`` samples of every channel at
every refresh (five times the data in between, for 5 s windows taken every 1 s) — more than
everything else the detector does while idle — and while idle it is only needed to tell that a
block is calm (no sample with ``d² > k_on²``). :class:`ChunkStats` summarises each stretch of
``g`` samples once (a centre c, its first sample; ``Σ(x − c)``, ``Σ(x − c)²``);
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

    ``mu``/``sig`` are None until computed (:meth:`pipeline.stream.detect.DecayDetector`
    computes them from its ring when needed); ``lo``/``hi`` are the per-channel calm bounds,
    certified ones before, exact ones (detect_cf.onset_bounds) after. ``until``: start of the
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
        self._held = np.full(k, -1)  # chunk index held in each slot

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
        g, k, kk = self.g, self.k, j1 - j0
        x = ring.copy_range(j0 * g, j1 * g)
        x = x.reshape(x.shape[0], kk, g)
        # Centre c: each chunk's first sample (any centre is valid; a near one keeps the bound
        # tight), so no pass for the chunk mean. The error bounds hold for any summation
        # order, so Σ(x − c)² may be a fused einsum.
        c = x[:, :, 0].copy()
        dev = np.subtract(x, c[:, :, None], out=x)
        s = np.add.reduce(dev, axis=2)
        q = np.einsum("ijk,ijk->ij", dev, dev)
        gam = 2.0 * (g + 8) * U * 1.01 + 32 * U  # summation error factor of one chunk, doubled
        rt = np.sqrt(q * (1.0 + 2.0 * gam))  # ≥ sqrt(Σ(x − c)²) ≥ max |x − c|
        root = rt * math.sqrt(g)  # ≥ Σ|x − c| (Cauchy–Schwarz)
        abs_s = np.abs(s)
        s_hi = abs_s + gam * root  # ≥ |S|, S = Σ(x − c) exactly
        abs_c = np.abs(c)
        terms = np.empty((4,) + c.shape)
        np.maximum(q * (1.0 - gam) - s_hi * s_hi / g, 0.0, out=terms[0])  # ≤ SS of the chunk
        np.add(g * c, s, out=terms[1])
        np.add(gam * root, ((k + 4) * U) * (g * abs_c + abs_s), out=terms[2])
        np.add(abs_c, rt, out=terms[3])
        if kk == 1:
            self._terms[:, :, j0 % k] = terms[:, :, 0]
        else:
            slots = np.arange(j0, j1) % k
            self._terms[:, :, slots] = terms
        self._held[np.arange(j0, j1) % k] = np.arange(j0, j1)


def certified_bounds(terms: np.ndarray, n: int, k_on: float,
                     sigma_floor: float) -> tuple[np.ndarray, np.ndarray]:
    """Calm bounds (lo, hi) per channel, inside those of the exact reference of the n-sample
    window whose chunk terms (:class:`ChunkStats`; shape (4, channels, chunks)) are given.

    Module docstring: σ_lo = sqrt(Σ ss_lo/(n − 1))·(1 − 2(n+16)u) ≤ σ; x̄ = Σ(g·c + s)/n with
    error e_x; |μ − x̄| ≤ E_μ; hi = x̄ + r, lo = x̄ − r with r = k_on·σ_lo·(1 − 16u) − E_μ −
    slack. Units of the samples; NaN bounds (never calm) where they are not finite.
    """
    k = terms.shape[2]
    ss, total, err = np.add.reduce(terms[:3], axis=2)
    big = np.maximum.reduce(terms[3], axis=1)  # ≥ max |x| over the window
    sig_lo = np.sqrt(ss * ((1.0 - (k + 4) * U) / (n - 1))) * (1.0 - 2.0 * (n + 16) * U)
    if sigma_floor > 0:
        sig_lo = np.maximum(sig_lo, sigma_floor)
    xbar = total / n
    abs_x = np.abs(xbar)
    e_mu = err * (2.0 / n) + big * (2.0 * (n + 2) * 1.01 * U + 16.0 * U) + abs_x * (16.0 * U)
    w = sig_lo * (k_on * (1.0 - 16.0 * U))
    r = w - e_mu - (abs_x + w + e_mu) * (8.0 * U)
    hi, lo = xbar + r, xbar - r
    if not np.isfinite(hi + lo).all():
        bad = ~np.isfinite(hi + lo)
        hi, lo = np.where(bad, np.nan, hi), np.where(bad, np.nan, lo)
    return lo, hi


def chunk_size(pre: int, ref: int) -> int | None:
    """Chunk length that tiles every reference window (start a multiple of ref, length pre),
    or None when a window would need more than MAX_CHUNKS of them."""
    g = math.gcd(pre, ref)
    return g if pre // g <= MAX_CHUNKS else None
