"""``bridgeid live --config SITE.toml``: the site's real devices, the pipeline in a child process.

The field terminal (``live``): stdout carries one JSON line per result; stderr one line per
device at every acquisition status (each second, and at once when a device faults, comes back
or has rejected everything for 5 s: :mod:`acquire.device_status`), see
:func:`format_device_lines`. Every problem of the site file is found before the child is
started or a log file is made (the site is parsed with its files checked, and the adapters are
built, before anything runs). ``live`` exits 1 with one line per device that delivered no
valid sample during the whole run."""

from __future__ import annotations

import json
import signal

from pipeline.app.status_lines import (
    format_device_lines,
    print_site_notes,
    to_terminal,
)
from pipeline.app.supervise import StopSignals, run_with_child_pipeline
from pipeline.core.errors import BridgeidError
from pipeline.core.site.config import load_site
from pipeline.core.site.live_view import DEFAULT_VIEW_PORT, resolve_live_view


def run_live(config: str, log_dir: str, timeout: float | None,
             foxglove_port: int | None = None) -> int:
    """``bridgeid live``: the site's real devices, the pipeline in a child process; the device
    lines on stderr (:func:`format_device_lines`). Exit status: 128 + signal number when
    stopped by a signal, 1 when the pipeline failed or a device delivered no valid sample in
    the whole run (one line each), else 0. foxglove_port: the live view's port (None: the
    site's ``[live_view]``, else 8765 if free; 0: none)."""
    site = load_site(config)  # every [[devices]] problem, DBCs checked, before anything runs
    print_site_notes(site)
    if any(d.kind.startswith("sim_") for d in site.devices):
        raise BridgeidError(f"{config}: devices: live runs real devices; this file has "
                            "simulated ones (use `bridgeid demo` or `bridgeid simulate`)")
    devices = ", ".join(f"{d.id} ({d.kind})" for d in site.devices)
    with StopSignals() as stop:
        child, counters = run_with_child_pipeline(
            site, site.text, log_dir=log_dir, passages=None, timeout=timeout or 10 * 86400.0,
            on_result=lambda r: print(json.dumps(r), flush=True), stop=stop.event,
            on_status=lambda st: to_terminal(format_device_lines(st)),
            on_acquiring=lambda: to_terminal([f"bridgeid live: acquiring from {devices}"]),
            view=resolve_live_view(site.live_view, foxglove_port, DEFAULT_VIEW_PORT))
    interrupted = stop.exit_status("live", log_dir)
    if interrupted is not None:
        return interrupted
    from acquire.device_status import no_data_reason

    silent = [no_data_reason(dev, h.snapshot()) for dev, h in
              (counters.devices.items() if counters is not None else ()) if not h.delivered]
    if silent:
        to_terminal([f"bridgeid live: {line}" for line in silent])
        return 1
    return 0 if child.proc.returncode in (0, -signal.SIGTERM) else 1


def run(args) -> int:
    return run_live(args.config, args.log_dir, args.timeout, foxglove_port=args.foxglove_port)
