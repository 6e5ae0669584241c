"""Described serial instruments through the product: three simulated devices on real ptys -- an
``ascii`` laser printing ``  12.3456 mm``, an ``ascii`` one printing ``12,3456;`` and an
``optoncdt`` laser (3-byte flagged frames) -- read by the serial adapter, published over Zenoh on
loopback to the pipeline in its own process (the path of ``bridgeid live``), logged to MCAP.
With injected faults (garbled lines, a lost byte, junk, an error code, out of range), every
sample sent is in the log or counted as rejected, exactly, each reject with its raw bytes."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
from reliability_harness import SHORT_SPAN, Run, logged_blocks, logged_events

from acquire.serial.simulated import SimSerialAdapter, SimulatedSerialSensor
from pipeline.core.site.config import parse_site

N = 1500
DEVICES = r"""
[[devices]]
id = "laser-mm"
kind = "sim_serial"
protocol = "ascii"
pattern = '([-+]?\d+(?:[.,]\d+)?)\s*mm'
sim_format = "  {0} mm\r\n"
rate_hz = 500.0
block_size = 25
[[devices.channels]]
name = "w:s1"
unit = "mm"
range = [-0.5, 0.5]

[[devices]]
id = "laser-comma"
kind = "sim_serial"
protocol = "ascii"
pattern = '([-+]?\d+(?:,\d+)?)'
decimal = ","
terminator = ";"
sim_format = "{0};"
rate_hz = 500.0
block_size = 25
[[devices.channels]]
name = "w:aux2"
units = "mm"
range = [-0.5, 0.5]

