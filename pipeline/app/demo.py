"""``bridgeid demo`` without the streaming stack: simulate a passage over the seed's bridge and
identify it (the embedded default behind ``make demo``)."""

from __future__ import annotations

from importlib import resources

from pipeline.app.summary import format_identification
from pipeline.core.config import parse_site
from pipeline.identify.record import identify_passage
from pipeline.sim.scenario import simulate_site


def seed_site_text() -> str:
    """The embedded site file of the seed paper's five-span bridge."""
    return resources.files("pipeline.sites").joinpath("a2_span4.toml").read_text("utf-8")


def run_offline_demo() -> int:
    site = parse_site(seed_site_text(), "<embedded a2_span4.toml>")
    opts = site.simulation
    rec = simulate_site(site, opts)
    print(f"simulated {rec.t[-1] - rec.t[0]:.1f} s at {rec.rate_hz:.0f} Hz, true EI = "
          f"{rec.EI:.6e} N m², noise σ = {opts.noise_std:.1e} m")
    res = identify_passage(site, rec.t, rec.channels)
    print(format_identification(site, res, source="simulation"))
    z = (res.EI - rec.EI) / res.EI_std if res.EI_std else float("nan")
    print(f"error vs truth: {res.EI / rec.EI - 1:+.3%} ({z:+.2f} σ)")
    return 0
