"""Readable summaries of identification results for the terminal."""

from __future__ import annotations

from pipeline.core.site.config import SiteConfig
from pipeline.identification.record import Identification


def format_identification(site: SiteConfig, res: Identification, source: str = "",
                          after: tuple[float, float] | None = None) -> str:
    """A plain-text table: the combined EI, every parameter, and one row per sensor.

    Parameters
    ----------
    after : (EI, σ) in N m² after the closed loop, or None when it was not closed: then the
        headline is that EI (the JSON's ``EI``) and the identification's is "before the loop".
    """
    lines = [f"bridgeid — site {site.name}" + (f", data {source}" if source else ""),
             f"method: {res.method}",
             f"window: {res.window.start:.3f} … {res.window.end:.3f} s "
             f"(tail averaged over {res.window.tail:.2f} s; f1 = {res.f1_hz:.3f} Hz)"
             + ("  TIMED OUT" if res.window.timed_out else "")]
    design = site.structure.EI_design
    rel = f"  ({res.EI / design - 1:+.2%} vs design)" if design else ""
    if after is None:
        lines.append(f"EI = {res.EI:.6e} ± {res.EI_std:.2e} N m²{rel}")
    else:
        rel_a = f"  ({after[0] / design - 1:+.2%} vs design)" if design else ""
        lines.append(f"EI = {after[0]:.6e} ± {after[1]:.2e} N m² after the loop{rel_a}")
        lines.append(f"     {res.EI:.6e} ± {res.EI_std:.2e} N m² before the loop{rel}")
    if res.bias_correction:
        lines.append(f"bias_correction: {res.bias_correction:+.3e} N m² included in EI "
                     f"({res.bias_correction / (res.EI - res.bias_correction):+.2%}: the "
                     "second-order 1/W₀ convexity bias at σ_EI/EI = "
                     f"{res.EI_std / (res.EI - res.bias_correction):.1%})")
    if len(res.params) > 1:
        lines.append("parameters:")
        for name, (v, sd, unit) in res.params.items():
            lines.append(f"  {name:<14} {v:.6e} ± {sd:.2e} {unit}")
    lines.append(f"chi2 = {res.chi2:.2f} on {res.dof} degrees of freedom")
    lines.append("")
    lines.append(f"{'sensor':<8} {'x [m]':>8} {'quantity':<12} {'W0':>13} {'± W0':>10} "
                 f"{'EI [N m²]':>13} {'± EI':>10}")
    for s in res.per_sensor:
        lines.append(f"{s.id:<8} {s.x:8.3f} {s.quantity:<12} {s.W0:13.6e} {s.W0_std:10.2e} "
                     f"{s.EI:13.6e} {s.EI_std:10.2e}")
    for d in res.deck:
        rel_d = f" ({d.EI / design - 1:+.2%} vs design)" if design else ""
        shares = ", ".join(f"{k} {v:.3f}" for k, v in d.shares.items())
        lines.append(f"deck EI (gauge line across the width at x = {d.x:g} m, "
                     f"{len(d.sensors)} sensors): {d.EI:.6e} ± {d.EI_std:.2e} N m²{rel_d}; "
                     f"shares η: {shares}")
    if res.modal_series:
        lines.append("")
        lines.append("modal series (seed eq. 18), EI after N eigenfunctions:")
        for n, v in res.modal_series.items():
            lines.append(f"  N = {n:>3}: {v:.6e} N m²  ({v / res.EI - 1:+.2%} vs exact)")
    for note in res.notes:
        lines.append(f"note: {note}")
    for warning in res.warnings:
        lines.append(f"WARNING: {warning}")
    for f in res.findings:
        lines.append(f"finding: {f.text}")
    for ident, src in res.load_sources.items():
        lines.append(f"load {ident}: {src}")
    return "\n".join(lines)


def format_result_line(r: dict, truth: float | None = None) -> str:
    """One line per passage result, as the live pipeline prints it."""
    head = f"passage {r.get('passage')}: {r.get('status')}"
    if r.get("status") not in ("ok", "timed_out") or r.get("EI") is None:
        return f"{head} — {r.get('reason', '')}"
    if r.get("stage") == "diagnosis":
        effects = ", ".join(e["name"] for e in r.get("effects", [])) or "none"
        err = f"  {_against(r['EI_after'], r['EI_std'], truth)}" if truth else ""
        tr = r.get("environmental_trend") or {}
        trend = (f"; trend over the series: {tr['covariate']}, EI_ref = {tr['EI_ref']:.5e}"
                 if tr.get("significant") else "")
        return (f"passage {r.get('passage')}: loop closed — effects: {effects}; residual "
                f"{r['residual_before']:.2f} → {r['residual_after']:.2f}; EI "
                f"{r['EI_before']:.5e} → {r['EI_after']:.5e} ± {r['EI_std']:.2e}{err}"
                + ("  UNEXPLAINED residual" if r.get("unexplained") else "") + trend
                + _campaign_line(r, truth))
    vs = ", ".join(f"{v['id']} {v['speed'] * 3.6:.1f} km/h" for v in r.get("vehicles", []))
    err = f"  {_against(r['EI'], r['EI_std'], truth)}" if truth else ""
    lat = f"  latency {r['latency_ms']:.1f} ms" if r.get("latency_ms") is not None else ""
    found = "".join(f"\n    finding: {f['text']}" for f in r.get("findings", []))
    found += "".join(f"\n    WARNING: {w}" for w in r.get("warnings", []))
    return (f"{head}  EI = {r['EI']:.5e} ± {r['EI_std']:.2e} N m²{err}  "
            f"window {r['window']['end'] - r['window']['start']:.1f} s  {vs}{lat}{found}")


def _against(EI: float, EI_std: float, truth: float) -> str:
    """A simulated passage's error: relative, and in its reported standard uncertainty."""
    z = f", {(EI - truth) / EI_std:+.2f}σ" if EI_std > 0 else ""
    return f"(truth {EI / truth - 1:+.3%}{z})"


def _campaign_line(r: dict, truth: float | None) -> str:
    """The live series' joint fit as it stands after this passage (pipeline.stream.live_series),
    or nothing when none was made."""
    cf = r.get("campaign")
    if not cf or not cf.get("shared_effects"):
        return ""
    mine = [p for p in cf["passages"] if p["label"] == f"passage {r.get('passage')}"]
    ei = ""
    if mine:
        err = f" {_against(mine[0]['EI'], mine[0]['EI_std'], truth)}" if truth else ""
        ei = f"; EI joint {mine[0]['EI']:.5e} ± {mine[0]['EI_std']:.2e}{err}"
    return (f"\n    series: {', '.join(cf['shared_effects'])} shared by the last "
            f"{len(cf['passages'])} passages{ei}")
