"""The pipeline as a child process of ``live`` and ``demo``, and how both stop.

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

Failing. Neither process waits forever on the other. The log folder is checked before any
device opens (:func:`~pipeline.service.recorder.check_log_directory`). The child says
``ALIVE`` every second; a child silent for :data:`CHILD_SILENT_S` s is killed. A child that
ends on its own with a fatal error (``ERROR <why>`` and its status, e.g. 4 for a full disk) or
dies (a signal, a crash) ends the run: the acquisition stops and the parent raises the error of
that status (:func:`~pipeline.core.errors.error_for_status`), so ``live``/``demo`` exit with it
after one line (:mod:`pipeline.core.exit_status`).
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

from pipeline.app.status_lines import to_terminal
from pipeline.core.errors import (
    BridgeidError,
    ConfigError,
    DeviceError,
    ProcessLostError,
    error_for_status,
)
from pipeline.core.site.config import SiteConfig
from pipeline.core.site.live_view import LiveViewRequest
from pipeline.core.transport import ZenohSettings, free_port

#: the longest a running pipeline child may print nothing (it says ALIVE each second), s
CHILD_SILENT_S = 30.0
#: after its output ends, the longest the child's exit is waited for, s
CHILD_EXIT_WAIT_S = 10.0


class PipelineChild:
    """A ``bridgeid pipeline`` child process; its output lines are parsed on a thread."""

    def __init__(self, config_path: str, listen: str, *, log_dir: str | None,
                 passages: int | None, timeout: float, on_result=None,
                 diagnose: bool = True, view: LiveViewRequest | None = None,
                 site_path: str | None = None) -> None:
        from pipeline.app.view import child_view_args

        cmd = [sys.executable, "-m", "pipeline.app.cli", "pipeline", "--config", config_path,
               "--listen", listen, "--timeout", str(timeout), "--json-lines",
               "--parent-pid", str(os.getpid()), *child_view_args(view)]
        if not diagnose:
            cmd.append("--no-diagnose")
        if site_path is not None:  # config_path is a copy: its relative paths mean site_path's
            cmd += ["--site-path", site_path]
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
        self.error: str | None = None  # why the child refused to start or stopped (ERROR)
        self.last_line_at = time.monotonic()  # when the child last said anything
        self._on_result = on_result or (lambda r: None)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.last_line_at = time.monotonic()
            line = line.rstrip("\n")
            if line == "ALIVE":
                continue  # a sign of life only
            self.lines.append(line)
            if line == "READY":
                self.ready.set()
            elif line.startswith(("VIEW ", "VIEW-OFF ")):
                self.view_notice = line
            elif line.startswith("ERROR "):
                self.error = line[6:]
                self.changed.set()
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

    def silent_for(self) -> float:
        """Seconds since the child last printed a line."""
        return time.monotonic() - self.last_line_at

    def failure(self) -> BridgeidError | None:
        """The error of a child that has ended by itself other than as asked (None while it runs
        or after a clean end): its own ERROR line with its status, or how it died."""
        try:
            rc = self.proc.wait(CHILD_EXIT_WAIT_S) if self.done.is_set() else self.proc.poll()
        except subprocess.TimeoutExpired:
            return None
        if rc is None or rc == 0:
            return None
        if self.error:
            return error_for_status(rc, self.error)
        if rc < 0:
            how = f"was killed by {signal.Signals(-rc).name}"
        else:
            how = f"failed (exit status {rc})"
        return ProcessLostError(f"the pipeline process (pid {self.proc.pid}) {how}; the run "
                                "is stopped (a log it left without a footer: bridgeid recover)")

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


def _file_origin(where: str) -> str | None:
    """The absolute path of the site file a site was read from (None: an embedded text, named
    ``<...>``): the child's copy resolves its relative paths (dbc, eds, TLS) against it."""
    return None if not where or where.startswith("<") else os.path.abspath(where)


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
    from pipeline.service.recorder import check_log_directory

    if not site.devices:
        raise ConfigError(f"{site.path}: devices: no [[devices]] to acquire from")
    adapters = make_adapters(site, list(site.devices), signals)  # opens nothing
    if log_dir is not None:  # before any device opens: one line and status 4, nothing started
        check_log_directory(log_dir, site.logging.min_free_bytes)
    port = port or free_port()
    listen = f"tcp/127.0.0.1:{port}"
    with tempfile.TemporaryDirectory(prefix="bridgeid-", ignore_cleanup_errors=True) as tmp:
        cfg = Path(tmp) / "site.toml"
        cfg.write_text(config_text, encoding="utf-8")
        child = PipelineChild(str(cfg), listen, log_dir=log_dir, passages=passages,
                              timeout=timeout, on_result=on_result, diagnose=diagnose,
                              view=view, site_path=_file_origin(site.path))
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
                    raise child.failure() or BridgeidError(child.error)
                if time.monotonic() > ready_by or child.done.is_set():
                    raise DeviceError("the pipeline process did not start: "
                                      + " | ".join(child.lines[-5:]))
            if child.view_notice:
                from pipeline.app.view import view_notice

                to_terminal([view_notice(child.view_notice)])
            # The child has read its site file: remove the folder now, so a parent killed
            # later (SIGKILL runs no `finally`) leaves nothing behind in the temp directory.
            shutil.rmtree(tmp, ignore_errors=True)
            acq = AcquisitionService(site, ZenohSettings(mode="peer", connect=(listen,)),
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
                       and not stop.is_set() and not child.error):
                    if passages is not None and child.finished_passages() >= passages:
                        break
                    if child.silent_for() > CHILD_SILENT_S:
                        child.proc.kill()
                        raise ProcessLostError(
                            f"the pipeline process (pid {child.proc.pid}) said nothing for "
                            f"{CHILD_SILENT_S:.0f} s; killed it and stopped the run")
                    child.changed.wait(0.5)
                    child.changed.clear()
            finally:
                acq.stop()
            if not stop.is_set():
                child.done.wait(timeout=30.0)  # it drains and stops by itself
                failure = child.failure()
                if failure is not None:
                    raise failure
        finally:
            child.stop()
    return child, acq.counters if acq is not None else None
