"""``bridgeid pipeline``: the pipeline process alone: subscribe, log, identify, publish results."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time

from pipeline.app.status_lines import format_status_line
from pipeline.core.errors import BridgeidError, ProcessLostError
from pipeline.core.site.config import SiteConfig, load_site
from pipeline.core.site.live_view import LiveViewRequest, resolve_live_view
from pipeline.core.transport import ZenohSettings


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
    Foxglove live view to serve (:func:`start_view`), started before anything else.

    A fatal error (the log folder unusable, the disk full, the parent gone) stops everything
    (the log closed), then says one line and returns its status (:mod:`pipeline.core.exit_status`);
    with ``json_lines`` the line is ``ERROR <why>`` on stdout, for the parent to report. With
    ``parent_pid`` an ``ALIVE`` line comes every ``idle`` s: the parent's sign of life."""
    out = _Lines()
    try:
        return _run_pipeline(site, settings, out, log_dir=log_dir, passages=passages,
                             timeout=timeout, idle=idle, json_lines=json_lines, quiet=quiet,
                             diagnose=diagnose, parent_pid=parent_pid, view=view)
    except BridgeidError as exc:
        if not json_lines:
            raise
        out.print(f"ERROR {exc}")
        if parent_pid is None:  # nobody relays the line: say it where errors go too
            print(f"bridgeid: error: {exc}", file=sys.stderr)
        return exc.exit_status


def _run_pipeline(site: SiteConfig, settings: ZenohSettings, out: _Lines, *,
                  log_dir: str | None, passages: int | None, timeout: float | None,
                  idle: float, json_lines: bool, quiet: bool, diagnose: bool,
                  parent_pid: int | None, view: LiveViewRequest | None) -> int:
    from pipeline.app.summary import format_result_line
    from pipeline.app.view import VIEW_FAILED, start_view, view_notice
    from pipeline.service.process import PipelineService
    from pipeline.service.recorder import check_log_directory

    if log_dir is not None:  # before the view, the session or any file: one line, status 4
        check_log_directory(log_dir, site.logging.min_free_bytes)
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
    fatal: BridgeidError | None = None
    try:
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            while not stop.is_set():
                svc.run(timeout=idle)
                if parent_pid is not None:
                    out.print("ALIVE")
                if parent_pid is not None and (out.gone.is_set()
                                               or os.getppid() != parent_pid):
                    # the parent died or stopped reading us: stop, close the log, status 5
                    fatal = ProcessLostError(
                        f"pipeline: its parent (pid {parent_pid}) is gone or stopped "
                        "reading; stopped"
                        + (f", log closed in {log_dir}" if log_dir else ""))
                    break
                if out.gone.is_set():
                    break  # nobody reads us any more (a closed pipe): stop, close the log
                if deadline is not None and time.monotonic() > deadline:
                    break
                if passages is not None and svc.pipeline.counters.passages >= passages and (
                        svc.pipeline.pending_diagnoses == 0
                        and time.monotonic() - svc.last_message_at > idle):
                    break
            if svc.log_error is None:
                svc.drain()  # not after a fatal error: data keep coming, the log is stopped
        except BridgeidError as exc:
            fatal = exc
        # the log stopped (disk full): the service stopped with it; close everything, say so
        fatal = svc.log_error or fatal
        if fatal is not None and json_lines:
            out.print(f"ERROR {fatal}")  # at once: the parent stops the devices meanwhile
        summary = {"results": svc.n_results, "received": svc.received,
                   "blocks": svc.pipeline.counters.blocks,
                   "log": svc.recorder.summary() if svc.recorder else None,
                   "latency_ms": list(svc.latencies_ms),
                   "view": None if live_view is None else {
                       "url": live_view.url, "served": live_view.served,
                       "dropped": live_view.dropped,
                       "refused": dict(live_view.guard.refused) if live_view.guard else {}}}
    finally:
        svc.close()
        if live_view is not None:
            live_view.close()
    out.print("SUMMARY " + json.dumps(summary))
    if fatal is not None:
        if not json_lines:
            raise fatal
        if parent_pid is None or isinstance(fatal, ProcessLostError):
            print(f"bridgeid: error: {fatal}", file=sys.stderr)  # nobody relays the line
        return fatal.exit_status
    if signals and signals[0] == signal.SIGINT:
        # Ctrl-C: the shell's status for it. SIGTERM is how a parent (demo, live) asks its
        # child to stop: a stop as asked, exit 0.
        where = f"; log closed in {log_dir}" if log_dir else ""
        print(f"bridgeid pipeline: stopped by SIGINT{where}", file=sys.stderr)
        return 128 + signal.SIGINT
    return 0


def run(args) -> int:
    from pipeline.app.endpoints import pipeline_settings

    site = load_site(args.config, where=args.site_path)
    return run_pipeline(site, pipeline_settings(site, args.listen, args.connect),
                        log_dir=args.log_dir, passages=args.passages, timeout=args.timeout,
                        json_lines=args.json_lines, diagnose=args.diagnose,
                        parent_pid=args.parent_pid,
                        view=resolve_live_view(site.live_view, args.foxglove_port, 0,
                                               if_free=args.foxglove_if_free))
