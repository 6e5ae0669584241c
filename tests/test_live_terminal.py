"""The field terminal of ``bridgeid live``: per-device lines (samples/s, rejects with an example,
the last fault), errors shown at once, a bad site file refused before anything starts, and a
non-zero exit when a device delivered nothing valid."""

from __future__ import annotations

import os
import queue
import subprocess
import sys
import threading
import time
from importlib import resources
from pathlib import Path

import pytest

from acquire.device_status import (
    REJECT_ALARM_S,
    DeviceHealth,
    alarm_s,
    no_data_reason,
    show_raw,
)
from acquire.sim_device import close_fds, open_raw_pty
from pipeline.app import supervise
from pipeline.app.cli import main
from pipeline.app.status_lines import format_device_lines
from pipeline.core.block import Event, SampleBlock

ROOT = Path(__file__).resolve().parents[1]
SITE = resources.files("pipeline.sites").joinpath("a2_span4.toml").read_text("utf-8")
DEVICE = """
[[devices]]
id = "laser4"
kind = "serial"
port = "{port}"
protocol = "plain"
rate_hz = 200.0
block_size = 20
[[devices.channels]]
name = "w:s4"
scale = 0.001
"""


def _site(tmp_path: Path, port: str, extra: str = "") -> Path:
    p = tmp_path / "site.toml"
    p.write_text(SITE + DEVICE.format(port=port) + extra, encoding="utf-8")
    return p


class _Live:
    """``bridgeid live`` in a subprocess; its stderr lines (with arrival times) on a queue."""

    def __init__(self, cfg: Path, logs: Path, timeout: float) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "pipeline.app.cli", "live", "--config", str(cfg),
             "--log-dir", str(logs), "--timeout", str(timeout), "--foxglove-port", "0"],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.lines: queue.Queue = queue.Queue()
        self.seen: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.put((time.monotonic(), line.rstrip("\n")))
        self.lines.put((time.monotonic(), None))

    def wait_for(self, text: str, timeout: float) -> float:
        """Arrival time of the first stderr line containing ``text``."""
        deadline = time.monotonic() + timeout
        while True:
            t, line = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            if line is None:
                raise AssertionError(f"live ended without {text!r}: {self.seen[-5:]}")
            self.seen.append(line)
            if text in line:
                return t

    def finish(self, timeout: float) -> int:
        rc = self.proc.wait(timeout)
        self._reader.join(5.0)
        while not self.lines.empty():
            _, line = self.lines.get()
            if line is not None:
                self.seen.append(line)
        self.proc.stderr.close()
        return rc


@pytest.fixture()
def garbage_port():
    """A pty whose device sends only malformed lines, 200 a second."""
    master, slave, path = open_raw_pty()
    stop = threading.Event()

    def send() -> None:
        while not stop.wait(0.005):  # pacing of the device, not synchronisation
            try:
                os.write(master, b"12.3.4 garbage \xff\r\n")
            except (BlockingIOError, OSError):
                pass  # nobody reads yet: a real device's bytes are lost then too

    t = threading.Thread(target=send, daemon=True)
    t.start()
    yield path
    stop.set()
    t.join(5.0)
    close_fds(master, slave)


def test_every_line_malformed_is_an_error_within_the_deadline_and_exit_1(tmp_path,
                                                                         garbage_port):
    run = _Live(_site(tmp_path, garbage_port), tmp_path / "logs", timeout=9.0)
    try:
        t0 = run.wait_for("bridgeid live: acquiring from laser4 (serial)", 60.0)
        run.wait_for("rejected malformed", 3.0)
        first = run.seen[-1]
        assert "e.g. '12.3.4 garbage \\xff\\r\\n'" not in first  # not text: shown in hex
        assert "e.g. 31 32 2e 33 2e 34 20 67 61 72 62 61 67 65 20 ff |" in first
        t_err = run.wait_for("[ERROR] laser4 (serial): every sample rejected for", 10.0)
        # Not before 5 s of nothing but rejects; the upper bound is the wait itself (a wall
        # clock bound would measure the machine's load, not the product).
        assert t_err - t0 >= REJECT_ALARM_S
        rc = run.finish(60.0)
    finally:
        if run.proc.poll() is None:
            run.proc.kill()
            run.finish(10.0)
    assert rc == 1
    assert run.seen[-1].startswith("bridgeid live: device 'laser4' delivered no valid sample: ")
    assert "rejected (malformed " in run.seen[-1]


