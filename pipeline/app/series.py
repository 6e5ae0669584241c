"""``bridgeid series PASSAGES.csv --config SITE.toml``: a campaign's passages identified one by
one (in parallel), then the environmental trend of EI over the series (docs/method.md §8).

Passages are independent, so they run on a local process pool (``--workers N``; the "spawn"
context: a forked child could inherit Zenoh sessions or threads mid-state) or on a Dask
distributed cluster (``--scheduler ADDRESS``), the way a year of logs from many bridges is
re-analysed. A row that fails to identify is recorded as failed with its reason; the series goes
on with the rest and says how many failed.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import sys
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import replace
from datetime import datetime
from pathlib import Path

from pipeline.app.manifest import ManifestRow, read_manifest
from pipeline.app.series_worker import SeriesJob, failed_job, init_worker, run_job
from pipeline.app.status_lines import print_site_notes
from pipeline.core.errors import ConfigError
from pipeline.core.site.config import SiteConfig, load_site
from pipeline.loop.series import SeriesFit, SeriesPoint, fit_series

IDENTIFIED = ("ok", "timed_out")


def jobs_of(rows: list[ManifestRow], site: SiteConfig, diagnose: bool) -> list[SeriesJob]:
    return [SeriesJob(r.line, str(r.file), r.name,
                      r.start.isoformat().replace("+00:00", "Z") if r.start else None,
                      r.vehicle, r.T, site.text, site.path, diagnose) for r in rows]


def _local(jobs: list[SeriesJob], workers: int) -> Iterator[tuple[int, list[dict]]]:
    """(job index, result) as they complete, on a spawn pool (or inline for one worker)."""
    if workers <= 1:
        for i, job in enumerate(jobs):
            yield i, run_job(job)
        return
    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=init_worker)
    try:
        futures = {pool.submit(run_job, job): i for i, job in enumerate(jobs)}
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                yield i, fut.result()
            except BrokenProcessPool as exc:  # a worker killed (OOM, signal): its rows fail
                yield i, failed_job(jobs[i], f"worker process lost: {exc}")
    finally:
        # Interrupted (Ctrl-C) or done: rows not started are dropped, not run to the end.
        pool.shutdown(wait=True, cancel_futures=True)


def _dask(jobs: list[SeriesJob], address: str) -> Iterator[tuple[int, list[dict]]]:
    """(job index, result) as they complete on the Dask cluster at ``address``."""
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError as exc:  # pragma: no cover - a dependency of the package
        raise ConfigError(f"--scheduler needs dask.distributed: {exc}") from None
    try:
        client = Client(address, timeout=10)
    except (OSError, TimeoutError, ValueError) as exc:  # ValueError: not an address
        raise ConfigError(f"--scheduler {address}: cannot reach the Dask scheduler: {exc}") \
            from None
    with client:
        futures = client.map(run_job, jobs, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for fut in dask_completed(futures):
                i = index[fut.key]
                try:
                    yield i, fut.result()
                except Exception as exc:  # noqa: BLE001 - a lost worker fails its row only
                    yield i, failed_job(jobs[i], f"Dask task failed: {type(exc).__name__}: "
                                        f"{exc}")
        finally:
            client.cancel(futures)  # nothing left running on the cluster for a stopped run


def run_passages(jobs: list[SeriesJob], *, workers: int | None = None,
                 scheduler: str | None = None, progress: bool | None = None) -> list[dict]:
    """Every job's passages, in manifest order. progress: a tqdm bar on stderr (default: when
    stderr is a terminal)."""
    from tqdm import tqdm

    if progress is None:
        progress = sys.stderr.isatty()
    if scheduler:
        stream = _dask(jobs, scheduler)
    else:
        n = workers if workers is not None else min(len(jobs), os.cpu_count() or 1)
        stream = _local(jobs, n)
    results: list[list[dict] | None] = [None] * len(jobs)
    with tqdm(total=len(jobs), unit="file", desc="series", file=sys.stderr,
              disable=not progress) as bar:
        for i, res in stream:
            results[i] = res
            bar.update(1)
    return [p for res in results for p in (res or [])]


def joint_fit(passages: list[dict]):
    """The campaign's joint fit of the bridge effects (:mod:`pipeline.loop.campaign`) over the
    passages whose loop was closed (CSV rows, every passage of a log), or None with fewer than
    two. Each such passage
    gets ``EI_joint`` and ``EI_joint_std`` (N m²) and its pickled model is taken out."""
    import pickle

    from pipeline.app.series_worker import CAMPAIGN_KEY

    members = [(p, pickle.loads(p.pop(CAMPAIGN_KEY))) for p in passages if CAMPAIGN_KEY in p]
    if len(members) < 2:
        return None
    from pipeline.loop.campaign import fit_campaign

    cf = fit_campaign([cp for _, cp in members])
    by_label = {lb: i for i, lb in enumerate(cf.labels)}
    for p, cp in members:
        i = by_label.get(cp.label)
        if i is not None:
            p["EI_joint"], p["EI_joint_std"] = float(cf.EI[i]), float(cf.EI_std[i])
            p["deck_joint"] = cf.decks[i]
    return cf


def _deck(p: dict) -> list[dict]:
    """A passage's deck EI per spanning gauge line: from the campaign's joint fit where it was
    made, else its own loop's (empty without either)."""
    return p.get("deck_joint") or p.get("deck_after") or []


