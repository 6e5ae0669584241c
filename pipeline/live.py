"""Running the product: the pipeline process, the acquisition process, ``live`` and ``demo``.

``live`` and ``demo`` start the pipeline as a child process (``bridgeid pipeline``) listening on
a Zenoh endpoint and run the acquisition in this process, connected to it: two processes joined
by Zenoh, as on a field laptop or across machines (where the endpoints come from the site's
``[zenoh]`` table). The child prints one JSON line per result (``RESULT {...}``), a ``READY``
line once it subscribes and a ``SUMMARY {...}`` line when it stops.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from acquire.transport import ZenohSettings, free_port, parse_history, parse_zenoh
from pipeline.config import SiteConfig, load_site, parse_site
from pipeline.errors import BridgeidError, DeviceError


def pipeline_settings(site: SiteConfig, listen: str | None, connect: str | None) -> ZenohSettings:
    """Zenoh settings of the pipeline process: the command line wins, then [zenoh], then the
    loopback default tcp/127.0.0.1:7447 (listening). Endpoints given on the command line keep
    the site's ``[zenoh] history_s``."""
    if listen or connect:
        return ZenohSettings("peer", (listen,) if listen else (), (connect,) if connect else (),
                             history_s=parse_history(dict(site.zenoh or {}), site.path))
    if site.zenoh:
        return parse_zenoh(dict(site.zenoh), site.path)
    return ZenohSettings("peer", ("tcp/127.0.0.1:7447",), ())


def run_pipeline(site: SiteConfig, settings: ZenohSettings, *, log_dir: str | None,
                 passages: int | None, timeout: float | None, idle: float = 1.0,
                 json_lines: bool = False, quiet: bool = False, diagnose: bool = True) -> int:
    """The pipeline process (``bridgeid pipeline``). Stops on SIGTERM/SIGINT, after ``timeout``
    s, or once ``passages`` results are out and no message has come for ``idle`` s (drained)."""
    from pipeline.service import PipelineService
    from pipeline.summary import format_result_line

    def on_result(r: dict) -> None:
        if json_lines:
            print("RESULT " + json.dumps(r), flush=True)
        elif not quiet:
            print(format_result_line(r), flush=True)

    def on_status(st: dict) -> None:
        if not json_lines and not quiet:
            print(format_status_line(st), flush=True)

    svc = PipelineService(site, settings, log_dir=log_dir, on_result=on_result,
                          on_status=on_status, diagnose=diagnose)
    stop = svc.stop_event
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    print("READY", flush=True)
    try:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not stop.is_set():
            svc.run(timeout=idle)
            if deadline is not None and time.monotonic() > deadline:
                break
            if passages is not None and svc.pipeline.counters.passages >= passages and (
                    svc.pipeline.pending_diagnoses == 0
                    and time.monotonic() - svc.last_message_at > idle):
                break
        svc.drain()
        summary = {"results": svc.n_results, "received": svc.received,
                   "blocks": svc.pipeline.counters.blocks,
                   "log": svc.recorder.summary() if svc.recorder else None,
                   "latency_ms": list(svc.latencies_ms)}
    finally:
        svc.close()
    print("SUMMARY " + json.dumps(summary), flush=True)
    return 0


def format_status_line(st: dict) -> str:
    """One terminal line of the pipeline's status."""
    chans = "  ".join(f"{ch} {c['rate_hz']:.0f}/s" for ch, c in sorted(st["channels"].items()))
    last = st.get("last_result") or {}
    ei = f"  last EI {last['EI']:.4e}" if last.get("EI") else ""
    return (f"[{st['state']:<7}] {chans}  passages {st['passages']}  aborted {st['aborted']}"
            f"{ei}  log {Path(st['current_file']).name if st.get('current_file') else '-'}")


