"""More than one machine: acquisition → Zenoh router → pipeline, each in its own network namespace.

The test builds three namespaces joined by two veth links with addresses in 10.77.0.0/24 that
exist only inside them::

    [acq] 10.77.0.1 ──veth── 10.77.0.2 [router] 10.77.0.5 ──veth── 10.77.0.6 [pipe]

IP forwarding is off in a new namespace, so the acquisition and pipeline namespaces cannot reach
each other at the IP level: every message goes through the Zenoh router process. The router
listens on its two veth addresses only; the acquisition (``bridgeid acquire``, client
mode) and the pipeline (``bridgeid pipeline``, peer mode) connect to it. One simulated passage of
the demo site is acquired, identified on the pipeline "host", and the result comes back to the
acquisition "host"; the pipeline's MCAP log must hold every block the acquisition published.

Needs root (``ip netns``); skipped only when namespaces cannot be created.
"""

from __future__ import annotations

import json
import queue
import shutil
import subprocess
import sys
import threading
import uuid
from pathlib import Path

import pytest

import pipeline.sites
from pipeline.core.site.config import load_site
from replay.reader import open_log

DEMO = Path(pipeline.sites.__file__).parent / "demo.toml"
ACQ_IP, RTR_A_IP, RTR_P_IP, PIPE_IP = "10.77.0.1", "10.77.0.2", "10.77.0.5", "10.77.0.6"
PORT = 7447

pytestmark = pytest.mark.timeout(120)


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=10)


class Proc:
    """A child process whose stdout lines are collected on a thread; wait for a tagged line."""

    def __init__(self, name: str, cmd: list[str]) -> None:
        self.name = name
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, bufsize=1)
        self.lines: list[str] = []
        self.stderr = ""
        self._q: queue.Queue[str | None] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self._err = threading.Thread(target=self._read_err, daemon=True)
        self._err.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            self.lines.append(line)
            self._q.put(line)
        self._q.put(None)

    def _read_err(self) -> None:
        assert self.proc.stderr is not None
        self.stderr = self.proc.stderr.read()

    def wait_line(self, prefix: str, timeout: float) -> str:
        """The first (further) line starting with ``prefix``; fails on timeout or exit."""
        try:
            while True:
                line = self._q.get(timeout=timeout)
                if line is None:
                    self._err.join(5)
                    pytest.fail(f"{self.name} exited (rc {self.proc.wait(5)}) before "
                                f"{prefix!r}: {self.lines[-5:]} {self.stderr[-2000:]}")
                if line.startswith(prefix):
                    return line
        except queue.Empty:
            pytest.fail(f"{self.name}: no {prefix!r} line within {timeout} s: {self.lines[-5:]}")

    def tagged(self, tag: str) -> list[dict]:
        return [json.loads(x[len(tag) + 1:]) for x in self.lines if x.startswith(tag + " ")]

    def wait(self, timeout: float) -> int:
        rc = self.proc.wait(timeout)
        self._reader.join(5)
        self._err.join(5)
        return rc

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        for f in (self.proc.stdout, self.proc.stderr):
            if f is not None:
                f.close()


class Topology:
    """The three namespaces and the processes started in them (all removed by the fixture)."""

    def __init__(self) -> None:
        tag = uuid.uuid4().hex[:6]
        self.ns = {k: f"bid-{k}-{tag}" for k in ("acq", "rtr", "pipe")}
        self.procs: list[Proc] = []
        self._tag = tag

    def build(self) -> None:
        ns, t = self.ns, self._tag
        for name in ns.values():
            _ip("netns", "add", name)
        # veth pairs created directly inside the namespaces: no interface in the host namespace
        links = [(ns["acq"], f"va{t}", ACQ_IP, ns["rtr"], f"vra{t}", RTR_A_IP),
                 (ns["pipe"], f"vp{t}", PIPE_IP, ns["rtr"], f"vrp{t}", RTR_P_IP)]
        for ns1, if1, ip1, ns2, if2, ip2 in links:
            _ip("link", "add", if1, "netns", ns1, "type", "veth", "peer", "name", if2,
                "netns", ns2)
            for n, ifname, addr in ((ns1, if1, ip1), (ns2, if2, ip2)):
                _ip("-n", n, "addr", "add", f"{addr}/30", "dev", ifname)
                _ip("-n", n, "link", "set", ifname, "up")
        for name in ns.values():
            _ip("-n", name, "link", "set", "lo", "up")

    def run(self, where: str, name: str, args: list[str]) -> Proc:
        p = Proc(name, ["ip", "netns", "exec", self.ns[where], sys.executable, *args])
        self.procs.append(p)
        return p

    def teardown(self) -> None:
        for p in reversed(self.procs):
            p.kill()
        for name in self.ns.values():
            _ip("netns", "del", name, check=False)


