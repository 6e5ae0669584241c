"""Acquisition throughput: ``python -m benchmarks.bench_acquire [--lines N] [--frames N]``.

Prints (figures, never asserted):
1. Keyence lines/s through the parser alone (64 kB chunks);
2. lines/s through a SimulatedSerialSensor -> pty -> SerialAdapter (unpaced);
3. binary frames/s the same way;
4. CAN frames/s decoded through the CanAdapter from a SimulatedCanNode on the virtual bus
   (the sender's pre-encoding is not timed).
"""

from __future__ import annotations

import argparse
import time
import uuid

import numpy as np

from acquire.can.adapter import CanAdapter
from acquire.can.simulated import SimulatedCanNode
from acquire.serial.adapter import SerialAdapter
from acquire.serial.protocols import Conversion, make_parser
from acquire.serial.simulated import SimulatedSerialSensor, encode_samples
from pipeline.core.site.devices import ChannelSpec, DeviceSpec
from tests.support.adapters import collect


def bench_parser(n: int) -> float:
    vals = np.random.default_rng(0).uniform(-0.01, 0.01, (n, 1))
    data, _ = encode_samples(vals, 1000.0, "keyence", [0], [1e-3], [0.0])
    p = make_parser("keyence", {0: Conversion(1e-3)})
    t = time.perf_counter()
    got = 0
    for i in range(0, len(data), 65536):
        got += p.feed(data[i:i + 65536]).values.size
    got += p.flush().values.size
    dt = time.perf_counter() - t
    assert got == n
    return n / dt


def bench_pty(n: int, protocol: str) -> float:
    vals = np.random.default_rng(1).uniform(-0.01, 0.01, n)
    sim = SimulatedSerialSensor(vals, 1000.0, protocol, scale=1e-3 if protocol != "binary"
                                else 1e-7)
    spec = DeviceSpec(id="bench", kind="serial", rate_hz=1000.0, protocol=protocol,
                      channels=(ChannelSpec("w:s1", scale=1e-3 if protocol != "binary"
                                            else 1e-7),), port=sim.port_path, block_size=1000)
    try:
        ad = SerialAdapter(spec)
        ad.open()
        t = time.perf_counter()
        sim.start()
        got = collect(ad, n, timeout=120.0)
        dt = time.perf_counter() - t
    finally:
        sim.close()
    assert got.values("w:s1").size == n, ad.stats
    return n / dt


def bench_can(n: int) -> float:
    chans = (ChannelSpec("w:s1", scale=1e-3, message="DISP_A", signal="Disp1"),
             ChannelSpec("w:s2", scale=1e-3, message="DISP_A", signal="Disp2"))
    rng = np.random.default_rng(2)
    sig = {"w:s1": rng.uniform(-0.01, 0.01, n), "w:s2": rng.uniform(-0.01, 0.01, n)}
    bus = f"bench-{uuid.uuid4().hex}"
    spec = DeviceSpec(id="bench", kind="can", rate_hz=1000.0, channels=chans,
                      interface="virtual", can_channel=bus, block_size=1000)
    ad = CanAdapter(spec)
    ad.open()
    node = SimulatedCanNode(sig, 1000.0, chans, bus_kwargs={"interface": "virtual",
                                                            "channel": bus})
    try:
        t = time.perf_counter()
        node.start()
        got = collect(ad, 2 * n, timeout=120.0)
        dt = time.perf_counter() - t
    finally:
        node.close()
    assert got.values("w:s1").size == n
    return n / dt


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_acquire")
    ap.add_argument("--lines", type=int, default=500_000)
    ap.add_argument("--frames", type=int, default=50_000)
    args = ap.parse_args(argv)
    print(f"keyence parser alone      : {bench_parser(args.lines):12,.0f} lines/s "
          f"({args.lines} lines)")
    print(f"keyence pty + adapter     : {bench_pty(args.lines // 2, 'keyence'):12,.0f} lines/s "
          f"({args.lines // 2} lines)")
    print(f"binary  pty + adapter     : {bench_pty(args.lines // 2, 'binary'):12,.0f} frames/s "
          f"({args.lines // 2} frames)")
    print(f"CAN virtual bus + adapter : {bench_can(args.frames):12,.0f} frames/s "
          f"({args.frames} frames, 2 signals each)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
