"""The Foxglove live view (pipeline/service/live_view.py): a real short demo run (acquisition
here, the pipeline child serving the view) watched by a real WebSocket client; ``--foxglove-port
0`` serves nothing; a port in use (chosen: error; the default: warning, the run goes on); the
``[live_view]`` table; the decimator and the load track it plots; the committed layout.

Every port is chosen free by the test; the client synchronises on messages, never on sleeps.
"""

from __future__ import annotations

import json
import math
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
from dataclasses import replace
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from pipeline.app.cli import main
from pipeline.app.view import child_view_args
from pipeline.core.block import Event, SampleBlock
from pipeline.core.errors import ConfigError
from pipeline.core.site.config import parse_site
from pipeline.core.site.live_view import (
    DEFAULT_VIEW_PORT,
    LiveViewRequest,
    parse_live_view,
    resolve_live_view,
)
from pipeline.core.transport import free_port
from pipeline.service.live_view import LiveView
from pipeline.service.live_view_layout import layout, layout_json, plotted_topics
from pipeline.sim.streams import passage_series
from pipeline.stream.decimate import Decimator, decimate
from pipeline.stream.load_track import LoadTrack
from replay.reader import open_log
from tests.support.foxglove_client import FoxgloveClient, run_watched

pytestmark = pytest.mark.timeout(240)
ROOT = Path(__file__).resolve().parent.parent
DEMO_TOML = resources.files("pipeline.sites").joinpath("demo.toml").read_text("utf-8")


def demo_text(passages: int) -> str:
    return DEMO_TOML.replace("passages = 3", f"passages = {passages}")


def listening_ports(pid: int) -> set[int]:
    """TCP ports process ``pid`` listens on (its socket inodes matched in /proc/net/tcp{,6})."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            for row in f.readlines()[1:]:
                cols = row.split()
                if cols[3] == "0A" and cols[9] in inodes:  # 0A: LISTEN
                    ports.add(int(cols[1].rsplit(":", 1)[1], 16))
    return ports


class PipelineProcess:
    """``bridgeid pipeline`` on loopback in a process of its own; stdout lines on a queue."""

    def __init__(self, tmp: Path, *extra: str) -> None:
        cfg = tmp / "site.toml"
        cfg.write_text(demo_text(1), encoding="utf-8")
        self.zenoh_port = free_port()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "pipeline.app.cli", "pipeline", "--config", str(cfg),
             "--listen", f"tcp/127.0.0.1:{self.zenoh_port}", "--json-lines", "--timeout", "60",
             *extra], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def until(self, prefix: str, timeout: float = 120.0) -> list[str]:
        """Lines up to and including the first starting with ``prefix``."""
        seen = []
        while True:
            line = self.lines.get(timeout=timeout)
            assert line is not None, f"ended before {prefix!r}: {seen}"
            seen.append(line)
            if line.startswith(prefix):
                return seen

    def signal_stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)

    def stop(self) -> tuple[int, str]:
        self.signal_stop()
        try:
            rc = self.proc.wait(30)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait(10)
        return rc, self.proc.stderr.read()


@pytest.fixture
def occupied_port():
    """A port something else listens on, 127.0.0.1."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    yield s.getsockname()[1]
    s.close()


# -- a real run --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def watched_run(tmp_path_factory):
    """One demo passage through acquisition + pipeline child, the view on a free port, a
    client subscribed to everything from READY (before the acquisition starts)."""
    log_dir = tmp_path_factory.mktemp("log")
    text = demo_text(1)
    site = parse_site(text, "<demo>")
    series = passage_series(site)
    (child, _), client = run_watched(site, text, series.signals, log_dir, free_port(),
                                     passages=1)
    with open_log(min(log_dir.glob("*.mcap"))) as log:
        logged = [(m.kind, m.decoded) for m in log.messages(kinds=("raw", "result"))]
    return site, child, client, logged


def test_the_client_gets_server_info_and_every_channel_the_layout_plots(watched_run):
    site, child, client, _ = watched_run
    assert client.subprotocol == "foxglove.sdk.v1"
    assert client.server_info["name"] == f"bridgeid {site.name}"
    assert child.view_notice.startswith("VIEW ws://127.0.0.1:")
    missing = plotted_topics(layout(site)) - client.topics()
    assert not missing, missing
    assert all(ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
               for ch in client.channels.values())


