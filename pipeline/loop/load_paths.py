"""The load paths of one passage for the loop's forward model (docs/method.md §7.1)."""

from __future__ import annotations

import numpy as np

from pipeline.core.config import SiteConfig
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
            s = (pos - a.offset) if pos is not None else v.speed * (t - v.entry_time) - a.offset
            F = channels.get(f"F:{a.id}")
            P = np.asarray(F, float) if F is not None else np.full(len(t), a.load)
            out.append(AxleTrack(a.id, v.id, np.asarray(s, float), P, v.lateral_factor,
                                 a.offset))
    for p in site.pulses:
        F = channels[p.channel]
        F = F - float(np.mean(F[quiet]))
        out.append(AxleTrack(p.id, "", np.full(len(t), p.x), F, 1.0))
    return out, measured
