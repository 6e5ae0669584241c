"""The FE model of a site: its structure meshed with the sensors, pulses and segment ends as nodes."""

from __future__ import annotations

import functools

from pipeline.core.site.config import SiteConfig, Structure
from pipeline.structure.beam import Beam, build_beam


def site_beam(site: SiteConfig, EI: float | None = None, *, extra_points=()) -> Beam:
    """The FE model with sensors, pulses and segment ends as nodes (EI default: design or 1)."""
    points = tuple(s.x for s in site.sensors) + tuple(p.x for p in site.pulses) + tuple(
        extra_points)
    return structure_beam(site.structure, points, EI)


@functools.lru_cache(maxsize=64)
def structure_beam(st: Structure, points: tuple[float, ...], EI: float | None = None) -> Beam:
    """The FE model of a structure with the given points as nodes, EI (N m²) scaling the
    design stiffness (default: the design EI, or 1). Cached: the live pipeline asks for the same
    model at every passage, and Beam is immutable."""
    EI = EI if EI is not None else (st.EI_design or 1.0)
    scale = EI / (st.EI_design or EI)
    return build_beam(
        list(st.spans), EI, st.mass_per_length, list(st.supports),
        elements_per_span=st.elements_per_span, points=list(points),
        segment_EI=[(g.x_start, g.x_end, g.EI * scale) for g in st.segments],
    )
