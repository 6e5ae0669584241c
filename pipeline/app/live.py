"""Running the product: the pipeline process, the acquisition process, ``live`` and ``demo``.

``live`` and ``demo`` start the pipeline as a child process (``bridgeid pipeline``) listening on
a Zenoh endpoint and run the acquisition in this process, connected to it: two processes joined
by Zenoh, as on a field laptop or across machines (where the endpoints come from the site's
``[zenoh]`` table). The child prints one JSON line per result (``RESULT {...}``), a ``READY``
line once it subscribes and a ``SUMMARY {...}`` line when it stops.

Stopping. SIGTERM or SIGINT (Ctrl-C) to ``live`` or ``demo`` stops the acquisition, asks the
child to stop (SIGTERM: it drains, writes its log's footer, prints its summary) and exits with
128 + the signal's number after one line on stderr. The child is started with
``--parent-pid``: if its parent dies without stopping it (SIGKILL), it sees that it has been
re-parented and stops the same way, so no orphan keeps running and no log is left open. A
child whose output pipe has closed stops printing and stops.

The field terminal (``live``): stdout carries one JSON line per result; stderr one line per
device at every acquisition status (each second, and at once when a device faults, comes back
or has rejected everything for 5 s: :mod:`acquire.device_status`), see
:func:`format_device_lines`. Every problem of the site file is found before the child is
started or a log file is made (the site is parsed with its files checked, and the adapters are
built, before anything runs). ``live`` exits 1 with one line per device that delivered no
valid sample during the whole run.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Self

from pipeline.app.status_lines import format_device_lines, format_status_line, to_terminal
from pipeline.core.config import SiteConfig, load_site, parse_site
from pipeline.core.errors import BridgeidError, ConfigError, DeviceError
from pipeline.core.live_view_settings import DEFAULT_VIEW_PORT, LiveViewRequest, resolve_live_view
from pipeline.core.transport import DEFAULT_HISTORY_S, ZenohSettings, free_port, parse_zenoh
from pipeline.core.transport.settings import check_endpoints


def command_line_settings(site: SiteConfig, listen: list[str] | None,
                          connect: list[str] | None) -> ZenohSettings:
    """Peer settings from ``--listen``/``--connect``, validated by the rules of the site file's
    ``[zenoh]`` table (no wildcard address, ``<proto>/<host>:<port>``), keeping its
    ``history_s``."""
    table = {"listen": list(listen or []), "connect": list(connect or []),
             "history_s": site.zenoh.history_s if site.zenoh else DEFAULT_HISTORY_S}
    return parse_zenoh(table, "command line (--listen/--connect/--to)")


def pipeline_settings(site: SiteConfig, listen: list[str] | None,
                      connect: list[str] | None) -> ZenohSettings:
    """Zenoh settings of the pipeline process: the command line wins, then [zenoh], then the
    loopback default tcp/127.0.0.1:7447 (listening). Endpoints given on the command line obey
    the site file's rules and keep its ``[zenoh] history_s``."""
    if listen or connect:
        return command_line_settings(site, listen, connect)
    if site.zenoh is not None:
        check_endpoints(site.zenoh.mode, site.zenoh.listen, site.zenoh.connect, site.path)
        return site.zenoh
    return ZenohSettings("peer", ("tcp/127.0.0.1:7447",), ())


