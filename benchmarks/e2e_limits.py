"""The limits each end-to-end step of ``benchmarks.bench_e2e`` is printed beside, measured in the
same run on the same messages: what ``numpy.cumsum`` does over the samples, what two processes
move over Zenoh on loopback (BLOCK, the messages taken as bytes, nothing decoded), and what the
MCAP recorder writes (zstd, the pipeline's flush settings). Figures in M samples/s; nothing is
asserted. The Zenoh child runs as ``python -m benchmarks.e2e_limits --zenoh-child PORT ...``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from pipeline.core import transport as tr
from pipeline.core import wire_frame
from pipeline.core.block import FrameBlock
from pipeline.core.transport.session import _wait_matching
from pipeline.service.recorder import LoggingSettings, McapRecorder

NOISE_STD = 2.0e-5
KEY = "bridgeid/limits/frame/bench"


@dataclass(frozen=True)
class Limits:
    """M samples/s: numpy.cumsum over a frame's array, Zenoh loopback of the frame's bytes
    between two processes, McapRecorder writing them."""

    cumsum: float
    zenoh: float
    mcap: float


def bench_frames(channels: int, n: int, count: int = 8) -> list[FrameBlock]:
    """``count`` distinct frames of ``channels`` × ``n`` noise samples (as the bench sends)."""
    rng = np.random.default_rng(2)
    names = tuple(f"w:s{i}" for i in range(channels))
    return [FrameBlock("bench", 10**18 + j * round(n * 1e6), 1000.0, names, ("m",) * channels,
                       rng.standard_normal((channels, n)) * NOISE_STD, j) for j in range(count)]


def cumsum_msps(frames: list[FrameBlock], seconds: float = 1.0) -> float:
    """numpy.cumsum along each channel of each frame, as long as ``seconds``."""
    done, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for f in frames:
            np.cumsum(f.values, axis=1)
            done += f.values.size
    return done / (time.perf_counter() - t0) / 1e6


def mcap_msps(frames: list[FrameBlock], compression: str = "zstd", seconds: float = 2.0) -> float:
    """McapRecorder.write_bytes of the encoded frames (``compression``, a flush and fsync every
    1 s, as the pipeline's default [logging]), then its close, over the samples written."""
    data = [wire_frame.encode_frame(f) for f in frames]
    with tempfile.TemporaryDirectory(prefix="bench-limits-") as tmp:
        done, t0 = 0, time.perf_counter()
        with McapRecorder(tmp, "limits", "", "bench",
                          LoggingSettings(compression=compression)) as rec:
            i = 0
            while time.perf_counter() - t0 < seconds:
                f = frames[i % len(frames)]
                rec.write_bytes("frame", data[i % len(frames)], channel=f.source,
                                publish_time_ns=f.start_ns + i, sequence=i)
                done += f.values.size
                i += 1
        return done / (time.perf_counter() - t0) / 1e6


def _zenoh_child(port: int, channels: int, n: int, seconds: float) -> int:
    """Publisher process: the frames' bytes, back to back, with BLOCK, for ``seconds``; then
    an empty message to say it is done."""
    data = [wire_frame.encode_frame(f) for f in bench_frames(channels, n)]
    with zenoh.open(tr.make_config(tr.loopback_settings(port, listen=False))) as session:
        pub = session.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK)
        if not _wait_matching(pub, 30.0):
            return 3
        t_end = time.monotonic() + seconds
        i = 0
        while time.monotonic() < t_end:
            pub.put(data[i % len(data)])
            i += 1
        pub.put(b"")
        pub.undeclare()
    return 0


def zenoh_msps(channels: int, n: int, seconds: float = 3.0) -> float:
    """Samples/s a subscriber in this process takes (``payload.to_bytes()``) from a publisher
    process sending the step's frames as fast as BLOCK lets it."""
    settings = tr.loopback_settings()
    port = int(settings.listen[0].rsplit(":", 1)[1])
    got = {"n": 0, "first": 0.0, "last": 0.0}
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if not payload:
            done.set()
            return
        got["last"] = time.perf_counter()
        if not got["n"]:
            got["first"] = got["last"]
        got["n"] += 1

    with zenoh.open(tr.make_config(settings)) as session:
        sub = session.declare_subscriber(KEY, on_sample)
        child = subprocess.Popen([sys.executable, "-m", "benchmarks.e2e_limits", "--zenoh-child",
                                  str(port), str(channels), str(n), str(seconds)])
        try:
            done.wait(seconds + 60)
            child.wait(30)
        finally:
            if child.poll() is None:
                child.kill()
                child.wait(10)
        sub.undeclare()
    dt = got["last"] - got["first"]
    # the first message starts the clock: n - 1 messages in dt
    return (got["n"] - 1) * channels * n / dt / 1e6 if dt > 0 else float("nan")


