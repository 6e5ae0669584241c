"""One recorded passage, analysed as ``bridgeid identify`` does it: axle hits (measured speed and
entry time, when the record has ``h:`` columns), the identification, and the closed loop.

``bridgeid identify`` and every passage of ``bridgeid series`` go through :func:`analyse`, so a
campaign's passages are identified exactly as one would be alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from pipeline.core.site.config import SiteConfig
from pipeline.identification.axle_hits import AxleHitMeasurement, measure_vehicles
from pipeline.identification.integrals import Window
from pipeline.identification.record import Identification, identify_passage
from pipeline.loop.diagnose import Diagnosis


@dataclass(frozen=True)
class PassageAnalysis:
    """The analysis of one record, as returned by :func:`analyse`.

    Attributes
    ----------
    site : SiteConfig
        The site with the vehicles as the axle hits measured them (the declared site when the
        record has no ``h:`` columns).
    hits : AxleHitMeasurement or None
        The axle-hit measurement; None without ``h:`` columns.
    ident : Identification
        The identification (EI in N·m²).
    diag : Diagnosis or None
        The closed loop's diagnosis; None when the loop was not run.
    notes : tuple of str
        Why the loop was not run on a long record (:mod:`pipeline.loop.record_budget`);
        empty otherwise.
    """

    site: SiteConfig
    hits: AxleHitMeasurement | None
    ident: Identification
    diag: Diagnosis | None
    notes: tuple[str, ...] = ()

    @property
    def EI(self) -> float:
        """The passage's EI, N·m²: after the loop when it was closed, else as identified."""
        return self.diag.EI_after if self.diag is not None else self.ident.EI

    @property
    def EI_std(self) -> float:
        """The standard uncertainty of :attr:`EI`, N·m²."""
        return self.diag.EI_std if self.diag is not None else self.ident.EI_std

    def to_json(self) -> dict:
        """The JSON report.

        Returns
        -------
        dict
            The identification's keys, the diagnosis's (when the loop was closed),
            ``axle_hits`` (a list, or None without hits), ``analysis_notes`` (list of str), and
            ``findings`` with the axle hits' findings appended.
        """
        out = self.ident.to_json()
        if self.diag is not None:
            out.update(self.diag.to_json())
        out["axle_hits"] = self.hits.to_json() if self.hits is not None else None
        out["analysis_notes"] = list(self.notes)
        if self.hits is not None:
            out["findings"] = out["findings"] + [f.to_json() for f in self.hits.findings()]
        return out

    def text(self, source: str = "") -> str:
        """The text ``bridgeid identify`` prints.

        Parameters
        ----------
        source : str
            The record's name, shown in the heading.

        Returns
        -------
        str
            The identification summary, the axle hits' lines and findings, the notes, and the
            diagnosis, one per line.
        """
        from pipeline.app.summary import format_identification
        from pipeline.loop.diagnose import format_diagnosis

        after = (self.diag.EI_after, self.diag.EI_std) if self.diag is not None else None
        lines = [format_identification(self.site, self.ident, source=source, after=after)]
        if self.hits is not None:
            lines += self.hits.lines()
            lines += [f"finding: {f.text}" for f in self.hits.findings()]
        lines += [f"note: {n}" for n in self.notes]
        if self.diag is not None:
            lines.append(format_diagnosis(self.diag))
        return "\n".join(lines)


def _measured_sources(site: SiteConfig, sources: dict[str, str],
                      hits: AxleHitMeasurement) -> dict[str, str]:
    """The loads' sources with the speed the axle hits measured said as such: the vehicles
    were placed on the hits' speed (and speed change), not the declared one."""
    timed = {v.vehicle for v in hits.vehicles}
    axles = {a.id for v in site.vehicles if v.id in timed for a in v.axles}
    words = {"declared speed": "measured speed (axle hits)",
             "speed profile": "measured speed profile (axle hits)"}
    out = {}
    for ident, src in sources.items():
        if ident in axles:
            load, _, position = src.rpartition(", ")
            src = f"{load}, {words.get(position, position)}" if load else src
        out[ident] = src
    return out


def analyse(site: SiteConfig, t: np.ndarray, channels: dict[str, np.ndarray], *,
            window: Window | None = None, diagnose: bool = True,
            hit_times: dict[str, tuple[np.ndarray, float]] | None = None) -> PassageAnalysis:
    """Analyse one recorded passage: measure the vehicles from axle hits (if any), identify,
    and close the loop.

    When axle hits are present, ``EI_std`` also carries their timing uncertainty, added in
    quadrature to the noise's.

    Parameters
    ----------
    site : SiteConfig
        The declared site.
    t : numpy.ndarray
        Sample times, s, strictly increasing.
    channels : dict of str to numpy.ndarray
        The record's columns on ``t`` (``w:`` in m, ``e:`` strain, ``F:`` in N, ``x:`` in m,
        ``h:`` axle-detector flags).
    window : Window, optional
        The integration window, s; default: found in the data
        (:func:`pipeline.identification.window.find_window`).
    diagnose : bool
        Close the loop (:func:`pipeline.loop.diagnose.diagnose`); it is skipped, with a note,
        for a record over the loop's sample budget.
    hit_times : dict of str to (numpy.ndarray, float), optional
        Per ``h:`` channel, the hits' arrival times (s, on ``t``) and the detector's own
        sample interval (s), for detectors recorded on a finer grid (``Record.hits``).

    Returns
    -------
    PassageAnalysis

    Raises
    ------
    DataError
        Axle hits that do not match the declared detectors or vehicles, or a record the
        identification cannot use (see :func:`identify_passage`).
    IdentifiabilityError
        The declared parameters cannot be identified from the record.
    """
    hits = measure_vehicles(site, t, channels, hit_times)
    if hits is not None:
        site = hits.site
    ident = identify_passage(site, t, channels, window=window)
    if hits is not None:
        ident = replace(ident, load_sources=_measured_sources(site, ident.load_sources,
                                                              hits))
        # W₀ ∝ the time the loads spend on the bridge: the measured timing's uncertainty
        # enters EI one to one, beside the noise (independent, so in quadrature).
        rel = hits.EI_rel_std(site.structure.length)
        ident = replace(ident, EI_std=float(math.hypot(ident.EI_std, ident.EI * rel)),
                        notes=[*ident.notes, (f"EI_std includes the axle hits' timing: "
                               f"{rel:.2e} relative (the vehicles' speed over the bridge)")])
    diag, notes = None, ()
    if diagnose:
        from pipeline.loop.diagnose import diagnose as close_loop
        from pipeline.loop.record_budget import budget_note

        # A record over the loop's budget is identified, not diagnosed, and says so.
        note = budget_note(len(t))
        notes = (note,) if note else ()
        if not note:
            diag = close_loop(site, t, channels, ident,
                              timing=hits.timing() if hits is not None else None)
    return PassageAnalysis(site, hits, ident, diag, notes)