class _Lines:
    """Prints lines to stdout from any thread; once the reader has gone (a closed pipe) it stops
    printing and sets ``gone`` instead of raising BrokenPipeError."""

    def __init__(self) -> None:
        self.gone = threading.Event()
        self._lock = threading.Lock()

    def print(self, line: str) -> None:
        with self._lock:
            if self.gone.is_set():
                return
            try:
                print(line, flush=True)
            except (BrokenPipeError, OSError):
                self.gone.set()
                # Python flushes stdout again at exit: point it at nothing first.
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def run_pipeline(site: SiteConfig, settings: ZenohSettings, *, log_dir: str | None,
                 passages: int | None, timeout: float | None, idle: float = 1.0,
                 json_lines: bool = False, quiet: bool = False, diagnose: bool = True,
                 parent_pid: int | None = None, view: LiveViewRequest | None = None) -> int:
    """The pipeline process (``bridgeid pipeline``). Stops on SIGTERM/SIGINT, after ``timeout``
    s, once ``passages`` results are out and no message has come for ``idle`` s (drained),
    when its output pipe closes, or when ``parent_pid`` is no longer its parent. view: the
    Foxglove live view to serve (:func:`start_view`), started before anything else."""
    from pipeline.app.summary import format_result_line
    from pipeline.app.view import VIEW_FAILED, start_view, view_notice
    from pipeline.service.process import PipelineService

    out = _Lines()
    live_view = start_view(site, view, out.print if json_lines else (
        lambda line: out.print(view_notice(line))), json_lines)
    if live_view is VIEW_FAILED:
        return 2

    def on_result(r: dict) -> None:
        if json_lines:
            out.print("RESULT " + json.dumps(r))
        elif not quiet:
            out.print(format_result_line(r))

    def on_status(st: dict) -> None:
        if not json_lines and not quiet:
            out.print(format_status_line(st))

    try:
        svc = PipelineService(site, settings, log_dir=log_dir, on_result=on_result,
                              on_status=on_status, diagnose=diagnose, view=live_view)
    except BaseException:
        if live_view is not None:
            live_view.close()
        raise
    stop = svc.stop_event
    signals: list[int] = []

    def on_signal(signum: int, _frame) -> None:
        signals.append(signum)
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    out.print("READY")
    try:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not stop.is_set():
            svc.run(timeout=idle)
            if out.gone.is_set() or (parent_pid is not None and os.getppid() != parent_pid):
                break  # nobody reads us any more, or the parent died: stop, close the log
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
                   "latency_ms": list(svc.latencies_ms),
                   "view": None if live_view is None else {
                       "url": live_view.url, "served": live_view.served,
                       "dropped": live_view.dropped}}
    finally:
        svc.close()
        if live_view is not None:
            live_view.close()
    out.print("SUMMARY " + json.dumps(summary))
    if signals and signals[0] == signal.SIGINT:
        # Ctrl-C: the shell's status for it. SIGTERM is how a parent (demo, live) asks its
        # child to stop: a stop as asked, exit 0.
        where = f"; log closed in {log_dir}" if log_dir else ""
        print(f"bridgeid pipeline: stopped by SIGINT{where}", file=sys.stderr)
        return 128 + signal.SIGINT
    return 0


class PipelineChild:
    """A ``bridgeid pipeline`` child process; its output lines are parsed on a thread."""

    def __init__(self, config_path: str, listen: str, *, log_dir: str | None,
                 passages: int | None, timeout: float, on_result=None,
                 diagnose: bool = True, view: LiveViewRequest | None = None) -> None:
        from pipeline.app.view import child_view_args

        cmd = [sys.executable, "-m", "pipeline.app.cli", "pipeline", "--config", config_path,
               "--listen", listen, "--timeout", str(timeout), "--json-lines",
               "--parent-pid", str(os.getpid()), *child_view_args(view)]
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
        self.view_notice: str | None = None  # the VIEW or VIEW-OFF line (pipeline.app.view)
        self.error: str | None = None  # why the child refused to start (ERROR line)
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
            elif line.startswith(("VIEW ", "VIEW-OFF ")):
                self.view_notice = line
            elif line.startswith("ERROR "):
                self.error = line[6:]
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


class StopSignals:
    """SIGTERM and SIGINT set :attr:`event` (and :attr:`signum`) instead of ending the process,
    while the context is open; installed from the main thread only (elsewhere Python refuses
    signal handlers: the event is then never set by a signal). The previous handlers return on
    exit."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signum: int | None = None
        self._previous: dict[int, object] = {}

    def _on_signal(self, signum: int, _frame) -> None:
        self.signum = signum
        self.event.set()

    def __enter__(self) -> Self:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._previous[sig] = signal.signal(sig, self._on_signal)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def exit_status(self, command: str, log_dir: str | None) -> int | None:
        """128 + the signal's number after a one-line notice, or None when no signal came."""
        if self.signum is None:
            return None
        name = signal.Signals(self.signum).name
        where = f"; logs closed in {log_dir}" if log_dir else ""
        print(f"bridgeid {command}: stopped by {name}{where}", file=sys.stderr)
        return 128 + self.signum