@pytest.fixture
def topology():
    if shutil.which("ip") is None:
        pytest.skip("iproute2 (ip) is not installed")
    probe = f"bid-probe-{uuid.uuid4().hex[:6]}"
    r = _ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        pytest.skip(f"ip netns not permitted here (needs root): {r.stderr.strip()}")
    _ip("netns", "del", probe, check=False)
    topo = Topology()
    try:
        topo.build()
        yield topo
    finally:
        topo.teardown()
        left = _ip("netns", "list").stdout
        assert not any(n in left for n in topo.ns.values()), left


def identifications(results: list[dict]) -> list[dict]:
    return [r for r in results if r.get("stage", "identify") == "identify"]


def test_passage_through_router_across_namespaces(topology, tmp_path):
    ns = topology.ns
    # The private addresses exist only inside the namespaces, and acquisition and pipeline have
    # no IP path to each other: only the router joins them.
    assert "10.77.0." not in _ip("-o", "addr").stdout
    assert _ip("-n", ns["acq"], "route", "get", PIPE_IP, check=False).returncode != 0
    assert _ip("-n", ns["pipe"], "route", "get", ACQ_IP, check=False).returncode != 0

    log_dir = tmp_path / "log"
    router = topology.run("rtr", "router", [
        "-m", "pipeline.app.cli", "router", "--listen", f"tcp/{RTR_A_IP}:{PORT}",
        "--listen", f"tcp/{RTR_P_IP}:{PORT}"])
    router.wait_line("READY", 30)
    pipe = topology.run("pipe", "pipeline", [
        "-m", "pipeline.app.cli", "pipeline", "--config", str(DEMO),
        "--connect", f"tcp/{RTR_P_IP}:{PORT}", "--log-dir", str(log_dir), "--passages", "1",
        "--timeout", "60", "--json-lines",
        # no closed loop: its seconds of CPU after the passage held the exit past the wait below
        # on a loaded machine (one fresh-clone run of two side by side); it is not checked here
        "--no-diagnose"])
    pipe.wait_line("READY", 30)
    acq = topology.run("acq", "acquisition", [
        "-m", "pipeline.app.cli", "acquire", "--config", str(DEMO), "--connect", f"tcp/{RTR_A_IP}:{PORT}",
        "--mode", "client", "--passages", "1", "--pace", "50", "--timeout", "60"])
    assert acq.wait(75) == 0, (acq.lines[-5:], acq.stderr[-2000:])
    assert pipe.wait(30) == 0, (pipe.lines[-5:], pipe.stderr[-2000:])

    # The passage was identified on the pipeline host and its result reached the acquisition host.
    truth = load_site(DEMO).structure.EI_design
    [res_pipe] = identifications(pipe.tagged("RESULT"))
    [res_acq] = identifications(acq.tagged("RESULT"))
    assert res_pipe["status"] == "ok", res_pipe
    assert res_acq["EI"] == res_pipe["EI"] and res_acq["window_ns"] == res_pipe["window_ns"]
    assert abs(res_acq["EI"] / truth - 1) < 0.01, (res_acq["EI"], truth)

    # Every published block is in the pipeline's MCAP log: same count, seq 0..last complete.
    [published] = acq.tagged("PUBLISHED")
    assert set(published["blocks"]) == {"w:s3", "w:s4"} and published["events"].get("axle")
    seqs: dict[str, list[int]] = {}
    results = []
    events = 0
    files = sorted(log_dir.glob("*.mcap"))
    assert files
    for f in files:
        with open_log(f) as log:
            for m in log.messages(kinds={"raw", "event", "result"}):
                if m.kind == "raw":
                    seqs.setdefault(m.channel, []).append(m.decoded.seq)
                elif m.kind == "event":
                    events += 1
                else:
                    results.append(m.decoded)
    for ch, n in published["blocks"].items():
        assert len(seqs[ch]) == n, (ch, len(seqs[ch]), n)
        assert sorted(seqs[ch]) == list(range(published["last_seq"][ch] + 1)), ch
    assert events == sum(published["events"].values())
    assert [r["EI"] for r in identifications(results)] == [res_pipe["EI"]]
    [summary] = pipe.tagged("SUMMARY")
    assert summary["received"]["raw"] == sum(published["blocks"].values())
    assert topology.procs[0].proc.poll() is None  # the router ran throughout
