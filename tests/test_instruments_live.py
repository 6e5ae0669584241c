"""A Modbus RTU slave on a pty and a CANopen node on python-can's virtual bus, named by the site
file alone (kind "modbus" with its port, kind "canopen" with an EDS beside the file), through
the path of ``bridgeid live`` (:func:`~pipeline.app.supervise.run_with_child_pipeline`: the
acquisition here, the pipeline in its own process over Zenoh on loopback): a passage
identified and logged to MCAP.

The simulated devices are the product's own: pymodbus's server serving the site's simulated
passage in real time (``advance="time"``), the canopen package's LocalNode sending its TPDOs.
The node's DCF sets its TPDO event timer to 40 ms, so both devices run at 25 Hz: a Modbus RTU
poll over the simulated link takes 4 ms typically but up to 20 ms on a loaded two-core host,
and a poll that starts a period late leaves its slot empty (a gap, which aborts a passage)."""

from __future__ import annotations

import uuid
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
from reliability_harness import SHORT_SPAN, logged_blocks, read_messages

from acquire.canopen.simulated import NODE_EDS, SimulatedCanopenNode
from acquire.modbus.simulated import SimulatedModbusSlave
from pipeline.app.supervise import run_with_child_pipeline
from pipeline.core.site.config import load_site
from pipeline.core.transport import free_port
from pipeline.sim.streams import passage_series

DEVICES = """
[[sensors]]
id = "s2"
x = 4.0
quantity = "displacement"

[[devices]]
id = "logger"
kind = "modbus"
port = "{port}"                 # Modbus RTU
baudrate = 115200
unit = 7
poll_hz = 25.0
block_size = 10
[[devices.channels]]
name = "w:s1"
address = 100
data_type = "float32"
unit = "mm"

[[devices]]
id = "node5"
kind = "canopen"
interface = "virtual"
channel = "{bus}"
eds = "nodes/node5.dcf"          # beside the site file
node_id = 5
rate_hz = 25.0
block_size = 10
[[devices.channels]]
name = "w:s2"
object = "Displacement 1"
unit = "mm"
"""
TAIL = """
[identify]
pre_window = 1.0

[simulation]
rate_hz = 25.0
pre = 2.0
noise_std = 2.0e-6
passages = 1
interval = 5.0
seed = 3

[logging]
flush_interval_s = 0.2
fsync = false
"""


def _site_text(port: str, bus: str) -> str:
    head = SHORT_SPAN[:SHORT_SPAN.index("[[devices]]")]
    return head + DEVICES.format(port=port, bus=bus) + TAIL


def _dcf(path: Path) -> None:
    """The shipped EDS as a DCF whose TPDO1 event timer is configured to 40 ms."""
    text = Path(NODE_EDS).read_text()
    section = text.index("[1800sub5]")
    end = text.index("\n\n", section)
    text = (text[:section] + text[section:end] + "\nParameterValue=40" + text[end:])
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_modbus_on_a_pty_and_canopen_identify_a_passage_into_mcap(tmp_path: Path) -> None:
    bus = f"bridgeid-live-{uuid.uuid4().hex}"
    _dcf(tmp_path / "nodes" / "node5.dcf")
    cfg = tmp_path / "site.toml"
    cfg.write_text(_site_text("/dev/null", bus))  # the slave needs the spec, the site its port
    site = load_site(cfg)
    specs = {s.id: s for s in site.devices}
    series = passage_series(site, site.simulation)
    slave = SimulatedModbusSlave(specs["logger"], {"w:s1": series.signals["w:s1"]},
                                 advance="time")
    node = SimulatedCanopenNode(specs["node5"], {"w:s2": series.signals["w:s2"]}, pace=1.0)
    try:
        cfg.write_text(_site_text(slave.port_path, bus))
        site = load_site(cfg)  # from here on, the site file alone
        log_dir = tmp_path / "logs"
        child, counters = run_with_child_pipeline(
            site, site.text, log_dir=str(log_dir), passages=1, timeout=90.0,
            port=free_port(), diagnose=False, on_acquiring=node.start)
        child.proc.stdout.close()
    finally:
        node.close()
        slave.close()
    results = [r for r in child.results if r.get("stage") != "diagnosis"]
    assert [r["status"] for r in results] == ["ok"], results
    assert abs(results[0]["EI"] / series.recording.EI - 1) < 2e-2, results[0]
    assert counters is not None
    health = {dev: h.snapshot() for dev, h in counters.devices.items()}
    assert all(h["samples"] > 50 and h["faults"] == 0 for h in health.values()), health
    assert slave.polls > 50
    # the pipeline's MCAP log holds both devices' blocks, numbered without a hole, in SI
    logs = sorted(log_dir.glob("*.mcap"))
    blocks = logged_blocks(logs)
    per_channel = Counter(b.channel for b in blocks)
    assert set(per_channel) == {"w:s1", "w:s2"}
    for ch in per_channel:
        mine = sorted(b.seq for b in blocks if b.channel == ch)
        assert mine == list(range(len(mine)))
        assert {b.units for b in blocks if b.channel == ch} == {"m"}
        assert {b.rate_hz for b in blocks if b.channel == ch} == {25.0}
    w1 = np.concatenate([b.values for b in sorted((b for b in blocks if b.channel == "w:s1"),
                                                  key=lambda b: b.seq)])
    assert np.max(np.abs(w1)) > 0.5 * np.max(np.abs(series.signals["w:s1"]))  # the passage
    topics = {t for p in logs for t, _, _ in read_messages(p)}
    assert any("result" in t for t in topics), topics
    print(f"\nINSTRUMENTS LIVE: EI {results[0]['EI']:.4e} vs {series.recording.EI:.4e} N m²; "
          f"blocks {dict(per_channel)}; modbus polls {slave.polls}; "
          f"devices {[(d, h['samples'], h['rejected']) for d, h in health.items()]}")