def test_displacements_are_the_logged_blocks_decimated_to_100_hz(watched_run):
    _, _, client, logged = watched_run
    for channel in ("w:s3", "w:s4"):
        shown = client.messages[f"/bridgeid/{channel.replace(':', '/')}"]
        assert len(shown) > 1000, len(shown)
        blocks = [b for kind, b in logged if kind == "raw" and b.channel == channel]
        values = np.concatenate([b.values for b in blocks])
        expected = decimate(values, blocks[0].start_ns, blocks[0].rate_hz, 2)  # 200 → 100 Hz
        by_time = dict(zip(expected.t_ns.tolist(), zip(expected.mean.tolist(),
                                                       expected.min.tolist(),
                                                       expected.max.tolist())))
        for t, msg in shown:
            assert (msg["value"], msg["min"], msg["max"]) == by_time[t]
        times = np.array([t for t, _ in shown])
        assert set(np.diff(times).tolist()) == {10_000_000}  # ns: 100 Hz, none dropped
        peak = max(msg["max"] for _, msg in shown)
        assert 1e-3 < peak < 0.05 and all(math.isfinite(m["value"]) for _, m in shown)


def test_integrals_loads_events_and_passage_state(watched_run):
    site, child, client, _ = watched_run
    result = next(r for r in child.results if r["stage"] == "identify")
    for s in result["per_sensor"]:  # the raw running ∫w dt ends at the sensor's W0
        last = client.messages[f"/bridgeid/integral/w/{s['id']}"][-1][1]["value"]
        assert last == pytest.approx(s["W0"], rel=0.01)
    speed = result["vehicles"][0]["speed"]
    loads = [m for _, m in client.messages["/bridgeid/load"]]
    assert max(m["force"] for m in loads) == pytest.approx(409e3)
    total = 409e3 * site.structure.length / speed
    assert max(m["integral"] for m in loads) == pytest.approx(total, rel=1e-4)
    kinds = [m["kind"] for _, m in client.messages["/bridgeid/event"]]
    assert kinds.count("axle") >= 2 and "vehicle" in kinds
    states = [m["state"] for _, m in client.messages["/bridgeid/passage"]]
    assert states[:2] == ["passage", "idle"]


def test_the_result_shown_is_the_result_published_and_logged(watched_run):
    _, child, client, logged = watched_run
    printed = [r for r in child.results]
    shown = [m for _, m in client.messages["/bridgeid/result"]]
    in_log = [r for kind, r in logged if kind == "result"]
    assert shown == printed == in_log and len(shown) == 2  # identify, then diagnosis
    ident = shown[0]
    ei = next(m for _, m in client.messages["/bridgeid/ei"])
    assert (ei["EI"], ei["EI_std"], ei["passage"]) == (ident["EI"], ident["EI_std"], 1)
    assert ei["EI_std"] > 0
    for s in ident["per_sensor"]:
        mine = client.messages[f"/bridgeid/ei/{s['id']}"][0][1]
        assert (mine["EI"], mine["EI_std"]) == (s["EI"], s["EI_std"])


def test_the_view_dropped_nothing_and_says_what_it_served(watched_run):
    _, child, client, _ = watched_run
    view = child.summary["view"]
    received = sum(len(v) for v in client.messages.values())
    assert view["dropped"] == 0 and view["served"] >= received > 0, (view, received)


# -- ports --------------------------------------------------------------------------------------


def test_port_zero_serves_nothing_and_a_port_serves(tmp_path: Path) -> None:
    off = PipelineProcess(tmp_path, "--foxglove-port", "0")
    port = free_port()
    on = PipelineProcess(tmp_path, "--foxglove-port", str(port))
    try:
        off_lines, on_lines = off.until("READY"), on.until("READY")
        off_ports, on_ports = listening_ports(off.proc.pid), listening_ports(on.proc.pid)
    finally:
        off.signal_stop()  # both stop at once
        (off_rc, off_err), (on_rc, on_err) = off.stop(), on.stop()
    assert off_lines == ["READY"] and off_ports == {off.zenoh_port}, (off_lines, off_ports)
    assert on_lines == [f"VIEW ws://127.0.0.1:{port}", "READY"], on_lines
    # the view's port is the guard's; the SDK's server behind it has a loopback port of its own
    assert {on.zenoh_port, port} < on_ports and len(on_ports) == 3, (on_ports, on.zenoh_port,
                                                                     port)
    assert (off_rc, on_rc) == (0, 0), (off_err[-2000:], on_err[-2000:])


