"""The live pipeline's series of passages: the campaign's joint fit and the environmental trend,
brought up to date after every passage whose loop was closed (docs/method.md §8 and §8.2).

``bridgeid series`` does this offline over a campaign's records; a live pipeline does it as the
passages arrive, so the engineer at the bridge sees the shared effects settle while the trucks
still run:

1. The passage joins the campaign (:func:`pipeline.loop.campaign.campaign_passage`: its forward
   model and the model its own loop accepted). The effects that belong to the bridge
   (distribution ratios per lane, end fixity, a weakened segment) are fitted jointly over the
   most recent :data:`CAMPAIGN_MAX` members (:func:`pipeline.loop.campaign.fit_campaign`), each
   passage keeping its own EI and its per-passage effects. Only when at least two members are
   there and some bridge effect is named by enough of their own loops: otherwise each passage's
   own fit stands and nothing is solved.
2. The environmental trend (:func:`pipeline.loop.trend.fit_environmental_trend`) is fitted to
   each passage's EI from the latest joint fit it was part of, else its own loop's EI.

Why the members are bounded: each keeps its forward model (a few MB at the demo's 19 000
samples), and the joint fit's cost grows with their number; the most recent passages are also
the ones that describe the bridge as it is today. Older passages keep their last joint EI in
the trend.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

SERIES_MAX = 5000  # passages kept for the environmental trend (weeks of traffic)
CAMPAIGN_MAX = 12  # most recent closed-loop passages fitted jointly


@dataclass
class _Point:
    """One diagnosed passage in the trend: EI and σ (N m²), hour of day (h), T (°C or None)."""

    label: str
    EI: float
    EI_std: float
    hour: float
    T: float | None
    deck: tuple[float, float] | None = None  # the deck's EI and σ (N m²), where known


class LiveSeries:
    """Passages in (:meth:`add`), the series' joint fit and trend out, as JSON."""

    def __init__(self, series_max: int = SERIES_MAX, campaign_max: int | None = CAMPAIGN_MAX,
                 joint_fit: bool = True):
        """campaign_max: members kept (None: all, for a log whose passages another fit takes
        as members of a larger campaign, see :attr:`members`); joint_fit=False keeps them
        without fitting after each passage."""
        self._points: deque[_Point] = deque(maxlen=series_max)
        self._members: deque = deque(maxlen=campaign_max)  # CampaignPassage
        self._joint = joint_fit

    @property
    def members(self) -> list:
        """The closed-loop passages kept (:class:`pipeline.loop.campaign.CampaignPassage`,
        labelled ``passage N``), oldest first."""
        return list(self._members)

    def add(self, label: str, diagnosis, EI: float, EI_std: float, hour: float,
            temperature: float | None, lane_y: float | None,
            deck: tuple[float, float] | None = None) -> dict:
        """Add a passage's diagnosis (:class:`pipeline.loop.diagnose.Diagnosis`, its loop's
        ``EI``/``EI_std`` in N m²); returns ``{"campaign": …, "environmental_trend": …}`` for
        its result (each None when there is not enough to fit)."""
        from pipeline.loop.campaign import campaign_passage

        point = _Point(label, float(EI), float(EI_std), float(hour), temperature,
                       None if deck is None else (float(deck[0]), float(deck[1])))
        self._points.append(point)
        # The JSON of the diagnosis is made already: the model's caches may go.
        self._members.append(campaign_passage(label, diagnosis, lane_y))
        campaign = self._joint_fit()
        return {"campaign": campaign, "environmental_trend": self._trend()}

    def _joint_fit(self) -> dict | None:
        from pipeline.loop.campaign import candidates, fit_campaign

        members = [cp for cp in self._members if not cp.unexplained]
        if not self._joint or len(members) < 2 or not candidates(members)[0]:
            return None
        try:
            cf = fit_campaign(list(self._members))
        except ValueError as exc:  # nothing left to fit jointly
            return {"error": str(exc)}
        joint = dict(zip(cf.labels, zip(cf.EI, cf.EI_std, cf.decks)))
        for p in self._points:
            if p.label in joint:
                EI, sd, deck = joint[p.label]
                p.EI, p.EI_std = float(EI), float(sd)
                p.deck = (float(deck[0]["EI"]), float(deck[0]["EI_std"])) if deck else None
        return cf.to_json()

    def _trend(self) -> dict | None:
        from pipeline.loop.trend import fit_environmental_trend

        if len(self._points) < 4:
            return None
        # The deck's EI where every passage has it (gauge lines across the width: the
        # load's share of each line, which moves with the lane, is integrated out), else the
        # line EI of every passage: one quantity for the whole trend.
        on_deck = all(p.deck is not None for p in self._points)
        EI = np.array([p.deck[0] if on_deck else p.EI for p in self._points])
        sd = np.array([p.deck[1] if on_deck else p.EI_std for p in self._points])
        use_T = all(p.T is not None for p in self._points)
        try:
            fit = fit_environmental_trend(
                EI, sd, temperature=np.array([p.T for p in self._points], dtype=float)
                if use_T else None,
                hours=None if use_T else np.array([p.hour for p in self._points]))
        except ValueError as exc:
            return {"name": "environmental_trend", "error": str(exc)}
        return {**fit.to_json(), "EI_quantity": "deck" if on_deck else "line"}