class PipelineChild:
    """A ``bridgeid pipeline`` child process; its output lines are parsed on a thread."""

    def __init__(self, config_path: str, listen: str, *, log_dir: str | None,
                 passages: int | None, timeout: float, on_result=None,
                 diagnose: bool = True) -> None:
        cmd = [sys.executable, "-m", "pipeline.cli", "pipeline", "--config", config_path,
               "--listen", listen, "--timeout", str(timeout), "--json-lines"]
        if not diagnose:
            cmd.append("--no-diagnose")
        self.diagnose = diagnose
        if log_dir is not None:
            cmd += ["--log-dir", log_dir]
        if passages is not None:
            cmd += ["--passages", str(passages)]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, bufsize=1)
        self.ready = threading.Event()
        self.done = threading.Event()
        self.changed = threading.Event()  # set on every result and at the end
        self.results: list[dict] = []
        self.summary: dict | None = None
        self.lines: list[str] = []
        self._on_result = on_result or (lambda r: None)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            self.lines.append(line)
            if line == "READY":
                self.ready.set()
            elif line.startswith("RESULT "):
                r = json.loads(line[7:])
                self.results.append(r)
                self._on_result(r)
                self.changed.set()
            elif line.startswith("SUMMARY "):
                self.summary = json.loads(line[8:])
        self.done.set()
        self.changed.set()

    def finished_passages(self) -> int:
        """Passages with their last result in: the diagnosis, or an identification that
        failed or was aborted (no diagnosis follows those)."""
        if not self.diagnose:
            return sum(1 for r in self.results if r.get("stage") != "diagnosis")
        return sum(1 for r in self.results if r.get("stage") == "diagnosis"
                   or r.get("status") not in ("ok", "timed_out"))

    def stop(self, timeout: float = 30.0) -> int:
        """Ask the child to stop (SIGTERM) unless it has, and wait for it."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        self.done.wait(5.0)
        return rc


def run_with_child_pipeline(site: SiteConfig, config_text: str, *, signals=None,
                            log_dir: str | None, passages: int | None, timeout: float,
                            on_result=None, port: int | None = None, on_child=None,
                            diagnose: bool = True) -> tuple:
    """Acquisition here, pipeline in a child process, joined by Zenoh on loopback.

    Returns (child, acquisition service counters). Stops the acquisition once ``passages``
    results are in (or the simulated signals are exhausted and the child reports nothing more),
    then lets the child drain and stop.
    """
    from acquire.service import AcquisitionService

    port = port or free_port()
    listen = f"tcp/127.0.0.1:{port}"
    with tempfile.TemporaryDirectory(prefix="bridgeid-") as tmp:
        cfg = Path(tmp) / "site.toml"
        cfg.write_text(config_text, encoding="utf-8")
        child = PipelineChild(str(cfg), listen, log_dir=log_dir, passages=passages,
                              timeout=timeout, on_result=on_result, diagnose=diagnose)
        if on_child is not None:
            on_child(child)
        try:
            if not child.ready.wait(30.0):
                raise DeviceError("the pipeline process did not start: "
                                  + " | ".join(child.lines[-5:]))
            acq = AcquisitionService(site, ZenohSettings("peer", (), (listen,)), signals=signals)
            try:
                first = acq.specs[0].channels[0].name
                if not acq.publisher.wait_for_subscribers("raw", first, timeout=10.0):
                    raise DeviceError(f"no pipeline subscribed to {first} on {listen}")
                acq.start()
                deadline = time.monotonic() + timeout
                while time.monotonic() < deadline and not child.done.is_set():
                    if passages is not None and child.finished_passages() >= passages:
                        break
                    child.changed.wait(0.5)
                    child.changed.clear()
            finally:
                acq.stop()
            child.done.wait(timeout=30.0)
        finally:
            child.stop()
    return child, acq.counters


def run_demo(log_dir: str = "recordings", timeout: float = 180.0) -> int:
    """``bridgeid demo``: the seed's bridge, simulated serial and CAN devices, three passages of a
    409 kN truck, through Zenoh on loopback into the pipeline process, logged under log_dir."""
    from importlib import resources

    from pipeline.sim.streams import passage_series
    from pipeline.summary import format_result_line

    text = resources.files("pipeline.sites").joinpath("demo.toml").read_text("utf-8")
    site = parse_site(text, "<embedded demo.toml>")
    series = passage_series(site)
    n = len(series.vehicles) // max(1, len(site.vehicles))
    print(f"bridgeid demo: site {site.name}, {n} passages of {site.vehicles[0].id} "
          f"({site.vehicles[0].total_load / 1e3:.0f} kN) at {site.vehicles[0].speed * 3.6:.0f} "
          f"km/h, true EI = {series.recording.EI:.6e} N m²")
    print("devices: " + ", ".join(f"{d['id']} ({d['kind']})" for d in site.devices)
          + "; pipeline in a child process over Zenoh on 127.0.0.1; results as they arrive:")
    os.makedirs(log_dir, exist_ok=True)
    child, counters = run_with_child_pipeline(
        site, text, signals=series.signals, log_dir=log_dir, passages=n, timeout=timeout,
        on_result=lambda r: print("  " + format_result_line(r, truth=series.recording.EI),
                                  flush=True))
    summary = child.summary or {}
    log = summary.get("log") or {}
    print(f"published {sum(counters.blocks.values())} blocks, "
          f"{sum(counters.events.values())} events; pipeline received "
          f"{summary.get('received', {}).get('raw', 0)} blocks; log: "
          + ", ".join(log.get("files", [])))
    ok = [r for r in child.results if r.get("status") == "ok" and r.get("stage") == "identify"]
    return 0 if len(ok) == n else 1


def run_live(config: str, log_dir: str, timeout: float | None) -> int:
    """``bridgeid live``: the site's real devices, the pipeline in a child process."""
    site = load_site(config)
    if any(str(d.get("kind", "")).startswith("sim_") for d in site.devices):
        raise BridgeidError(f"{config}: devices: live runs real devices; this file has "
                            "simulated ones (use `bridgeid demo` or `bridgeid simulate`)")
    child, _ = run_with_child_pipeline(
        site, site.text, log_dir=log_dir, passages=None, timeout=timeout or 10 * 86400.0,
        on_result=lambda r: print(json.dumps(r), flush=True))
    return 0 if child.proc.returncode in (0, -signal.SIGTERM) else 1