def test_a_chosen_port_in_use_is_an_error_before_anything_starts(tmp_path, occupied_port,
                                                                 capsys) -> None:
    logs = tmp_path / "logs"
    assert main(["demo", "--log-dir", str(logs), "--foxglove-port", str(occupied_port)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [(f"bridgeid: error: live view: port {occupied_port} on 127.0.0.1 is in use "
                   "(chosen with --foxglove-port or [live_view] port; 0: no view)")], err
    assert not list(logs.glob("*.mcap"))  # the child stopped before its log


def test_the_default_port_in_use_warns_and_the_pipeline_goes_on(tmp_path, occupied_port):
    request = resolve_live_view(None, None, DEFAULT_VIEW_PORT)
    assert (request.port, request.required) == (DEFAULT_VIEW_PORT, False)
    # how live/demo pass their default on to the child: served only if free
    args = child_view_args(replace(request, port=occupied_port))
    assert args == ["--foxglove-port", str(occupied_port), "--foxglove-if-free"]
    proc = PipelineProcess(tmp_path, *args, "--log-dir", str(tmp_path / "logs"))
    try:
        lines = proc.until("READY")
        assert lines == [(f"VIEW-OFF live view: port {occupied_port} on 127.0.0.1 is in use; "
                         "going on without it (--foxglove-port N: another port, 0: none)"),
                         "READY"]
        assert proc.proc.poll() is None
    finally:
        rc, err = proc.stop()
    assert rc == 0 and "Traceback" not in err
    assert list((tmp_path / "logs").glob("*.mcap"))  # it ran and logged


# -- the [live_view] table ----------------------------------------------------------------------


def _with_view(table: str) -> str:
    return demo_text(1) + "\n[live_view]\n" + table + "\n"


@pytest.mark.parametrize("table, message", [
    ('host = "10.1.2.3"', ("<s>: live_view.host: '10.1.2.3' is not a loopback address; serving "
                          "the live view on another interface needs 'remote = true' in "
                          "[live_view]")),
    ('host = "0.0.0.0"\nremote = true', ("<s>: live_view.host: give an explicit interface "
                                        "address, not a wildcard ('0.0.0.0')")),
    ('host = "bridge-laptop"\nremote = true', ("<s>: live_view.host: expected an IP address or "
                                              "'localhost', got 'bridge-laptop'")),
    ("port = 70000", "<s>: live_view.port: must be 0..65535 (0: no view), got 70000"),
    ("prot = 8765", ("<s>: live_view.prot: unknown key; did you mean 'port'? (allowed in "
                     "[live_view]: host, port, remote, max_rate_hz)")),
    ("max_rate_hz = 0.1", "<s>: live_view.max_rate_hz: 0.1 Hz is outside [1, 1000] Hz"),
])
def test_live_view_table_errors_name_the_key(table, message) -> None:
    with pytest.raises(ConfigError) as err:
        parse_site(_with_view(table), "<s>")
    assert str(err.value) == message


def test_a_non_loopback_host_without_the_declaration_is_refused_by_the_command(
        tmp_path, capsys) -> None:
    cfg = tmp_path / "site.toml"
    cfg.write_text(_with_view('host = "192.168.7.20"\nport = 8800'), encoding="utf-8")
    rc = main(["pipeline", "--config", str(cfg), "--listen",
               f"tcp/127.0.0.1:{free_port()}", "--timeout", "1"])
    assert rc == 2
    assert "live_view.host: '192.168.7.20' is not a loopback address" in capsys.readouterr().err


def test_declared_remote_host_and_the_order_of_the_port() -> None:
    view = parse_site(_with_view('host = "192.168.7.20"\nremote = true\nport = 8800'),
                      "<s>").live_view
    assert (view.host, view.port, view.remote) == ("192.168.7.20", 8800, True)
    assert resolve_live_view(view, None, DEFAULT_VIEW_PORT) == LiveViewRequest(
        "192.168.7.20", 8800, 100.0, True)  # the site's port is chosen: required
    assert resolve_live_view(view, 9000, DEFAULT_VIEW_PORT).port == 9000  # the command wins
    assert resolve_live_view(view, 0, DEFAULT_VIEW_PORT) is None
    assert resolve_live_view(None, None, 0) is None  # `bridgeid pipeline` alone: no view
    assert parse_live_view({"host": "::1"}, "<s>").host == "::1"


def test_a_measured_force_is_shown_and_integrated_over_the_passage() -> None:
    site = parse_site(demo_text(1) + '[[pulses]]\nid = "hammer"\nx = 100.0\n', "<demo>")
    port = free_port()
    rate, dt = 1000.0, 1e-3
    rng = np.random.default_rng(5)
    blocks = [SampleBlock("F:hammer", i * 10**9, rate, 1e4 + 1e3 * rng.random(1000), i, "N")
              for i in range(4)]
    with LiveView.start(site, LiveViewRequest("127.0.0.1", port, 100.0, True)) as view:
        client = FoxgloveClient(f"ws://127.0.0.1:{port}")
        try:
            # the channels the site names are advertised at once and subscribed in one
            # request (the force's before the status): once a status message comes back, the
            # force's channels are subscribed too. Probe until one does.
            for _ in range(200):
                view.offer_status(0, {"state": "idle"})
                if client.wait_for(lambda: "/bridgeid/status" in client.messages, 0.1):
                    break
            assert "/bridgeid/status" in client.messages
            view.offer_passage_state(0, True)
            for b in blocks[:3]:
                view.offer_block(b)
            view.offer_passage_state(3 * 10**9, False)
            view.offer_block(blocks[3])  # after the passage: shown, not integrated
            shown = client.messages["/bridgeid/F/hammer"]
            integral = client.messages["/bridgeid/integral/F/hammer"]
            assert client.wait_for(lambda: len(shown) == 400 and len(integral) == 300, 20)
        finally:
            client.close()
    expected = decimate(np.concatenate([b.values for b in blocks]), 0, rate, 10)
    assert [m["value"] for _, m in shown] == expected.mean.tolist()
    assert integral[-1][1]["value"] == pytest.approx(
        sum(float(b.values.sum()) for b in blocks[:3]) * dt, rel=1e-12)
    assert [t for t, _ in integral] == expected.t_ns[:300].tolist()


def test_a_lagging_view_drops_and_counts_and_the_offers_never_wait() -> None:
    site = parse_site(demo_text(1), "<demo>")
    view = LiveView.start(site, LiveViewRequest("127.0.0.1", free_port(), 100.0, True),
                          queue_size=8, showing=False)  # its thread not started: it lags
    try:
        for i in range(20):  # returns at once each time, the queue full or not
            view.offer_block(SampleBlock("w:s4", i * 250_000_000, 200.0, np.zeros(50), i))
        assert (view.dropped, view.shown) == (12, 0)
        view.show()
    finally:
        view.close(drain=True)
    assert (view.shown, view.dropped) == (8, 12)


# -- the stages it plots ------------------------------------------------------------------------


@pytest.mark.parametrize("rate, factor", [(200.0, 2), (1000.0, 10), (1234.0, 13), (50.0, 1)])
def test_decimator_in_any_chunks_gives_the_batch_bins(rate, factor) -> None:
    rng = np.random.default_rng(11)
    values = rng.normal(size=5003)
    values[rng.integers(0, values.size, 40)] = np.nan
    values[100:100 + 3 * factor] = np.nan  # whole bins without a finite sample: dropped
    t0 = 1_760_000_000_123_456_789
    batch = decimate(values, t0, rate, factor)
    dec = Decimator(100.0)
    parts, i, seq = [], 0, 0
    while i < values.size:
        n = int(rng.integers(1, 300))
        block = SampleBlock("w:s1", t0 + round(i * 1e9 / rate), rate, values[i:i + n], seq)
        parts.append(dec.update(block))
        i, seq = i + n, seq + 1
    assert dec.factor == factor
    for field in ("t_ns", "mean", "min", "max"):
        got = np.concatenate([getattr(p, field) for p in parts])
        assert np.array_equal(got, getattr(batch, field)), field
    whole = values[: values.size // factor * factor].reshape(-1, factor)
    assert batch.n == int(np.isfinite(whole).any(axis=1).sum()) < whole.shape[0]


def test_decimator_restarts_after_a_gap() -> None:
    dec = Decimator(100.0)
    assert dec.update(SampleBlock("w:s1", 0, 200.0, np.arange(3.0), 0)).n == 1
    bins = dec.update(SampleBlock("w:s1", 1_000_000_000, 200.0, np.arange(4.0), 1))
    assert bins.t_ns.tolist() == [1_002_500_000, 1_012_500_000]  # from the new block's start
    assert bins.mean.tolist() == [0.5, 2.5]


def test_load_track_is_the_closed_form_of_the_declared_loads() -> None:
    site = parse_site(demo_text(1), "<demo>")
    track = LoadTrack(site)
    assert track.at(0) is None
    entry, v, L = 10_000_000_000, 5.0, site.structure.length
    assert track.add(Event("vehicle", entry - 10**9, "axles",
                           data={"vehicle": "V7", "speed": v, "entry_time_ns": entry}))
    assert not track.add(Event("axle", entry, "axles", data={"detector": "1"}))
    assert track.at(entry + 10**8).force == 152e3  # only the front axle is on
    mid = track.at(entry + int(20e9))
    assert mid.force == 409e3 and mid.integral == pytest.approx(152e3 * 20 + 257e3 * (20 - 0.9))
    after = track.at(entry + int((L + 4.5) / v * 1e9) + 10**9)
    assert after.force == 0 and after.integral == pytest.approx(409e3 * L / v)


def test_the_committed_layout_is_the_demo_sites_layout() -> None:
    site = parse_site(DEMO_TOML, "<embedded demo.toml>")
    committed = (ROOT / "docs" / "foxglove-layout.json").read_text(encoding="utf-8")
    assert committed == layout_json(site)
    doc = json.loads(committed)
    assert {"/bridgeid/w/s3", "/bridgeid/w/s4", "/bridgeid/integral/w/s4", "/bridgeid/load",
            "/bridgeid/event", "/bridgeid/result", "/bridgeid/ei"} <= plotted_topics(doc)
