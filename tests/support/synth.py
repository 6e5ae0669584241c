"""Synthetic passage records for the streaming tests and benchmark (not a structural model).

Each passage is a quasi-static bump ``A_k·sin(π (t − t_in)/T_c)`` while the vehicle is on the
structure (duration T_c), a forced vibration at f1 during the crossing, and after it leaves a free
vibration ``A_free·exp(−ζ ω1 τ)·sin(ω1 τ)`` (τ = time since leaving), plus seeded white noise σ
and a per-channel offset. The true decay time for a threshold ``level`` on the free vibration
amplitude (largest channel) is ``t_out + ln(A_free/level)/(ζ ω1)`` (:meth:`SynthPassage.decay_time`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SynthPassage:
    """One vehicle: enters at ``t_in`` s, crosses in ``t_cross`` s; ``amp`` quasi-static peak of
    the largest (last) response channel (units of the channel); ``free`` free-vibration amplitude as a fraction of amp;
    ``load`` force-channel level while on the structure, N."""

    t_in: float
    t_cross: float
    amp: float = 5e-3
    free: float = 0.3
    load: float = 1e5

    @property
    def t_out(self) -> float:
        return self.t_in + self.t_cross

    def decay_time(self, level: float, f1_hz: float, zeta: float) -> float:
        """Time (s) at which the free-vibration amplitude of the largest channel falls to
        ``level``."""
        a0 = self.free * self.amp
        if a0 <= level:
            return self.t_out
        return self.t_out + math.log(a0 / level) / (zeta * 2 * math.pi * f1_hz)


@dataclass(frozen=True)
class SynthRecord:
    """A synthetic record: ``channels[name]`` sampled at ``rate_hz`` from ``t0_ns``."""

    t0_ns: int
    rate_hz: float
    channels: dict[str, np.ndarray]
    passages: tuple[SynthPassage, ...]


def synth_record(
    seed: int,
    duration_s: float,
    passages: Sequence[SynthPassage] = (),
    *,
    rate_hz: float = 1000.0,
    f1_hz: float = 3.0,
    zeta: float = 0.02,
    sigma: float = 1e-4,
    n_response: int = 2,
    force: bool = False,
    t0_ns: int = 1_700_000_000_000_000_000,
) -> SynthRecord:
    """Build a record of ``n_response`` displacement channels ``w:s<k>`` (channel k carries
    (k+1)/n_response of the amplitude) and optionally a force channel ``F:T1``."""
    rng = np.random.default_rng(seed)
    n = round(duration_s * rate_hz)
    t = np.arange(n) / rate_hz
    w1 = 2 * math.pi * f1_hz
    shape = np.zeros(n)
    load = np.zeros(n)
    for p in passages:
        on = (t >= p.t_in) & (t < p.t_out)
        shape[on] += p.amp * np.sin(math.pi * (t[on] - p.t_in) / p.t_cross)
        shape[on] += 0.1 * p.amp * np.sin(w1 * (t[on] - p.t_in))
        after = t >= p.t_out
        tau = t[after] - p.t_out
        shape[after] += p.free * p.amp * np.exp(-zeta * w1 * tau) * np.sin(w1 * tau)
        load[on] += p.load
    channels = {}
    for k in range(n_response):
        channels[f"w:s{k}"] = (k + 1) / n_response * shape + 1e-3 * k + sigma * rng.standard_normal(n)
    if force:
        channels["F:T1"] = load + 50.0 * rng.standard_normal(n)
    return SynthRecord(t0_ns, rate_hz, channels, tuple(passages))