def test_missing_port_is_an_error_at_once_and_exit_1(tmp_path):
    gone = tmp_path / "ttyUSB-gone"
    run = _Live(_site(tmp_path, str(gone)), tmp_path / "logs", timeout=3.0)
    try:
        run.wait_for("bridgeid live: acquiring from laser4", 60.0)
        run.wait_for("[ERROR] laser4 (serial): cannot open for", 5.0)
        # At once: the error is the first line about the device, not a later status.
        device_lines = [ln for ln in run.seen if "laser4 (serial)" in ln and "[" in ln[:2]]
        assert device_lines and device_lines[0].startswith("[ERROR] laser4 (serial): cannot")
        assert f"last fault 0 s ago (open): cannot open: [Errno 2] could not open port {gone}" \
        in run.seen[-1]
        rc = run.finish(60.0)
    finally:
        if run.proc.poll() is None:
            run.proc.kill()
            run.finish(10.0)
    assert rc == 1
    assert not any(line.startswith("[ok") for line in run.seen)
    assert run.seen[-1].startswith("bridgeid live: device 'laser4' delivered no valid sample: "
                                   "last fault: cannot open: ")


CAN_DEVICE = """
[[devices]]
id = "can0"
kind = "can"
interface = "virtual"
channel = "x"
rate_hz = 200.0
[[devices.channels]]
name = "w:s3"
message = "DISP_A"
"""


