"""Clean stops of ``bridgeid demo`` (the same code path as ``bridgeid live``): a signal to the
parent mid-run, and the parent killed outright.

Each run is the real command in its own process, with its pipeline child; the test waits for the
first passage result on the parent's output (no sleeps), then signals it, and checks: the exit
status, one line on stderr and no traceback, no process left running with this run's log folder
on its command line, and an MCAP log whose footer was written (it opens without ``recover``).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from pipeline.core.transport import free_port
from replay.reader import open_log
from tests.support.foxglove_client import FoxgloveClient

pytestmark = pytest.mark.timeout(240)


def _processes_using(marker: str) -> list[int]:
    """Pids of running processes whose command line mentions ``marker`` (from /proc)."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                cmd = f.read().decode(errors="replace")
            with open(f"/proc/{entry}/stat", "rb") as f:
                state = f.read().split(b")")[-1].split()[0]
        except OSError:
            continue
        if marker in cmd and state != b"Z":
            pids.append(int(entry))
    return pids


class Demo:
    """``bridgeid demo --log-dir DIR`` in a process of its own, its live view on a free port
    (never the default 8765: parallel runs would share it); stdout read on a thread."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.view_port = free_port()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "pipeline.app.cli", "demo", "--log-dir", str(log_dir),
             "--foxglove-port", str(self.view_port)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.first_result = threading.Event()
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)
            if "passage 1: ok" in line:
                self.first_result.set()
        self.first_result.set()  # ended: let the test see why

    def finish(self, timeout: float) -> tuple[int, str]:
        try:
            rc = self.proc.wait(timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait(10)
        assert self.proc.stderr is not None
        return rc, self.proc.stderr.read()


def _child_gone(marker: str, timeout: float) -> bool:
    pause = threading.Event()
    for _ in range(int(timeout / 0.1)):  # a process's exit, polled with a deadline
        if not _processes_using(marker):
            return True
        pause.wait(0.1)
    return not _processes_using(marker)


def _log_is_closed(log_dir: Path) -> int:
    files = sorted(log_dir.glob("*.mcap"))
    assert files, "no log written"
    n = 0
    for f in files:
        with open_log(f) as log:  # raises (pointing at recover) when the footer is missing
            n += sum(1 for _ in log.messages(kinds=("raw",)))
    return n


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_mid_run_stops_everything_and_closes_the_log(tmp_path: Path, sig) -> None:
    demo = Demo(tmp_path / "log")
    assert demo.first_result.wait(150) and demo.proc.poll() is None, demo.lines[-5:]
    # the live view is serving a client when the signal comes
    viewer = FoxgloveClient(f"ws://127.0.0.1:{demo.view_port}")
    assert viewer.wait_for(lambda: bool(viewer.messages.get("/bridgeid/w/s4")), 30)
    demo.proc.send_signal(sig)
    t0 = time.monotonic()
    rc, err = demo.finish(60)
    print(f"\n{signal.Signals(sig).name}: stopped in {time.monotonic() - t0:.1f} s")
    assert viewer.closed.wait(10), "the live view outlived the run"
    viewer.close()
    assert rc == 128 + sig, (rc, err[-2000:])
    assert "Traceback" not in err, err[-3000:]
    assert f"stopped by {signal.Signals(sig).name}" in err
    assert _child_gone(str(tmp_path), 10.0), "the pipeline child outlived its parent"
    assert _log_is_closed(tmp_path / "log") > 0


def test_parent_killed_its_child_stops_by_itself_and_closes_the_log(tmp_path: Path) -> None:
    demo = Demo(tmp_path / "log")
    assert demo.first_result.wait(150) and demo.proc.poll() is None, demo.lines[-5:]
    demo.proc.kill()  # no handler runs: the child must notice on its own
    demo.finish(30)
    assert _child_gone(str(tmp_path), 30.0), "an orphaned pipeline child kept running"
    assert _log_is_closed(tmp_path / "log") > 0