def test_the_dcf_parameter_value_sets_the_tpdo_period(tmp_path: Path) -> None:
    from pipeline.core.eds import tpdo_database

    _dcf(tmp_path / "node5.dcf")
    periods = {m.name: m.cycle_time for m in tpdo_database(tmp_path / "node5.dcf", 5).messages}
    assert periods == {"TxPDO1_node5": 40, "TxPDO2_node5": 10}


def test_simulate_serves_modbus_and_canopen_devices_for_a_rehearsal(tmp_path: Path, capsys):
    """`bridgeid simulate` starts a Modbus RTU slave on a pty and the CANopen node as an slcan
    adapter on a pty, and prints where; the real adapters read the simulated passage there."""
    import re
    import threading

    from acquire.canopen.adapter import CanopenAdapter
    from acquire.modbus.adapter import ModbusAdapter
    from pipeline.app.simulate import rehearse
    from tests.support.adapters import collect

    _dcf(tmp_path / "nodes" / "node5.dcf")
    cfg = tmp_path / "site.toml"
    cfg.write_text(_site_text("/dev/null", "unused"))
    site = load_site(cfg)
    stop = threading.Event()
    done: list[int] = []
    runner = threading.Thread(target=lambda: done.append(
        rehearse(site, site.simulation, pace=1.0, stop=stop)))
    runner.start()
    try:
        printed = ""
        while "passage(s)" not in printed and runner.is_alive():
            stop.wait(0.05)  # polling the printed lines of the other thread
            printed += capsys.readouterr().out
        modbus = re.search(r'logger: Modbus RTU slave 7 at 25 Hz on (\S+)  \(set port = "\1"\)',
                           printed)
        slcan = re.search(r'node5: CANopen node 5 \(slcan\) at 25 Hz on (\S+)', printed)
        assert modbus and slcan, printed
        specs = {s.id: s for s in site.devices}
        logger = ModbusAdapter(replace(specs["logger"], port=modbus.group(1)))
        logger.open()
        got = collect(logger, 20, timeout=10.0)
        assert got.values("w:s1").size >= 19 and logger.stats.rejected_total == 0
        node = CanopenAdapter(replace(specs["node5"], interface="slcan",
                                      can_channel=slcan.group(1),
                                      bus_options={"sleep_after_open": 0.0}))
        node.open()
        got = collect(node, 20, timeout=10.0)
        assert got.values("w:s2").size >= 20 and node.stats.rejected_total == 0
    finally:
        stop.set()
        runner.join(30.0)
    assert done == [0]


def test_bridgeid_live_process_reads_a_modbus_pty_and_a_canopen_slcan_pty(tmp_path: Path):
    """`bridgeid live` in its own process, the site file naming a Modbus RTU pty and a CANopen
    node behind an slcan adapter on a pty (a host-stamped transport): the passage's result
    line comes on stdout and both channels are in the MCAP log after a clean stop."""
    import json
    import os
    import signal
    import subprocess
    import sys

    from acquire.can.simulated import SlcanPtyNode
    from acquire.canopen.simulated import tpdo_frames

    _dcf(tmp_path / "nodes" / "node5.dcf")
    cfg = tmp_path / "site.toml"
    cfg.write_text(_site_text("/dev/null", "unused"))
    site = load_site(cfg)
    specs = {s.id: s for s in site.devices}
    series = passage_series(site, site.simulation)
    slave = SimulatedModbusSlave(specs["logger"], {"w:s1": series.signals["w:s1"]},
                                 advance="time")
    node = SlcanPtyNode(tpdo_frames(specs["node5"], {"w:s2": series.signals["w:s2"]}),
                        25.0, pace=1.0)
    text = _site_text(slave.port_path, node.port_path).replace(
        'interface = "virtual"', 'interface = "slcan"\nbus_options = { sleep_after_open = 0.0 }')
    cfg.write_text(text)
    log_dir = tmp_path / "logs"
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline.app.cli", "live", "--config", str(cfg), "--log-dir",
         str(log_dir), "--timeout", "120", "--foxglove-port", "0"],
        cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(root)}, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    try:
        result = None
        for line in proc.stdout:  # one JSON line per result; the first passage's comes first
            r = json.loads(line)
            if r.get("stage") != "diagnosis":
                result = r
                break
        proc.send_signal(signal.SIGTERM)  # a clean stop: the logs are closed
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        node.close()
        slave.close()
    assert result is not None and result["status"] == "ok", (result, err[-2000:])
    assert abs(result["EI"] / series.recording.EI - 1) < 2e-2, result
    assert proc.returncode == 128 + signal.SIGTERM, err[-2000:]
    assert "acquiring from logger (modbus), node5 (canopen)" in err
    blocks = logged_blocks(sorted(log_dir.glob("*.mcap")))
    assert {b.channel for b in blocks} == {"w:s1", "w:s2"}
    print(f"\nBRIDGEID LIVE (process): EI {result['EI']:.4e} vs {series.recording.EI:.4e} N m²; "
          f"blocks {dict(Counter(b.channel for b in blocks))}")