@pytest.mark.parametrize(("extra", "replace", "why"), [
    ("", ('protocol = "plain"', 'protocol = "plane"'),
     "devices[0].protocol: unknown protocol 'plane'"),
    (CAN_DEVICE + 'signal = "Disp9"\n', None,
     "devices[1].channels[0].signal: no signal 'Disp9'"),
    (CAN_DEVICE + 'signal = "Disp1"\ncounter = "seq"\n', None,
     "devices[1].channels[0].counter: no signal 'seq' in message 'DISP_A'"),
])
def test_bad_devices_refused_before_any_child_or_log(tmp_path, monkeypatch, capsys, extra,
                                                     replace, why):
    cfg = _site(tmp_path, "/dev/null", extra)
    if replace is not None:
        cfg.write_text(cfg.read_text().replace(*replace))
    started = []
    monkeypatch.setattr(supervise.subprocess, "Popen", lambda *a, **k: started.append(a))
    logs = tmp_path / "logs"
    assert main(["live", "--config", str(cfg), "--log-dir", str(logs)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == err.splitlines()[0] and err.startswith(f"bridgeid: error: {cfg}: {why}")
    assert started == [] and not logs.exists()


# ---- the health rules, on a clock of their own ------------------------------------------------

def _reject(raw: bytes) -> Event:
    return Event(kind="rejected", time_ns=0, source="d", data={"reason": "malformed"}, raw=raw)


def test_all_rejected_for_5_s_is_an_error_a_good_sample_clears_it():
    h = DeviceHealth("serial")
    h.add(_reject(b"x1\r\n"), now=100.0)
    h.add(_reject(b"x2\r\n"), now=104.9)
    assert h.snapshot(now=104.99)["state"] == "warn" and h.alarm_at() == 105.0
    st = h.snapshot(now=105.0)
    assert st["state"] == "error" and st["error"].startswith("every sample rejected for 5.0 s")
    assert st["rejected"] == {"malformed": {"count": 2, "example": "'x1\\r\\n'", "channel": ""}}
    import numpy as np

    h.add(SampleBlock(channel="w:s4", start_ns=0, rate_hz=200.0, values=np.zeros(3), seq=0,
                      units="m", source="d"), now=106.0)
    assert h.snapshot(now=106.0)["state"] == "ok" and h.alarm_at() is None
    h.add(_reject(b"x3"), now=107.0)  # a reject among good samples: counted, no error yet
    assert h.snapshot(now=111.9)["error"] is None and h.snapshot(now=111.9)["state"] == "warn"
    assert h.snapshot(now=112.0)["error"].startswith("every sample rejected for 5.0 s "
                                                     "(the last accepted 6.0 s ago)")


def test_alarm_window_covers_two_blocks_of_a_slow_device():
    from pipeline.core.site.devices import ChannelSpec, DeviceSpec

    def spec(rate: float, block: int) -> DeviceSpec:
        return DeviceSpec(id="d", kind="can", rate_hz=rate, block_size=block,
                          channels=(ChannelSpec("w:s1"),))

    assert alarm_s(spec(200.0, 20)) == REJECT_ALARM_S and alarm_s(spec(10.0, 100)) == 20.0


def test_samples_per_second_over_half_a_second_at_least():
    import numpy as np

    h = DeviceHealth("serial")
    h.snapshot(now=0.0)
    h.add(SampleBlock(channel="w:s4", start_ns=0, rate_hz=200.0, values=np.zeros(200), seq=0,
                      units="m", source="d"), now=0.9)
    assert h.snapshot(now=1.0)["rate_hz"] == 200.0
    assert h.snapshot(now=1.1)["rate_hz"] == 200.0  # an alarm's status right after: kept
    assert h.snapshot(now=2.0)["rate_hz"] == 0.0


def test_open_fault_is_an_error_until_the_reopen():
    h = DeviceHealth("serial")
    assert h.add(Event(kind="fault", time_ns=0, source="d",
                       data={"error": "cannot open: no /dev/ttyUSB0", "during": "open"}), now=1.0)
    st = h.snapshot(now=1.5)
    assert st["error"] == "cannot open for 0.5 s (see last fault)"
    assert st["last_fault"] == {"error": "cannot open: no /dev/ttyUSB0", "during": "open",
                                "age_s": 0.5}
    assert h.add(Event(kind="gap", time_ns=0, source="d", data={"reason": "fault"}), now=2.0)
    st = h.snapshot(now=2.0)
    assert st["error"] is None and st["last_fault"]["age_s"] == 1.0
    assert no_data_reason("d", st) == ("device 'd' delivered no valid sample: last fault: "
                                       "cannot open: no /dev/ttyUSB0")
    st["last_fault"]["error"] = "device 'd': gone"  # the adapter's prefix is not repeated
    assert no_data_reason("d", st).endswith("last fault: gone")


def test_raw_examples_escaped_or_hex_and_truncated():
    assert show_raw(b"12.5x\r\n") == "'12.5x\\r\\n'"
    assert show_raw(bytes([1, 2, 255])) == "01 02 ff"
    assert show_raw(b"a" * 30) == "'" + "a" * 24 + "' ... +6 B"
    assert show_raw(b"") == "(empty)"


def test_device_lines_show_rate_rejects_and_fault():
    st = {"devices": {"laser4": {
        "kind": "serial", "state": "error", "error": "every sample rejected for 5.0 s",
        "samples": 0, "rate_hz": 0.0, "gaps": 0, "faults": 1,
        "rejected": {"malformed": {"count": 7, "example": "'x\\r\\n'", "channel": ""}},
        "last_fault": {"error": "unplugged", "during": "poll", "age_s": 3.0}}}}
    assert format_device_lines(st) == [(
        "[ERROR] laser4 (serial): every sample rejected for 5.0 s | 0.0 samples/s | rejected "
        "malformed 7 e.g. 'x\\r\\n' | last fault 3 s ago (poll): unplugged")]


def test_acquisition_status_on_the_status_topic_and_in_the_log_at_once_on_a_fault(tmp_path):
    """The device health rides on the acquisition's bridgeid.Status message: on Zenoh's status
    topic, in the recorder and to on_status -- the fault of a missing port before the first
    regular status (status_every = 30 s)."""
    from acquire.service import AcquisitionService
    from pipeline.core import transport as tr
    from pipeline.core.site.config import parse_site
    from pipeline.core.wire import decode_json

    site = parse_site(SITE + DEVICE.format(port=tmp_path / "ttyUSB-gone"), "site.toml")
    logged: list[tuple[str, bytes]] = []

    class Recorder:
        def write_bytes(self, kind: str, data: bytes, **_kw) -> None:
            logged.append((kind, data))

    shown = threading.Event()
    session = tr.open_session(tr.loopback_settings())
    try:
        sub = tr.Subscriber(session, site.name, kinds={"status"})
        acq = AcquisitionService(site, session, recorder=Recorder(), status_every=30.0,
                                 on_status=lambda st: shown.set())
        t0 = time.monotonic()
        acq.start()
        try:
            msg = sub.get(timeout=5.0)
            # status_every is 30 s: a first status well before it is the "at once" one.
            assert time.monotonic() - t0 < 15.0 and shown.wait(5.0)
        finally:
            acq.stop()
        sub.close()
    finally:
        session.close()
    st = msg.decoded
    assert st["node"] == "acquisition" and st["devices"]["laser4"]["state"] == "error"
    assert st["devices"]["laser4"]["last_fault"]["during"] == "open"
    statuses = [decode_json(d) for k, d in logged if k == "status"]
    assert statuses[0]["devices"]["laser4"]["error"].startswith("cannot open for")
    assert [k for k, _ in logged].count("event") >= 1  # the fault event itself