def measure(channels: int, n: int, compression: str = "zstd") -> Limits:
    """The three limits for frames of ``channels`` × ``n`` samples."""
    frames = bench_frames(channels, n)
    return Limits(cumsum_msps(frames), zenoh_msps(channels, n), mcap_msps(frames, compression))


def where_time_goes(channels: int, n: int, rate_hz: float, frames: int = 40) -> dict[str, float]:
    """ns per sample of each step of the pipeline's path, in this process, one thread: the
    publisher's encode, the subscriber's decode, PassagePipeline.feed_frame (aligner, detector,
    buffers) on the bench site once the aligner is in lockstep (the first frame, row by row, in
    ms), the MCAP write (zstd)."""
    from benchmarks.bench_e2e import bench_site_text
    from pipeline.core.site.config import parse_site
    from pipeline.stream.identifier import PassagePipeline

    site = parse_site(bench_site_text("limits", channels, rate_hz), "<bench>")
    pipe = PassagePipeline(site, diagnose=False)
    pool = bench_frames(channels, n, count=4)
    step = round(n * 1e9 / rate_hz)
    seq = [FrameBlock("bench", 10**18 + j * step, rate_hz, pool[0].channels, pool[0].units,
                      pool[j % 4].values, j) for j in range(frames)]
    out: dict[str, float] = {}
    t = time.perf_counter()
    data = [wire_frame.encode_frame(f) for f in seq]
    out["encode"] = time.perf_counter() - t
    t = time.perf_counter()
    decoded = [wire_frame.decode_frame(d) for d in data]
    out["decode"] = time.perf_counter() - t
    t = time.perf_counter()
    pipe.feed_frame(decoded[0])  # the first goes row by row (aligner lockstep not yet held)
    out["first frame, ms"] = (time.perf_counter() - t) * 1e3
    t = time.perf_counter()
    for f in decoded[1:]:
        pipe.feed_frame(f)
    out["feed_frame"] = (time.perf_counter() - t) * frames / (frames - 1)
    with tempfile.TemporaryDirectory(prefix="bench-limits-") as tmp:
        t = time.perf_counter()
        with McapRecorder(tmp, "limits", "", "bench", LoggingSettings()) as rec:
            for f, d in zip(seq, data):
                rec.write_bytes("frame", d, channel="bench", publish_time_ns=f.start_ns,
                                sequence=f.seq)
        out["mcap write"] = time.perf_counter() - t
    samples = frames * channels * n
    return {k: v if k.endswith("ms") else v / samples * 1e9 for k, v in out.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.e2e_limits")
    ap.add_argument("--zenoh-child", nargs=4, metavar=("PORT", "CHANNELS", "N", "SECONDS"))
    ap.add_argument("--frame", default="4096x100", help="channels x samples per frame")
    ap.add_argument("--rate", type=float, default=1000.0, help="Hz, for the pipeline's site")
    args = ap.parse_args(argv)
    if args.zenoh_child:
        port, ch, n, s = args.zenoh_child
        return _zenoh_child(int(port), int(ch), int(n), float(s))
    ch, n = (int(x) for x in args.frame.lower().split("x"))
    costs = where_time_goes(ch, n, args.rate)
    print(f"{ch} channels x {n} samples per frame at {args.rate:g} Hz, ns per sample: "
          + ", ".join(f"{k} {v:.2f}" for k, v in costs.items()))
    lim = measure(ch, n)
    print(f"{ch} channels x {n} samples per frame: cumsum {lim.cumsum:.1f}, Zenoh loopback "
          f"{lim.zenoh:.1f}, MCAP write {lim.mcap:.1f} M samples/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