def trend_on_deck(passages: list[dict]) -> bool:
    """Whether the trend is fitted to the deck's EI: every identified passage has it (gauge
    lines across the width integrate out the share of the load each line carries, which moves
    with the lane); else to the line EI of every passage, one quantity for the whole trend."""
    identified = [p for p in passages if p.get("status") in IDENTIFIED]
    return bool(identified) and all(_deck(p) for p in identified)


def series_points(passages: list[dict]) -> tuple[list[SeriesPoint], list[datetime]]:
    """The identified passages as points of the series, with their times: the deck's EI when
    :func:`trend_on_deck`, else EI from the campaign's joint fit where it was made, else the
    passage's own."""
    points, times = [], []
    on_deck = trend_on_deck(passages)
    for p in passages:
        if p.get("status") not in IDENTIFIED:
            continue
        per_sensor = {s["id"]: (float(s["EI"]), float(s["EI_std"]))
                      for s in p.get("per_sensor", [])}
        if on_deck:
            first_line = _deck(p)[0]
            EI, sd = first_line["EI"], first_line["EI_std"]
        else:
            EI, sd = (p["EI_joint"], p["EI_joint_std"]) if "EI_joint" in p else (p["EI"],
                                                                                p["EI_std"])
        # the calibration's relative share, as the passage's own identification found it
        cal = float(p.get("EI_std_calibration") or 0.0) / float(p["EI"]) * float(EI)
        points.append(SeriesPoint(float(EI), float(sd), float(p["hour"]), p.get("T"),
                                  per_sensor, min(abs(cal), float(sd))))
        times.append(datetime.fromisoformat(p["time"]))
    return points, times


def format_series(passages: list[dict], fit: SeriesFit) -> str:
    """The terminal table: one line per passage, then the series."""
    lines = [(f"{'row':>4} {'file':<18} {'time (UTC)':<20} {'veh':<5} {'v [m/s]':>8} "
             f"{'T [°C]':>7} {'EI [N m²]':>12} {'± EI':>9}  status")]
    for p in passages:
        head = f"{p['line']:>4} {Path(p['file']).name[-18:]:<18} "
        if p.get("status") not in IDENTIFIED:
            lines.append(head + f"{'':<20} {p.get('vehicle') or '':<5} {'':>8} {'':>7} "
                         f"{'':>12} {'':>9}  FAILED: {p.get('reason')}")
            continue
        v = p.get("speed")
        T = p.get("T")
        lines.append(head + f"{p['time'][:19]:<20} {p.get('vehicle') or '':<5} "
                     f"{'' if v is None else f'{v:.3f}':>8} {'' if T is None else f'{T:.2f}':>7} "
                     f"{p['EI']:12.5e} {p['EI_std']:9.2e}  {p['status']}")
    failed = sum(p.get("status") not in IDENTIFIED for p in passages)
    lines.append(f"series: {len(passages) - failed} passages identified, {failed} failed")
    from pipeline.loop.series_report import trend_rows

    for label, js in trend_rows(fit):
        cf = ", ".join(f"{k} {v:+.4g} ± {js['params_std'][k]:.2g}" for k, v in js["params"].items())
        ref = "daily mean" if js["reference"] is None else f"{js['reference']:g} °C"
        lines.append(
            f"  {label:<10} against {js['covariate']}: EI({ref}) = {js['EI_ref']:.5e} ± "
            f"{js['EI_ref_std']:.2e} N m²; {cf}; F-test p = {js['criterion']['p_value']:.2g} "
            f"({'trend kept' if js['significant'] else 'no trend'}); scatter "
            f"{js['scatter_raw']:.3%} → {js['scatter_corrected']:.3%}")
    lines += [f"  note: {n}" for n in fit.notes]
    return "\n".join(lines)


def run_series(manifest: str, config: str, *, json_out: str | None = None,
               report: str | None = None, diagnose: bool = True, workers: int | None = None,
               scheduler: str | None = None, T_ref: float = 20.0) -> int:
    """The ``bridgeid series`` command (module docstring); exit status 0."""
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers {workers}: need at least 1")
    site = load_site(config)
    print_site_notes(site)
    rows = read_manifest(manifest, site)
    passages = run_passages(jobs_of(rows, site, diagnose), workers=workers, scheduler=scheduler)
    campaign = joint_fit(passages)
    points, times = series_points(passages)
    fit = fit_series(points, T_ref=T_ref)
    if trend_on_deck(passages):
        note = ("the trend is fitted to the deck's EI (the first gauge line across the width "
                "of each passage)")
        fit = replace(fit, notes=(*fit.notes, note))
    print(format_series(passages, fit))
    extra = []
    if campaign is not None:
        from pipeline.loop.campaign import format_campaign

        extra = format_campaign(campaign)
        print("\n".join(extra))
    failed = len(passages) - len(points)
    series = {"manifest": str(manifest), "site": site.name, "n_passages": len(passages),
              "n_failed": failed, **fit.to_json(),
              "campaign": None if campaign is None else campaign.to_json()}
    if json_out:
        Path(json_out).write_text(json.dumps({"passages": passages, "series": series},
                                             indent=1, default=_plain) + "\n")
    if report:
        from pipeline.loop.series_report import write_series_report

        md = write_series_report(points, times, fit, report, title=str(manifest), failed=failed,
                                 campaign=extra)
        print(f"report: {md}")
    return 0


def _plain(x):
    """JSON for numpy scalars (a report's values are floats)."""
    try:
        return float(x)
    except (TypeError, ValueError):
        return str(x)


def run(args) -> int:
    return run_series(args.manifest, args.config, json_out=args.json, report=args.report,
                      diagnose=args.diagnose, workers=args.workers, scheduler=args.scheduler,
                      T_ref=args.T_ref)
