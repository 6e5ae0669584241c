"""Fail safe on the live path (``live``, ``demo``, ``pipeline``): every fatal error ends the
whole process tree within seconds, with one line naming the cause and the exit status of
:mod:`pipeline.core.exit_status`; the log folder is checked before any device opens; a full
disk closes a valid log.

One test per probe of the issue: a log folder that cannot be made (under /proc), a read-only
one (a read-only tmpfs), one that fills mid-run (a tmpfs just above the free-space floor, and
one with no floor that really fills: ENOSPC). Then the pair watching each other: the pipeline
child killed, or stopped (SIGSTOP) and silent. Each run is the real command (or the run of
``live``/``demo``, ``run_with_child_pipeline``) with the simulated demo devices; process-tree
checks look for any process still naming the run's log folder.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from importlib import resources
from pathlib import Path

import pytest
from mcap.reader import make_reader

from pipeline.core import exit_status
from pipeline.core.errors import LogSpaceError, ProcessLostError
from pipeline.core.site.config import parse_site
from pipeline.core.transport import free_port
from pipeline.sim.streams import passage_series
from tests.support.processes import all_gone, processes_using, tmpfs

pytestmark = pytest.mark.timeout(240)
ROOT = Path(__file__).resolve().parent.parent
DEMO_TOML = resources.files("pipeline.sites").joinpath("demo.toml").read_text("utf-8")
#: launch to exit of a command refused at its start: the interpreter and imports take 4-6 s
#: on this 2-core machine under load, the refusal itself is immediate
START_REFUSAL_S = 15.0
#: a fault mid-run (the log closed) to the exit of the whole tree
FAULT_TO_EXIT_S = 10.0


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "pipeline.app.cli", *args]


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err, err[-3000:]
    assert len(lines) == 1 and lines[0].startswith("bridgeid: error: "), err[-3000:]
    return lines[0]


def _messages_in_closed_logs(folder: Path) -> int:
    files = sorted(folder.glob("*.mcap"))
    assert files, f"no log in {folder}"
    n = 0
    for f in files:
        with open(f, "rb") as fh:  # the seeking reader needs the footer and summary
            n += sum(1 for _ in make_reader(fh).iter_messages())
    return n


# -- the log folder, checked before anything starts -------------------------------------------


def test_pipeline_log_dir_under_proc_exits_4_at_once(tmp_path: Path) -> None:
    cfg = tmp_path / "site.toml"
    cfg.write_text(DEMO_TOML, encoding="utf-8")
    log_dir = f"/proc/bridgeid-{uuid.uuid4().hex[:8]}/logs"  # nobody can create it
    t0 = time.monotonic()
    r = subprocess.run(_cli("pipeline", "--config", str(cfg), "--listen",
                            f"tcp/127.0.0.1:{free_port()}", "--log-dir", log_dir,
                            "--timeout", "120"), check=False, cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    took = time.monotonic() - t0
    print(f"\npipeline --log-dir under /proc: exit {r.returncode} in {took:.1f} s")
    assert r.returncode == exit_status.LOG_NOT_WRITABLE == 4
    line = _one_error_line(r.stderr)
    assert f"log directory {log_dir} cannot be created" in line and "--log-dir" in line
    assert took < START_REFUSAL_S
    assert not processes_using(log_dir)


def test_demo_on_a_read_only_mount_exits_4_before_any_device(tmp_path: Path) -> None:
    with tmpfs(tmp_path, "1m", read_only=True) as ro:
        t0 = time.monotonic()
        r = subprocess.run(_cli("demo", "--log-dir", str(ro), "--foxglove-port", "0"),
                           check=False, cwd=ROOT, capture_output=True, text=True, timeout=120)
        took = time.monotonic() - t0
        print(f"\ndemo on a read-only mount: exit {r.returncode} in {took:.1f} s")
        assert r.returncode == 4, r.stderr[-2000:]
        line = _one_error_line(r.stderr)
        assert f"log directory {ro} is not writable: Read-only file system" in line
        assert "results as they arrive" in r.stdout and "passage" not in r.stdout.split(
            "results as they arrive")[1]  # nothing acquired
        assert took < START_REFUSAL_S
        assert not processes_using(str(ro))  # no pipeline child was ever started


# -- the log folder fills mid-run -------------------------------------------------------------


def test_demo_stops_at_the_free_space_floor_with_a_closed_log(tmp_path: Path) -> None:
    # 200.5 MiB: the default 200 MiB floor is met after half a MiB of log, mid-run
    with tmpfs(tmp_path, "205312k") as fs:
        t0 = time.monotonic()
        proc = subprocess.Popen(_cli("demo", "--log-dir", str(fs), "--foxglove-port", "0"),
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        out, err = proc.communicate(timeout=180)
        ended = time.time()
        logs = sorted(fs.glob("*.mcap"))
        closed_at = max(f.stat().st_mtime for f in logs)  # the footer's write: the fault
        print(f"\ndemo at the floor: exit {proc.returncode} after {time.monotonic() - t0:.1f} "
              f"s, {ended - closed_at:.1f} s after its log closed")
        assert proc.returncode == 4, err[-2000:]
        line = _one_error_line(err)
        assert "below the floor of 200.0 MiB ([logging] min_free_bytes)" in line
        assert "closed and readable" in line and str(logs[-1]) in line
        assert ended - closed_at < FAULT_TO_EXIT_S
        assert all_gone(str(fs), 10.0), processes_using(str(fs))
        kept = _messages_in_closed_logs(fs)
        assert f"{kept} messages" in line
        from replay.reader import open_log

        with open_log(logs[-1]) as log:
            logged = [m.decoded for m in log.messages(kinds=("result",))]
        printed = [ln for ln in out.splitlines() if ln.startswith("  passage ")]
        assert len(logged) <= len(printed)  # every result logged was published


def _demo_text(extra: str) -> str:
    return DEMO_TOML + extra


def test_enospc_mid_run_closes_the_log_and_ends_the_tree(tmp_path: Path) -> None:
    """No floor, a 640 KiB disk (the reserve takes 288 KiB of it, the log of three passages
    would be 0.9 MiB): the write that meets ENOSPC goes into the reserve, the log is
    closed, the child exits 4 and the run raises LogSpaceError (``live``/``demo`` exit 4)."""
    from pipeline.app.supervise import run_with_child_pipeline

    text = _demo_text("\n[logging]\nmin_free_bytes = 0\nchunk_size = 16384\n"
                      "rotate_bytes = 4000000\n")
    site = parse_site(text, "<demo, tiny disk>")
    series = passage_series(site)
    children = []
    with tmpfs(tmp_path, "640k") as fs:
        t0 = time.monotonic()
        with pytest.raises(LogSpaceError) as caught:
            run_with_child_pipeline(site, text, signals=series.signals, log_dir=str(fs),
                                    passages=3, timeout=120.0, on_child=children.append)
        raised = time.time()
        child = children[0]
        closed_at = max(f.stat().st_mtime for f in fs.glob("*.mcap"))
        print(f"\nENOSPC: raised after {time.monotonic() - t0:.1f} s, "
              f"{raised - closed_at:.1f} s after the log closed: {caught.value}")
        assert "disk full in" in str(caught.value) and "closed and readable" in str(caught.value)
        assert caught.value.exit_status == 4
        assert child.proc.returncode == 4
        assert raised - closed_at < FAULT_TO_EXIT_S
        kept = _messages_in_closed_logs(fs)
        assert kept > 100 and f"{kept} messages" in str(caught.value)
        assert not list(fs.glob(".bridgeid-space-reserve*"))


# -- the pair watches each other --------------------------------------------------------------


def test_demo_whose_pipeline_child_is_killed_exits_5_at_once(tmp_path: Path) -> None:
    log_dir = tmp_path / "log"
    proc = subprocess.Popen(_cli("demo", "--log-dir", str(log_dir), "--foxglove-port", "0"),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = threading.Event()
    lines: list[str] = []

    def read() -> None:
        for line in proc.stdout:
            lines.append(line)
            if "passage 1: ok" in line:
                first.set()
        first.set()

    threading.Thread(target=read, daemon=True).start()
    try:
        assert first.wait(150) and proc.poll() is None, lines[-5:]
        (child,) = set(processes_using(str(log_dir))) & set(processes_using("--parent-pid"))
        os.kill(child, signal.SIGKILL)
        t0 = time.monotonic()
        rc = proc.wait(60)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    err = proc.stderr.read()
    print(f"\npipeline child killed: the demo exited {rc} {took:.1f} s later")
    assert rc == exit_status.PROCESS_LOST == 5
    line = _one_error_line(err)
    assert f"pipeline process (pid {child}) was killed by SIGKILL" in line
    assert "bridgeid recover" in line
    assert took < FAULT_TO_EXIT_S
    assert all_gone(str(log_dir), 10.0)


def test_a_silent_pipeline_child_is_killed_and_the_run_stopped(tmp_path: Path,
                                                               monkeypatch) -> None:
    """A child that stops answering (SIGSTOP: alive, silent) is killed after CHILD_SILENT_S
    (3 s here, 30 s in the product), the devices stopped, ProcessLostError raised."""
    from pipeline.app import supervise

    monkeypatch.setattr(supervise, "CHILD_SILENT_S", 3.0)
    site = parse_site(DEMO_TOML, "<demo>")
    series = passage_series(site)
    children = []

    def on_acquiring() -> None:
        os.kill(children[0].proc.pid, signal.SIGSTOP)

    t0 = time.monotonic()
    with pytest.raises(ProcessLostError, match=r"said nothing for 3 s; killed it") as caught:
        supervise.run_with_child_pipeline(
            site, DEMO_TOML, signals=series.signals, log_dir=str(tmp_path / "log"),
            passages=3, timeout=120.0, on_child=children.append, on_acquiring=on_acquiring)
    took = time.monotonic() - t0
    print(f"\nsilent child: {caught.value} ({took:.1f} s after the devices started)")
    assert caught.value.exit_status == 5
    assert children[0].proc.poll() == -signal.SIGKILL
    assert took < 3.0 + FAULT_TO_EXIT_S
    assert all_gone(str(tmp_path / "log"), 10.0)