def run_with_child_pipeline(site: SiteConfig, config_text: str, *, signals=None,
                            log_dir: str | None, passages: int | None, timeout: float,
                            on_result=None, port: int | None = None, on_child=None,
                            diagnose: bool = True, stop: threading.Event | None = None,
                            on_status=None, on_acquiring=None,
                            view: LiveViewRequest | None = None) -> tuple:
    """Acquisition here, pipeline in a child process, joined by Zenoh on loopback.

    Returns (child, acquisition service counters). Stops the acquisition once ``passages``
    results are in (or the simulated signals are exhausted and the child reports nothing more),
    then lets the child drain and stop. When ``stop`` is set (a signal, see
    :class:`StopSignals`) it stops the acquisition and the child at once. The adapters are
    built before the child starts (a device that cannot be built starts nothing). on_status:
    gets every acquisition status (dict); on_acquiring: called once the devices are started.
    view: the live view the child serves (None: none); its notice goes to stderr.
    """
    from acquire.service import AcquisitionService, make_adapters

    if not site.devices:
        raise ConfigError(f"{site.path}: devices: no [[devices]] to acquire from")
    adapters = make_adapters(site, list(site.devices), signals)
    port = port or free_port()
    listen = f"tcp/127.0.0.1:{port}"
    with tempfile.TemporaryDirectory(prefix="bridgeid-", ignore_cleanup_errors=True) as tmp:
        cfg = Path(tmp) / "site.toml"
        cfg.write_text(config_text, encoding="utf-8")
        child = PipelineChild(str(cfg), listen, log_dir=log_dir, passages=passages,
                              timeout=timeout, on_result=on_result, diagnose=diagnose,
                              view=view)
        if on_child is not None:
            on_child(child)
        stop = stop or threading.Event()
        acq = None
        try:
            ready_by = time.monotonic() + 30.0
            while not child.ready.wait(0.1):
                if stop.is_set():
                    return child, None
                if child.done.is_set() and child.error:
                    raise BridgeidError(child.error)
                if time.monotonic() > ready_by or child.done.is_set():
                    raise DeviceError("the pipeline process did not start: "
                                      + " | ".join(child.lines[-5:]))
            if child.view_notice:
                from pipeline.app.view import view_notice

                to_terminal([view_notice(child.view_notice)])
            # The child has read its site file: remove the folder now, so a parent killed
            # later (SIGKILL runs no `finally`) leaves nothing behind in the temp directory.
            shutil.rmtree(tmp, ignore_errors=True)
            acq = AcquisitionService(site, ZenohSettings("peer", (), (listen,)),
                                     adapters=adapters, on_status=on_status)
            try:
                first = acq.specs[0].channels[0].name
                if not acq.publisher.wait_for_subscribers("raw", first, timeout=10.0):
                    raise DeviceError(f"no pipeline subscribed to {first} on {listen}")
                acq.start()
                if on_acquiring is not None:
                    on_acquiring()
                deadline = time.monotonic() + timeout
                while (time.monotonic() < deadline and not child.done.is_set()
                       and not stop.is_set()):
                    if passages is not None and child.finished_passages() >= passages:
                        break
                    child.changed.wait(0.5)
                    child.changed.clear()
            finally:
                acq.stop()
            if not stop.is_set():
                child.done.wait(timeout=30.0)  # it drains and stops by itself
        finally:
            child.stop()
    return child, acq.counters if acq is not None else None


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
    os.makedirs(log_dir, exist_ok=True)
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


def run_live(config: str, log_dir: str, timeout: float | None,
             foxglove_port: int | None = None) -> int:
    """``bridgeid live``: the site's real devices, the pipeline in a child process; the device
    lines on stderr (:func:`format_device_lines`). Exit status: 128 + signal number when
    stopped by a signal, 1 when the pipeline failed or a device delivered no valid sample in
    the whole run (one line each), else 0. foxglove_port: the live view's port (None: the
    site's ``[live_view]``, else 8765 if free; 0: none)."""
    site = load_site(config)  # every [[devices]] problem, DBCs checked, before anything runs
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


