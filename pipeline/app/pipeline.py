"""``bridgeid pipeline``: the pipeline process alone: subscribe, log, identify, publish results."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time

from pipeline.app.status_lines import format_status_line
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


def run(args) -> int:
    from pipeline.app.endpoints import pipeline_settings

    site = load_site(args.config, where=args.site_path)
    return run_pipeline(site, pipeline_settings(site, args.listen, args.connect),
                        log_dir=args.log_dir, passages=args.passages, timeout=args.timeout,
                        json_lines=args.json_lines, diagnose=args.diagnose,
                        parent_pid=args.parent_pid,
                        view=resolve_live_view(site.live_view, args.foxglove_port, 0,
                                               if_free=args.foxglove_if_free))
