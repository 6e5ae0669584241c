"""The load paths of one passage for the loop's forward model (docs/method.md §7.1)."""

from __future__ import annotations

import math

import numpy as np

from pipeline.core.site.config import SiteConfig
from pipeline.sim.tracks import AxleTrack


def load_paths(site: SiteConfig, t: np.ndarray, channels: dict, quiet: np.ndarray
               ) -> tuple[list[AxleTrack], dict[str, bool]]:
    """The passage's load paths from the site and the record, one track per axle and pulse:
    position s (m) and load P (N) on the sample times t (s) from the measured ``x:``/``F:``
    channels where present, else the declared speed, entry time and axle loads (a pulse's
    force less its mean over the ``quiet`` samples). Also, per vehicle, whether its position
    is measured."""
    out: list[AxleTrack] = []
    measured: dict[str, bool] = {}
    for v in site.vehicles:
        pos = channels.get(f"x:{v.id}")
        measured[v.id] = pos is not None
        for a in v.axles:
            s = (pos - a.offset) if pos is not None else v.position(t) - a.offset
            F = channels.get(f"F:{a.id}")
            P = np.asarray(F, float) if F is not None else np.full(len(t), a.load)
            out.append(AxleTrack(a.id, v.id, np.asarray(s, float), P, v.lateral_factor,
                                 a.offset))
    for p in site.pulses:
        F = channels[p.channel]
        F = F - float(np.mean(F[quiet]))
        out.append(AxleTrack(p.id, "", np.full(len(t), p.x), F, 1.0))
    return out, measured


# The forward model's caches hold results per set of load paths. A path is identified by its
# arrays (id) and η; the cache keeps the arrays themselves, so an id cannot be reused while the
# entry lives, and a hit is confirmed by identity.

def tracks_key(tracks) -> tuple:
    """The cache key of a set of load paths (their arrays' ids and η)."""
    return tuple((id(tr.s), id(tr.P), tr.eta) for tr in tracks)


def track_arrays(tracks) -> list[tuple]:
    """The arrays a cache entry keeps for :func:`same_tracks`."""
    return [(tr.s, tr.P) for tr in tracks]


def same_tracks(arrays, tracks) -> bool:
    """True when a cache entry's kept arrays are these load paths' own."""
    return all(a is tr.s and b is tr.P for (a, b), tr in zip(arrays, tracks))


def kept(cache: dict, key, tracks, make, limit: int):
    """``make()`` kept in ``cache`` under ``key`` for these load paths (a hit confirmed by
    :func:`same_tracks`), at most ``limit`` entries: the oldest one goes first."""
    hit = cache.get(key)
    if hit is not None and same_tracks(hit[0], tracks):
        return hit[1]
    cache.pop(key, None)
    if len(cache) >= limit:
        cache.pop(next(iter(cache)))
    value = make()
    cache[key] = (track_arrays(tracks), value)
    return value


def structure_key(state) -> tuple:
    """The cache key of a model state's structure (EI, element factors, springs) and load
    paths: what the structural prediction depends on before each sensor's lag and share."""
    return (state.EI, state.el_factor.tobytes(), tuple(state.k_v), tuple(state.k_r),
            tracks_key(state.tracks))


#: How the structural parts (quasi-static, inertia, damping) scale with EI where K ∝ EI:
#: U = K⁻¹Q ∝ EI⁻¹, V = K⁻¹MU ∝ EI⁻², and the damping term's 1/ω³ ∝ EI^(−3/2).
PART_EXPONENTS = np.array([1.0, 2.0, 1.5])


def scales_with_EI(state) -> bool:
    """True when the stiffness matrix is proportional to EI: every support rigid vertically and
    free or clamped in rotation (a spring's stiffness does not scale)."""
    return all(kv is None for kv in state.k_v) and \
        all(kr is None or math.isinf(kr) for kr in state.k_r)


def parts_key(state) -> tuple:
    """The cache key of what the structural parts depend on up to their scaling with EI:
    :func:`structure_key` without EI where the structure :func:`scales_with_EI`."""
    key = structure_key(state)
    return ("scaled",) + key[1:] if scales_with_EI(state) else key
