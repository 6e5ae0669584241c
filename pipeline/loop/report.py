"""A report a person reads: Markdown with PNG figures (docs/method.md §7.4).

``write_report(diagnosis, ident, directory)`` writes ``report.md`` and four figures:

- ``fit.png``: measured (low-passed) against the model before and after, per sensor;
- ``residuals.png``: the time-domain residual in σ units before and after, with the window;
- ``integrals.png``: the running integral of every channel with the window, its averaged tail
  and the predicted W₀ before and after;
- ``effects.png``: ΔBIC of every candidate in each round, with the threshold;
- ``influence.png``: each sensor's influence line measured from the passage (±2σ) against the
  model's before and after (pipeline/loop/influence_estimate.py), where the model's shape is
  seen to be right or wrong.

matplotlib with the Agg backend (no display needed).
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from pipeline.identification.record import Identification
from pipeline.loop.diagnose import DELTA_BIC, Diagnosis
from pipeline.loop.influence_estimate import measured_influence_lines


def _lp_prediction(d: Diagnosis, fit) -> np.ndarray:
    p = d.passage
    r = p.predict(fit.state)
    _, coef, _ = p.residual_and_coefficients(r, fit.state.drift_free)
    tt = p.t - p.window.start
    r = r + coef[:, 0][None, :] + coef[:, 1][None, :] * tt[:, None]
    return p.lowpass_columns(r)


def write_report(d: Diagnosis, ident: Identification, directory: str | Path,
                 *, title: str = "") -> Path:
    """Write report.md and the figures into directory (created); returns the Markdown path."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    _plot_fit(d, out / "fit.png")
    _plot_residuals(d, out / "residuals.png")
    _plot_integrals(d, out / "integrals.png")
    _plot_effects(d, out / "effects.png")
    lines = _plot_influence(d, out / "influence.png")
    md = out / "report.md"
    md.write_text("\n".join(_markdown(d, title) + lines), encoding="utf-8")
    return md


def _sensor_axes(n_s: int, height: float):
    """One row of axes per sensor, sharing the time axis."""
    return plt.subplots(n_s, 1, figsize=(9, height * n_s), sharex=True, squeeze=False)


def _finish(fig, axes, title: str, path: Path, legend: str = "upper right",
            fontsize: int = 8) -> None:
    """Legend on the first row, time label on the last, title; write the PNG and close."""
    axes[0, 0].legend(loc=legend, fontsize=fontsize)
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _plot_fit(d: Diagnosis, path: Path) -> None:
    """The low-passed measurement against the model before and after the effects."""
    p, t, w = d.passage, d.passage.t, d.passage.window
    before = _lp_prediction(d, d.base)
    after = _lp_prediction(d, d.final)
    fig, axes = _sensor_axes(p.n_sensors, 2.2)
    for i, ax in enumerate(axes[:, 0]):
        ax.plot(t, p.y_lp[:, i], "k", lw=1.2, label="measured (low-passed)")
        ax.plot(t, before[:, i], "C3--", lw=1, label="model before")
        ax.plot(t, after[:, i], "C0", lw=1, label="model after")
        ax.axvspan(w.start, w.end, color="0.93", zorder=0)
        ax.set_ylabel(p.sensors[i].id)
    _finish(fig, axes, f"measured vs model (low-pass {p.f_c:.2f} Hz)", path)


def _plot_residuals(d: Diagnosis, path: Path) -> None:
    """The time-domain residual before and after, in σ units."""
    p, t, w, n_s = d.passage, d.passage.t, d.passage.window, d.passage.n_sensors
    fig, axes = _sensor_axes(n_s, 2.0)
    t_td = t[p.td_index]
    for i, ax in enumerate(axes[:, 0]):
        for fit, style, lab in ((d.base, "C3.", "before"), (d.final, "C0.", "after")):
            v = fit.residuals.vector[n_s:].reshape(n_s, p.n_td)[i]
            ax.plot(t_td, v, style, ms=3, label=lab)
        ax.axhline(0, color="k", lw=0.5)
        ax.axvspan(w.start, w.end, color="0.93", zorder=0)
        ax.set_ylabel(f"{p.sensors[i].id} [σ]")
    _finish(fig, axes, "time-domain residual in σ units (grey: integration window)", path)


def _plot_integrals(d: Diagnosis, path: Path) -> None:
    """Running integrals with W₀ measured, before and after, and the averaged tail."""
    p, t, w = d.passage, d.passage.t, d.passage.window
    fig, axes = _sensor_axes(p.n_sensors, 2.0)
    for i, ax in enumerate(axes[:, 0]):
        run = np.concatenate([[0.0], np.cumsum(0.5 * (p.y[1:, i] + p.y[:-1, i]) * np.diff(t))])
        sel = t >= w.start
        ax.plot(t[sel], run[sel] - np.interp(w.start, t, run), "k", lw=1, label="running ∫")
        ax.axhline(p.W_meas[i], color="k", ls=":", lw=1, label="W₀ measured")
        for fit, c, lab in ((d.base, "C3", "W₀ before"), (d.final, "C0", "W₀ after")):
            Wp = p.W_meas[i] - fit.residuals.vector[i] * p.W_std[i]
            ax.axhline(Wp, color=c, ls="--", lw=1, label=lab)
        ax.axvspan(w.end - w.tail, w.end, color="C2", alpha=0.2, label="averaged tail")
        ax.set_ylabel(f"{p.sensors[i].id} [unit·s]")
    _finish(fig, axes, "running integrals and the decay window", path, "lower right", 7)


