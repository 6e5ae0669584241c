"""``bridgeid demo``: the embedded default behind ``make demo``.

The demo runs the whole product (:func:`run_demo`): simulated serial and CAN devices on the
demo bridge, the pipeline in a child process over Zenoh on loopback, every passage identified
and logged. ``--offline`` (:func:`run_offline_demo`) simulates a passage over the seed's bridge
and identifies it in-process, without the streaming stack.
"""

from __future__ import annotations

from importlib import resources

from pipeline.app.summary import format_identification
from pipeline.app.supervise import StopSignals, run_with_child_pipeline
from pipeline.core.site.config import parse_site
from pipeline.core.site.live_view import DEFAULT_VIEW_PORT, resolve_live_view
from pipeline.identification.record import identify_passage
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


def run_demo(log_dir: str = "recordings", timeout: float = 180.0,
             foxglove_port: int | None = None) -> int:
    """``bridgeid demo``: the seed's bridge, simulated serial and CAN devices, three passages of a
    409 kN truck, through Zenoh on loopback into the pipeline process, logged under log_dir.
    foxglove_port: the live view's port (None: 8765 if free; 0: none)."""
    from importlib import resources

    from pipeline.app.summary import format_result_line
    from pipeline.sim.streams import passage_series

    text = resources.files("pipeline.sites").joinpath("demo.toml").read_text("utf-8")
    site = parse_site(text, "<embedded demo.toml>")
    series = passage_series(site)
    n = len(series.vehicles) // max(1, len(site.vehicles))
    print(f"bridgeid demo: site {site.name}, {n} passages of {site.vehicles[0].id} "
          f"({site.vehicles[0].total_load / 1e3:.0f} kN) at {site.vehicles[0].speed * 3.6:.0f} "
          f"km/h, true EI = {series.recording.EI:.6e} N m²")
    print("devices: " + ", ".join(f"{d.id} ({d.kind})" for d in site.devices)
          + "; pipeline in a child process over Zenoh on 127.0.0.1; results as they arrive:")
    with StopSignals() as stop:
        child, counters = run_with_child_pipeline(
            site, text, signals=series.signals, log_dir=log_dir, passages=n, timeout=timeout,
            on_result=lambda r: print("  " + format_result_line(r, truth=series.recording.EI),
                                      flush=True), stop=stop.event,
            view=resolve_live_view(site.live_view, foxglove_port, DEFAULT_VIEW_PORT))
    interrupted = stop.exit_status("demo", log_dir)
    if interrupted is not None:
        return interrupted
    summary = child.summary or {}
    log = summary.get("log") or {}
    print(f"published {sum(counters.blocks.values())} blocks, "
          f"{sum(counters.events.values())} events; pipeline received "
          f"{summary.get('received', {}).get('raw', 0)} blocks; log: "
          + ", ".join(log.get("files", [])))
    ok = [r for r in child.results if r.get("status") == "ok" and r.get("stage") == "identify"]
    return 0 if len(ok) == n else 1


def run(args) -> int:
    if args.offline:
        from pipeline.core.errors import ConfigError

        if args.foxglove_port:
            raise ConfigError("demo --offline runs in-process without the pipeline process: "
                              "no live view to serve (drop --foxglove-port)")

        return run_offline_demo()
    return run_demo(args.log_dir, foxglove_port=args.foxglove_port)
