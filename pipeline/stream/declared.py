"""Declared against measured in the streaming pipeline: the axle detectors' speed.

:meth:`PassagePipeline.passage_site <pipeline.stream.identifier.PassagePipeline.passage_site>`
replaces a declared vehicle's speed with the one its axle detectors measured before the passage
is identified, so the identification itself never sees the declared value. Here the two are
compared, as ``pipeline/identify/findings.py`` compares a measured track with the site file: a
discrepancy beyond ``K_SIGMA`` standard uncertainties of the measured speed and beyond
``DECLARED_REL`` of the declared one is a ``speed`` finding.
"""

from __future__ import annotations

from pipeline.core.config import Vehicle
from pipeline.identify.findings import DECLARED_REL, K_SIGMA, Finding


def detector_speed_findings(declared: tuple[Vehicle, ...], placed: tuple[Vehicle, ...],
                            speed_rel_std: float) -> list[Finding]:
    """Findings for the vehicles whose speed the detectors measured (``placed``, m/s, as
    passage_site set them) against the site file's (``declared``); ``speed_rel_std``: the
    measured speed's relative standard uncertainty (PassagePipeline.speed_uncertainty). A
    vehicle without a detector event keeps its declared speed and gives no finding."""
    out = []
    for d, p in zip(declared, placed):
        std = abs(p.speed) * speed_rel_std
        diff = abs(p.speed - d.speed)
        if p.speed != d.speed and diff > K_SIGMA * std and diff > DECLARED_REL * abs(d.speed):
            out.append(Finding(
                "speed", d.id, d.speed, p.speed, std, "m/s",
                f"vehicle {d.id}: speed {p.speed:.3f} ± {std:.2g} m/s (axle detectors), "
                f"declared {d.speed:g} m/s"))
    return out
