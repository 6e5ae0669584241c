"""Shared helpers for the science tests: build small site TOML texts programmatically.

``site_text(...)`` writes a site file as text (so the tests go through the real TOML parser and
validation); ``make_site(...)`` parses it. Units are SI, as in the site files.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import pytest

from pipeline.core.site.config import SiteConfig, parse_site
from pipeline.core.threads import configure_blas_threads

# The suite computes in-process what the bridgeid commands compute in their own processes (for
# example re-identifying the golden log against the results the pipeline child logged): both
# run with the product's BLAS thread count, so the last bits agree.
configure_blas_threads()


def _value(v) -> str:
    """One TOML value."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {v!r}")


def _table(header: str, items: dict) -> list[str]:
    lines = [header]
    lines += [f"{k} = {_value(v)}" for k, v in items.items() if v is not None]
    return lines


def vehicle(vid: str, speed: float, entry_time: float, axles: Sequence[tuple[float, float]],
            lateral_factor: float = 1.0) -> dict:
    """A vehicle dict for :func:`site_text`; axles as (load N, offset m), ids vid + 'a1', …"""
    return {"id": vid, "speed": speed, "entry_time": entry_time,
            "lateral_factor": lateral_factor,
            "axles": [{"id": f"{vid}a{i + 1}", "load": float(p), "offset": float(o)}
                      for i, (p, o) in enumerate(axles)]}


def site_text(spans: Sequence[float], sensors: Sequence[dict], vehicles: Sequence[dict] = (),
              pulses: Sequence[dict] = (), *, EI: float | None = 1.0e9, mass: float = 1000.0,
              damping: float = 0.02, elements_per_span: int = 20,
              supports: Sequence[dict] | None = None, segments: Sequence[dict] = (),
              identify: dict | None = None, simulation: dict | None = None,
              name: str = "test-site") -> str:
    """A site TOML text.

    sensors: dicts with id, x (m) and optionally quantity, z; vehicles: from :func:`vehicle`;
    pulses: dicts with id, x; supports: dicts with x, kind, k_v, k_r (default rigid pins);
    segments: dicts with x_start, x_end, EI.
    """
    out = _table("[site]", {"name": name})
    out += _table("[structure]", {
        "spans": [float(s) for s in spans], "mass_per_length": float(mass),
        "EI_design": None if EI is None else float(EI), "damping_ratio": float(damping),
        "elements_per_span": int(elements_per_span)})
    for s in supports or ():
        out += _table("[[structure.supports]]", s)
    for g in segments:
        out += _table("[[structure.segments]]", g)
    for s in sensors:
        out += _table("[[sensors]]", s)
    for v in vehicles:
        out += _table("[[vehicles]]", {k: x for k, x in v.items() if k != "axles"})
        for a in v["axles"]:
            out += _table("[[vehicles.axles]]", a)
    for p in pulses:
        out += _table("[[pulses]]", p)
    if identify:
        out += _table("[identify]", identify)
    if simulation:
        out += _table("[simulation]", simulation)
    return "\n".join(out) + "\n"


def make_site(spans, sensors, vehicles=(), pulses=(), **kw) -> SiteConfig:
    """parse_site(site_text(...)), named '<test site>' in errors."""
    return parse_site(site_text(spans, sensors, vehicles, pulses, **kw), "<test site>")


def rel_err(a: float, b: float) -> float:
    """|a − b| / |b|."""
    return abs(a - b) / abs(b)


@pytest.fixture
def two_span_text() -> str:
    """A valid two-span site with one sensor per span and one two-axle truck."""
    return site_text([10.0, 12.0], [{"id": "m1", "x": 5.0}, {"id": "m2", "x": 16.0}],
                     [vehicle("T", 10.0, 1.0, [(1.0e5, 0.0), (1.5e5, 3.0)])])
