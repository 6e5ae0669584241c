"""A campaign's report: Markdown with PNG figures (matplotlib, Agg backend), like
:mod:`pipeline.loop.report` for one passage.

``write_series_report(points, times, fit, directory)`` writes ``report.md`` and

- ``ei_time.png``: EI of every passage against its time (UTC), raw and corrected to the
  reference, with ±σ bars;
- ``ei_temperature.png``: EI against temperature with the fitted line (only when every passage
  has a temperature);
- ``ei_hour.png``: EI against the hour of day with the fitted daily cycle (time-of-day trends).
"""

from __future__ import annotations

import math
from datetime import datetime
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from pipeline.loop.series import SeriesFit, SeriesPoint


def write_series_report(points: list[SeriesPoint], times: list[datetime], fit: SeriesFit,
                        directory: str | Path, *, title: str = "", failed: int = 0,
                        campaign: list[str] = ()) -> Path:
    """Write report.md and the figures into directory (created); returns the Markdown path.
    ``campaign``: the joint fit's lines (:func:`pipeline.loop.campaign.format_campaign`)."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    figures = []
    if points:
        _plot_time(points, times, fit, out / "ei_time.png")
        figures.append(("EI against time", "ei_time.png"))
        if fit.covariate == "temperature":
            _plot_temperature(points, fit, out / "ei_temperature.png")
            figures.append(("EI against temperature", "ei_temperature.png"))
        elif fit.covariate == "time_of_day":
            _plot_hour(points, fit, out / "ei_hour.png")
            figures.append(("EI against the time of day", "ei_hour.png"))
    md = out / "report.md"
    lines = _markdown(points, times, fit, title, failed, figures)
    if campaign:
        lines += ["", "## Bridge effects fitted over the campaign", "", "```", *campaign, "```"]
    md.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return md


def _arrays(points: list[SeriesPoint]):
    return (np.array([p.EI for p in points]), np.array([p.EI_std for p in points]))


def _plot_time(points, times, fit: SeriesFit, path: Path) -> None:
    EI, sd = _arrays(points)
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.errorbar(times, EI, yerr=sd, fmt="o", ms=4, capsize=2, label="EI (raw)")
    if fit.combined is not None and fit.combined.significant:
        ax.plot(times, fit.combined.corrected, "s", ms=4, mfc="none",
                label=f"corrected to the reference ({_reference(fit)})")
        ax.axhline(fit.combined.EI_ref, color="k", lw=0.8, ls="--", label="EI at the reference")
    ax.set_xlabel("time (UTC)")
    ax.set_ylabel("EI [N m²]")
    ax.legend(fontsize=8)
    fig.autofmt_xdate()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _plot_temperature(points, fit: SeriesFit, path: Path) -> None:
    EI, sd = _arrays(points)
    T = np.array([p.T for p in points], dtype=float)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.errorbar(T, EI, yerr=sd, fmt="o", ms=4, capsize=2, label="EI per passage")
    c = fit.combined
    if c is not None:
        grid = np.linspace(T.min(), T.max(), 50)
        slope = c.coefficients.get("slope", 0.0) if c.significant else 0.0
        ax.plot(grid, c.EI_ref + slope * (grid - c.reference), "k-",
                label=f"fit: EI({c.reference:g} °C) = {c.EI_ref:.4e}" +
                (f", slope {slope:.3g} N m²/°C" if c.significant else " (no trend)"))
    ax.set_xlabel("temperature [°C]")
    ax.set_ylabel("EI [N m²]")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _plot_hour(points, fit: SeriesFit, path: Path) -> None:
    EI, sd = _arrays(points)
    h = np.array([p.hour for p in points])
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.errorbar(h, EI, yerr=sd, fmt="o", ms=4, capsize=2, label="EI per passage")
    c = fit.combined
    if c is not None:
        grid = np.linspace(0, 24, 97)
        w = 2 * np.pi * grid / 24
        on = 1.0 if c.significant else 0.0
        cycle = sum(on * c.coefficients.get(f"cos{m}", 0.0) * np.cos(j * w)
                    + on * c.coefficients.get(f"sin{m}", 0.0) * np.sin(j * w)
                    for j, m in ((1, ""), (2, "2")))
        ax.plot(grid, c.EI_ref + cycle, "k-", label="daily cycle fitted")
    ax.set_xlabel("hour of day (UTC)")
    ax.set_ylabel("EI [N m²]")
    ax.set_xlim(0, 24)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _reference(fit: SeriesFit) -> str:
    c = fit.combined
    if c is None or math.isnan(c.reference):
        return "daily mean"
    return f"{c.reference:g} °C"


def trend_rows(fit: SeriesFit) -> list[tuple[str, dict]]:
    """(label, trend JSON) for the combined EI and every sensor."""
    rows = [("combined", fit.combined.to_json())] if fit.combined is not None else []
    return rows + [(f"sensor {k}", v.to_json()) for k, v in fit.per_sensor.items()]


def _markdown(points, times, fit: SeriesFit, title: str, failed: int, figures) -> list[str]:
    lines = [f"# bridgeid series{': ' + title if title else ''}", "",
             f"- passages identified: {len(points)}; failed: {failed}",
             f"- trend against: {fit.covariate or 'none'}; reference: {_reference(fit)}",
             ("- kept when an F-test on the weighted fit rejects a constant EI at level 1e-3; "
             "scatter = weighted residual standard deviation relative to EI_ref"), ""]
    lines += [("| series | EI_ref [N m²] | ± | coefficients | F | p | kept | scatter raw | "
              "scatter corrected |"), "|---|---:|---:|---|---:|---:|---|---:|---:|"]
    for label, js in trend_rows(fit):
        cf = ", ".join(f"{k} = {v:.4g} ± {js['params_std'][k]:.2g}"
                       for k, v in js["params"].items())
        F = js["criterion"]["F"]
        lines.append(f"| {label} | {js['EI_ref']:.5e} | {js['EI_ref_std']:.2e} | {cf} | "
                     f"{'inf' if F is None else f'{F:.1f}'} | {js['criterion']['p_value']:.2g} | "
                     f"{'yes' if js['significant'] else 'no'} | {js['scatter_raw']:.3%} | "
                     f"{js['scatter_corrected']:.3%} |")
    lines += [f"- {n}" for n in fit.notes]
    for caption, name in figures:
        lines += ["", f"## {caption}", "", f"![{caption}]({name})"]
    lines += ["", "## Passages", "", "| time (UTC) | T [°C] | EI [N m²] | ± |",
              "|---|---:|---:|---:|"]
    for p, when in zip(points, times):
        T = "" if p.T is None else f"{p.T:.2f}"
        lines.append(f"| {when.isoformat()} | {T} | {p.EI:.5e} | {p.EI_std:.2e} |")
    return lines
