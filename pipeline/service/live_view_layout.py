"""The Foxglove layout of the live view (``docs/foxglove-layout.json`` is this for the demo site):
the panels an engineer watches during a load test, in the layout format the Foxglove app
imports (``configById`` + a split tree).

    ┌─────────────────────────────┬─────────────────────────────┐
    │ displacement per sensor     │ running ∫w dt per sensor    │
    ├──────────────┬──────────────┼─────────────────────────────┤
    │ axle loads   │ running ∫F dt│ EI per passage (combined    │
    │ on the bridge│ of the loads │ and per sensor)             │
    ├──────────────┴──┬───────────┴─────────────────────────────┤
    │ events table    │ latest result (raw message, EI ± σ)     │
    └─────────────────┴─────────────────────────────────────────┘
"""

from __future__ import annotations

import json

from pipeline.core.site.config import SiteConfig
from pipeline.service.live_view import PREFIX, channel_topic
from pipeline.stream.identifier import site_channels

FOLLOW_S = 120  # s of data the plots follow (a passage of the demo lasts about 60 s)


def _series(path: str, label: str) -> dict:
    return {"value": path, "enabled": True, "timestampMethod": "receiveTime", "label": label}


def _plot(title: str, series: list[dict], y_label: str) -> dict:
    return {"title": title, "paths": series, "showXAxisLabels": True, "showYAxisLabels": True,
            "showLegend": True, "legendDisplay": "floating", "showPlotValuesInLegend": True,
            "isSynced": True, "xAxisVal": "timestamp", "followingViewWidth": FOLLOW_S,
            "yAxisLabel": y_label}


def _split(direction: str, first, second, percent: float = 50) -> dict:
    return {"direction": direction, "first": first, "second": second,
            "splitPercentage": percent}


def layout(site: SiteConfig) -> dict:
    """The layout for a site: one series per sensor channel (topics of :mod:`live_view`)."""
    responses = site_channels(site)
    forces = sorted({c.name for d in site.devices for c in d.channels
                     if c.name.startswith("F:")})
    config = {
        "Plot!response": _plot("response per sensor (bin mean)", [
            _series(f"{channel_topic(c)}.value", c) for c in responses], "m (w:), 1 (e:)"),
        "Plot!integral": _plot("running integral ∫y dt of the passage", [
            _series(f"{PREFIX}/integral{channel_topic(c)[len(PREFIX):]}.value", f"∫{c} dt")
            for c in responses], "m s"),
        "Plot!load": _plot("axle loads on the bridge (N)", [
            _series(f"{PREFIX}/load.force", "declared loads on the bridge"),
            *[_series(f"{channel_topic(c)}.value", c) for c in forces]], "N"),
        "Plot!load_integral": _plot("running integral ∫F dt of the loads (N s)", [
            _series(f"{PREFIX}/load.integral", "∫F dt (declared)"),
            *[_series(f"{PREFIX}/integral{channel_topic(c)[len(PREFIX):]}.value", f"∫{c} dt")
              for c in forces]], "N s"),
        "Plot!ei": _plot("EI per passage (N m²)", [
            _series(f"{PREFIX}/ei.EI", "EI"),
            *[_series(f"{PREFIX}/ei/{s.id}.EI", f"EI from {s.id}") for s in site.sensors]],
            "N m²"),
        "Table!events": {"title": "events (axle hits, vehicles, faults)",
                         "topicPath": f"{PREFIX}/event"},
        "RawMessages!result": {"title": "latest result", "topicPath": f"{PREFIX}/result",
                               "diffEnabled": False, "diffMethod": "custom",
                               "diffTopicPath": "", "showFullMessageForDiff": False,
                               "expansion": "all"},
    }
    tree = _split("column",
                  _split("row", "Plot!response", "Plot!integral"),
                  _split("column",
                         _split("row", _split("row", "Plot!load", "Plot!load_integral"),
                                "Plot!ei", 66),
                         _split("row", "Table!events", "RawMessages!result", 40), 50), 40)
    return {"configById": config, "globalVariables": {}, "userNodes": {},
            "playbackConfig": {"speed": 1}, "layout": tree}


def plotted_topics(doc: dict) -> set[str]:
    """The topics a layout reads (a plot's message path up to its first field)."""
    topics = set()
    for panel in doc["configById"].values():
        for s in panel.get("paths", ()):
            topics.add(s["value"].split(".", 1)[0])
        if "topicPath" in panel:
            topics.add(panel["topicPath"])
    return topics


def layout_json(site: SiteConfig) -> str:
    """The layout as the file holds it (indented, a newline at the end)."""
    return json.dumps(layout(site), indent=2, ensure_ascii=False) + "\n"