def _plot_effects(d: Diagnosis, path: Path) -> None:
    """ΔBIC of every candidate tried, round by round, against the threshold."""
    fig, ax = plt.subplots(figsize=(9, 3))
    labels, values, colors = [], [], []
    for k, rnd in enumerate(d.rounds):
        for c in rnd:
            if c.tried and math.isfinite(c.delta_bic):
                labels.append(f"{k + 1}:{c.name}")
                values.append(c.delta_bic)
                colors.append("C0" if c.fit and c.fit.identifiable else "0.6")
    if values:
        ax.bar(range(len(values)), np.sign(values) * np.log10(1 + np.abs(values)), color=colors)
        ax.set_xticks(range(len(values)), labels, rotation=60, ha="right", fontsize=7)
    ax.axhline(np.log10(1 + DELTA_BIC), color="C3", ls="--", lw=1, label="threshold")
    ax.set_ylabel("sign·log10(1 + |ΔBIC|)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _plot_influence(d: Diagnosis, path: Path) -> list[str]:
    """Measured influence lines against the model's before and after; the report's lines."""
    p = d.passage
    if not any(tr.vehicle for tr in p.tracks):
        return []  # a pulse test: no moving load to read a line from
    after = measured_influence_lines(p, d.final.state)
    before = measured_influence_lines(p, d.base.state)
    fig, axes = plt.subplots(p.n_sensors, 1, figsize=(9, 2.0 * p.n_sensors), sharex=True,
                             squeeze=False)
    for ax, a, b in zip(axes[:, 0], after, before):
        ax.fill_between(a.x, a.measured - 2 * a.std, a.measured + 2 * a.std, color="0.8",
                        label="measured ± 2σ")
        ax.plot(a.x, a.measured, "k", lw=1.2, label="measured")
        ax.plot(b.x, b.model, "C3--", lw=1, label="model before")
        ax.plot(a.x, a.model, "C0", lw=1, label="model after")
        ax.set_ylabel(f"{a.sensor} [per N]")
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("load position x [m]")
    fig.suptitle("influence lines: measured from the passage vs the model")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    lines = ["", "## Influence lines", "",
             ("Measured from the passage by regularised deconvolution (second-difference "
              "penalty, λ by GCV), against the model; misfit = RMS of (measured − model)/σ."), "",
             "| sensor | misfit before | misfit after |", "| --- | ---: | ---: |"]
    lines += [f"| {a.sensor} | {b.misfit():.2f} | {a.misfit():.2f} |"
              for a, b in zip(after, before)]
    return lines + ["", "![influence lines](influence.png)", ""]


def _markdown(d: Diagnosis, title: str) -> list[str]:
    """The report's lines: EI before and after, effects, candidates, notes, figures."""
    js = d.to_json()
    lines = [f"# Closed-loop identification{': ' + title if title else ''}", "",
             f"- EI before (core): {d.EI_before:.6e} ± {d.EI_before_std:.2e} N m²",
             f"- EI after: {d.EI_after:.6e} ± {d.EI_std:.2e} N m²"
             + ("" if d.EI_reliable else "  **UNRELIABLE**"),
             (f"- residual (normalised RMS): before {js['residual_before']:.3f}, "
              f"after {js['residual_after']:.3f}"),
             f"- unexplained: {str(d.unexplained).lower()}",
             (f"- criterion: BIC = χ² + k ln N, add an effect when ΔBIC > {DELTA_BIC:g}; "
              "significance: χ² test at 10⁻³"), "", "## Effects found", ""]
    if js["effects"]:
        lines += ["| effect | ΔBIC | parameters |", "| --- | ---: | --- |"]
        for e in js["effects"]:
            ps = ", ".join(f"{k} = {v:.4g} ± {e['params_std'].get(k, 0.0):.2g}"
                           for k, v in e["params"].items())
            pair = (f" (pair {e['criterion']['pair_delta_bic']:.1f})"
                    if "pair_delta_bic" in e["criterion"] else "")
            lines.append(f"| {e['name']} | {e['criterion']['delta_bic']:.1f}{pair} | {ps} |")
    else:
        lines.append("none: the declared model explains the passage.")
    if d.unexplained_shape:
        lines += ["", "## Unexplained residual", ""]
        lines += [f"- {k}: {v}" for k, v in d.unexplained_shape.items()]
    lines += ["", "## Candidates", "", "| round | effect | ΔBIC | note |",
              "| ---: | --- | ---: | --- |"]
    for c in js["diagnosis"]["candidates"]:
        db = "" if c["delta_bic"] is None else f"{c['delta_bic']:.1f}"
        lines.append(f"| {c['round']} | {c['name']} | {db} | {c['reason']} |")
    lines += ["", "## Notes", ""] + [f"- {n}" for n in d.notes]
    lines += ["", "## Figures", "", "![measured vs model](fit.png)", "",
              "![residuals](residuals.png)", "", "![running integrals](integrals.png)", "",
              "![candidates](effects.png)", ""]
    return lines


