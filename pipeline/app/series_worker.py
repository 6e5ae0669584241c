"""One manifest row's work for ``bridgeid series``, run in a worker process (a local spawn pool)
or on a Dask worker: a plain function of a picklable job returning JSON-ready dicts.

A CSV row is one passage, analysed as ``bridgeid identify`` does it (:mod:`pipeline.app.passage`)
on the site restricted to the row's vehicle; a log row is every passage of the log, re-identified
through the streaming pipeline (:func:`replay.reidentify.reidentify`). A passage that cannot be
identified is returned as ``status = "failed"`` with its reason; nothing here raises for bad data.

This module imports numpy and the science lazily so that :func:`init_worker` can limit the BLAS
threads before they start (a pool of N processes must not run N × cores threads).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

CAMPAIGN_KEY = "_campaign_passage"


@dataclass(frozen=True)
class SeriesJob:
    """One manifest row: ``line`` in the manifest, ``file`` (absolute path), ``name`` as
    written, ``start`` (ISO UTC) and ``vehicle`` for a CSV record (None for a log), ``T`` (°C)
    or None; the campaign's site as TOML text (with its path) and whether to close the loop."""

    line: int
    file: str
    name: str
    start: str | None
    vehicle: str | None
    T: float | None
    site_text: str
    site_path: str
    diagnose: bool


def init_worker() -> None:
    """Process-pool initializer: one BLAS/OpenMP thread per worker process."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def run_job(job: SeriesJob) -> list[dict]:
    """The passage(s) of one row, each a dict: file, line, start, vehicle, status, reason,
    time (ISO UTC), hour (UTC), T and its source, then the passage's own report."""
    from pipeline.core.errors import BridgeidError

    try:
        if job.file.lower().endswith(".mcap"):
            return _log_passages(job)
        return [_csv_passage(job)]
    except BridgeidError as exc:
        return [_failed(job, str(exc))]
    except Exception as exc:  # noqa: BLE001 - one bad file must not end a year's re-analysis
        return [_failed(job, f"internal error: {type(exc).__name__}: {exc}")]


def _head(job: SeriesJob) -> dict:
    return {"file": job.name, "line": job.line, "start": job.start, "vehicle": job.vehicle}


def failed_job(job: SeriesJob, reason: str) -> list[dict]:
    """The row's result when its worker could not return one (a process or task lost)."""
    return [_failed(job, reason)]


def _failed(job: SeriesJob, reason: str, **extra) -> dict:
    return {**_head(job), "status": "failed", "reason": reason, **extra}


def _when(moment: datetime) -> dict:
    return {"time": moment.isoformat().replace("+00:00", "Z"),
            "hour": moment.hour + moment.minute / 60 + (moment.second
                                                        + moment.microsecond / 1e6) / 3600}


def _csv_passage(job: SeriesJob) -> dict:
    from dataclasses import replace

    import numpy as np

    from pipeline.app.passage import analyse
    from pipeline.core.daqfiles import read_record
    from pipeline.core.site.config import parse_site

    site = parse_site(job.site_text, job.site_path, check_files=False)
    site = replace(site, vehicles=tuple(v for v in site.vehicles if v.id == job.vehicle))
    rec = read_record(job.file, site.imports)  # the campaign's DAQ file, as identify reads it
    if job.start is None and rec.start is None:
        return _failed(job, "no start time: give it in the manifest's start column (the "
                       "record has no time stamps of its own)")
    done = analyse(site, rec.t, rec.channels, diagnose=job.diagnose, hit_times=rec.hits)
    T, source = job.T, "manifest" if job.T is not None else None
    temps = sorted(ch for ch in rec.channels if ch.startswith("T:"))
    if T is None and temps:
        T = float(np.mean([np.mean(rec.channels[ch]) for ch in temps]))
        source = "mean of " + ", ".join(temps)
    vehicle = done.site.vehicles[0]
    origin = datetime.fromisoformat(job.start) if job.start is not None else rec.start
    moment = origin + timedelta(seconds=vehicle.entry_time)
    out = {**_head(job), "status": "ok", **_when(moment), "T": T, "T_source": source,
           "speed": vehicle.speed, "entry_time": vehicle.entry_time, **done.to_json()}
    if job.start is None:
        out["start"] = origin.isoformat().replace("+00:00", "Z")  # the record's own
    if done.diag is not None:
        # The passage's model and fit for the campaign's joint fit, pickled: it goes back to
        # the parent through the pool or Dask and is taken out before anything is written.
        import pickle

        from pipeline.loop.campaign import campaign_passage

        out[CAMPAIGN_KEY] = pickle.dumps(campaign_passage(f"row {job.line}", done.diag,
                                                          vehicle.y))
    return out


def _log_passages(job: SeriesJob) -> list[dict]:
    from dataclasses import replace

    from pipeline.core.site.config import parse_site
    from pipeline.stream.live_series import LiveSeries
    from replay.reidentify import log_site, reidentify

    campaign = parse_site(job.site_text, job.site_path, check_files=False)
    site = log_site(job.file)
    if site.name != campaign.name:
        return [_failed(job, f"the log is of site {site.name!r}, the campaign of "
                        f"{campaign.name!r}")]
    # Every closed-loop passage of the log is kept (not only the recent ones a live series
    # fits) and none is fitted here: the parent fits them with the whole campaign.
    series = LiveSeries(campaign_max=None, joint_fit=False)
    re = reidentify(job.file, site, diagnose=job.diagnose, series=series)
    members = {cp.label: cp for cp in series.members}
    by_passage: dict[int, dict[str, dict]] = {}
    for r in re.results:
        by_passage.setdefault(int(r.get("passage", 0)), {})[r.get("stage") or "none"] = r
    out = []
    for number in sorted(by_passage):
        stages = by_passage[number]
        ident = stages.get("identify")
        diag = stages.get("diagnosis") if job.diagnose else None
        head = {"passage": number}
        if ident is None or ident.get("status") not in ("ok", "timed_out"):
            r = ident or next(iter(stages.values()))
            out.append(_failed(job, r.get("reason") or r.get("status", "no result"), **head))
            continue
        if diag is not None and diag.get("status") != "ok":
            out.append(_failed(job, f"diagnosis {diag.get('status')}: {diag.get('reason')}",
                               **head))
            continue
        report = {**ident, **(diag or {})}
        ns = (ident.get("window_ns") or {}).get("onset", ident.get("t0_ns", 0))
        moment = datetime.fromtimestamp(ns / 1e9, tz=UTC)
        T = job.T if job.T is not None else (diag or {}).get("temperature")
        report.pop("stage", None)
        vehicles = ident.get("vehicles") or [{}]
        head.update(vehicle=vehicles[0].get("id"), speed=vehicles[0].get("speed"))
        row = {**_head(job), **head, "status": "ok", **_when(moment), "T": T,
               "T_source": "manifest" if job.T is not None else (
                   "T: channels of the log" if T is not None else None), **report}
        member = members.get(f"passage {number}")
        if member is not None:
            import pickle

            row[CAMPAIGN_KEY] = pickle.dumps(replace(member, label=f"row {job.line} passage "
                                                                   f"{number}"))
        out.append(row)
    why = f" ({re.backwards})" if re.backwards else ""
    return out or [_failed(job, f"no passage found in the log{why}")]