[[devices]]
id = "ild"
kind = "sim_serial"
protocol = "optoncdt"
measuring_range_mm = 50.0
rate_hz = 500.0
block_size = 25
[[devices.channels]]
name = "w:aux3"
offset = -0.025
"""
#: device -> (faults, values replaced, expected reject counts)
FAULTS = {
    "laser-mm": ({200: "malformed", 700: "malformed"}, {400: np.nan}, {"malformed": 3}),
    "laser-comma": ({300: "malformed"}, {900: 0.9}, {"malformed": 1, "saturated": 1}),
    "ild": ({250: "drop_byte", 600: "malformed"}, {800: np.nan}, {"sync": 2, "alarm": 1}),
}
RESOLUTION = {"laser-mm": 1e-12, "laser-comma": 1e-12, "ild": 50e-3 * 102 / 65520 / 100}


def _site() -> tuple[str, object]:
    head = SHORT_SPAN[:SHORT_SPAN.index("[[devices]]")]
    tail = SHORT_SPAN[SHORT_SPAN.index("[identify]"):]
    text = head + DEVICES + "\n" + tail
    return text, parse_site(text, "<serial-live>")


def test_described_instruments_stream_into_mcap_every_sample_accounted(tmp_path: Path) -> None:
    text, site = _site()
    specs = {s.id: s for s in site.devices}
    t = np.arange(N) / 500.0
    base = 2e-3 * np.sin(2 * np.pi * 0.7 * t)  # m, well inside every device's range
    values, adapters = {}, []
    for dev, (faults, changes, _) in FAULTS.items():
        v = base.copy()
        for i, x in changes.items():
            v[i] = x
        values[dev] = v
        ch = specs[dev].channels[0].name
        adapters.append(SimSerialAdapter(specs[dev], {ch: v}, faults=faults))
    with Run(site, text, adapters, tmp_path, timeout=90.0, local_log=False) as run:
        run.start_child()
        acq = run.start_acquisition()
        assert run.wait_until(lambda: all(ad.sensor is not None for ad in adapters), 30.0)
        for ad in adapters:
            assert ad.sensor is not None and ad.sensor.wait_done(30.0)
        # everything sent has been read and counted by the adapters
        assert run.wait_until(lambda: all(ad.stats.samples_ok + ad.stats.rejected_total >= N
                                          for ad in adapters), 30.0)
        acq.stop()
        sent = dict(acq.counters.blocks)
        run.acq = None
        assert run.wait_until(lambda: len(logged_blocks(sorted(run.pipe_log.glob("*.mcap"))))
                              >= sum(sent.values()), 30.0)
        run.child.stop()
    logs = sorted(run.pipe_log.glob("*.mcap"))
    blocks = logged_blocks(logs)
    events = [e for e in logged_events(logs) if e.kind == "rejected" and e.source in FAULTS]
    report = {}
    for ad in adapters:
        dev = ad.id
        faults, changes, expect = FAULTS[dev]
        ch = specs[dev].channels[0].name
        mine = sorted((b for b in blocks if b.channel == ch), key=lambda b: b.seq)
        assert [b.seq for b in mine] == list(range(sent[ch]))  # every published block logged
        assert {b.units for b in mine} == {"m"}
        logged = np.concatenate([b.values for b in mine])
        rejected = Counter(e.data["reason"] for e in events if e.source == dev)
        # counted by the adapter, logged as events with their raw bytes, adding up exactly
        assert dict(rejected) == expect == ad.stats.lines_or_frames_rejected
        assert logged.size + sum(rejected.values()) == N
        assert all(e.raw for e in events if e.source == dev)
        bad = sorted(set(faults) | set(changes))
        np.testing.assert_allclose(logged, np.delete(values[dev], bad), rtol=0,
                                   atol=RESOLUTION[dev])
        report[dev] = (logged.size, dict(rejected))
    raws = {(e.source, e.data["reason"]): e.raw for e in events}
    assert raws[("ild", "alarm")] == bytes([65521 & 63, 0x40 | 65521 >> 6 & 63, 0x80 | 65521 >> 12])
    assert raws[("laser-mm", "malformed")].startswith(b"  ")
    print(f"\nSERIAL LIVE: {N} samples per device; logged, rejected: {report}")


def _logged(log_dir: Path) -> tuple[list, list]:
    logs = sorted(log_dir.glob("*.mcap"))
    events = [e for e in logged_events(logs) if e.kind == "rejected" and e.source in FAULTS]
    return logged_blocks(logs), events


def test_bridgeid_live_reads_real_serial_ports_of_described_instruments(tmp_path: Path) -> None:
    """`bridgeid live` (its own process, with its pipeline child) opens the ptys by path as
    kind "serial" devices; the simulated sensors start sending once it has opened them."""
    text = _site()[0].replace('kind = "sim_serial"', 'kind = "serial"\nport = "@PORT@"')
    text += "\n[logging]\nflush_interval_s = 0.2\nfsync = false\n"
    parts = text.split("@PORT@")
    site = parse_site("/dev/null".join(parts), "<serial-live>")
    t = np.arange(N) / 500.0
    values = {dev: 2e-3 * np.sin(2 * np.pi * 0.7 * t) for dev in FAULTS}
    for dev, (_, changes, _) in FAULTS.items():
        for i, x in changes.items():
            values[dev][i] = x
    sensors = []
    proc = None
    try:
        for spec in site.devices:
            ch = spec.channels[0]
            sensors.append(SimulatedSerialSensor(
                values[spec.id], spec.rate_hz, spec.protocol, heads=[0], scale=ch.scale,
                offset=ch.offset, decimals=9, faults=FAULTS[spec.id][0],
                fmt=spec.serial_format, wait_for_open=True).start())
        cfg = tmp_path / "site.toml"
        cfg.write_text(parts[0] + "".join(s.port_path + p for s, p in zip(sensors, parts[1:],
                                                                            strict=True)))
        log_dir = tmp_path / "log"
        proc = subprocess.Popen([sys.executable, "-m", "pipeline.app.cli", "live", "--config",
                                 str(cfg), "--log-dir", str(log_dir), "--timeout", "120",
                                 "--foxglove-port", "0"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        for s in sensors:
            assert s.wait_done(60.0) and s.error is None
        accounted = {}

        def all_in() -> bool:  # every sample logged or rejected, but a last block in the making
            blocks, events = _logged(log_dir)
            for spec in site.devices:
                dev, ch = spec.id, spec.channels[0].name
                accounted[dev] = (sum(b.n for b in blocks if b.channel == ch)
                                  + sum(1 for e in events if e.source == dev))
            return all(n > N - 25 for n in accounted.values())

        deadline = time.monotonic() + 60.0
        while not all_in() and time.monotonic() < deadline and proc.poll() is None:
            threading.Event().wait(0.2)  # polling the log files another process writes
        assert all_in(), accounted
        proc.send_signal(signal.SIGTERM)  # a clean stop: the last block is logged too
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 128 + signal.SIGTERM, err
        assert "stopped by SIGTERM" in err
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.communicate()
        for s in sensors:
            s.close()
    blocks, events = _logged(log_dir)
    for spec in site.devices:
        ch = spec.channels[0].name
        faults, changes, expect = FAULTS[spec.id]
        mine = sorted((b for b in blocks if b.channel == ch), key=lambda b: b.seq)
        assert [b.seq for b in mine] == list(range(len(mine)))
        logged = np.concatenate([b.values for b in mine])
        rejected = Counter(e.data["reason"] for e in events if e.source == spec.id)
        assert dict(rejected) == expect
        assert logged.size + sum(rejected.values()) == N
        np.testing.assert_allclose(logged, np.delete(values[spec.id],
                                                     sorted(set(faults) | set(changes))),
                                   rtol=0, atol=RESOLUTION[spec.id])
