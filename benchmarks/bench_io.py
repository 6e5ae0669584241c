"""I/O benchmark: wire encode/decode, MCAP write/read, two-process Zenoh throughput.

``python -m benchmarks.bench_io [--seconds 10] [--skip-zenoh]`` prints figures; nothing is asserted.
The Zenoh part runs a publisher child process (``--child PORT SECONDS``) sending 16 channels of
1000-sample blocks as fast as BLOCK congestion control lets it, to a subscriber in this process
that decodes every block and checks every channel's sequence numbers; it prints samples/s and
lost blocks (expected 0). Loopback only, multicast off.
"""

from __future__ import annotations

import argparse
import queue
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from pipeline.core import transport as tr
from pipeline.core import wire
from pipeline.core.block import SampleBlock
from pipeline.service.recorder import LoggingSettings, McapRecorder
from replay.reader import open_log
from tests.support.oracles import encode_block_reference

CHANNELS = [f"w:s{i}" for i in range(16)]


def _rate(n: int, dt: float, samples: int) -> str:
    return f"{n / dt:12,.0f} blocks/s {n * samples / dt / 1e6:9.1f} M samples/s"


def _timeit(fn, n: int) -> float:
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return time.perf_counter() - t


def _bytes_field_class():
    """The alternative considered: the samples as one ``bytes values_le_f64`` field."""
    fdp = descriptor_pb2.FileDescriptorProto(name="bench/alt.proto", package="bench",
                                             syntax="proto3")
    m = fdp.message_type.add(name="BlockBytes")
    F = descriptor_pb2.FieldDescriptorProto
    for i, (name, ftype) in enumerate([("channel", F.TYPE_STRING), ("start_ns", F.TYPE_INT64),
                                       ("rate_hz", F.TYPE_DOUBLE), ("seq", F.TYPE_UINT64)], 1):
        m.field.add(name=name, number=i, type=ftype, label=F.LABEL_OPTIONAL)
    m.field.add(name="values_le_f64", number=8, type=F.TYPE_BYTES, label=F.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("bench.BlockBytes"))


def _codec_rows(b: SampleBlock, alt) -> list:
    data = wire.encode_block(b)
    alt_data = alt(channel=b.channel, start_ns=b.start_ns, rate_hz=b.rate_hz, seq=b.seq,
                   values_le_f64=b.values.tobytes()).SerializeToString()

    def alt_enc() -> None:
        alt(channel=b.channel, start_ns=b.start_ns, rate_hz=b.rate_hz, seq=b.seq,
            values_le_f64=b.values.tobytes()).SerializeToString()

    def alt_dec() -> None:
        msg = alt.FromString(alt_data)
        SampleBlock(msg.channel, msg.start_ns, msg.rate_hz,
                    np.frombuffer(msg.values_le_f64, "<f8"), msg.seq)

    return [
        ("encode_block (spliced packed)", lambda: wire.encode_block(b)),
        ("encode protobuf tolist()", lambda: encode_block_reference(b)),
        ("encode alt bytes field", alt_enc),
        ("decode_block (np.array)", lambda: wire.decode_block(data)),
        ("decode alt bytes field", alt_dec),
    ]


def bench_codec() -> None:
    print("== wire encode/decode (one thread)")
    rng = np.random.default_rng(0)
    alt = _bytes_field_class()
    for n, reps in ((100, 40_000), (1000, 10_000)):
        b = SampleBlock("w:s4", 1_700_000_000_000_000_000, 1000.0, rng.standard_normal(n), 12,
                        "m", "bench")
        data = wire.encode_block(b)
        rows = _codec_rows(b, alt)
        for name, fn in rows:
            print(f"  {n:5d} samples  {name:32s}{_rate(reps, _timeit(fn, reps), n)}")
        print(f"  {n:5d} samples  message size {len(data)} bytes")


def bench_mcap(tmp: Path) -> None:
    print("== MCAP (zstd, 1 MiB chunks, fsync at close only)")
    rng = np.random.default_rng(1)
    for n, count in ((100, 40_000), (1000, 8_000)):
        # Enough distinct random blocks to fill several chunks, so zstd cannot profit from
        # repeats (white noise is the worst case; measured signals compress better).
        pool = max(512, 4 * (1 << 20) // (8 * n))
        blocks = [SampleBlock(CHANNELS[i % 16], i * 10**8, 1000.0, rng.standard_normal(n),
                              i // 16, "m") for i in range(pool)]
        encoded = [wire.encode_block(b) for b in blocks]
        d = tmp / f"mcap{n}"
        settings = LoggingSettings(flush_interval_s=1.0, fsync=False, rotate_bytes=0,
                                   rotate_seconds=0)
        t = time.perf_counter()
        with McapRecorder(d, "bench", "", "bench", settings) as rec:
            for i in range(count):
                b = blocks[i % pool]
                rec.write_bytes("raw", encoded[i % pool], channel=b.channel,
                                publish_time_ns=b.start_ns, log_time_ns=i * 1000,
                                sequence=i)
            path = rec.current_path
        dt = time.perf_counter() - t
        size = path.stat().st_size
        print(f"  {n:5d} samples  write bytes          {_rate(count, dt, n)}  "
              f"({size / count / len(encoded[0]):.2f} of raw size)")
        for decode in (False, True):
            t = time.perf_counter()
            with open_log(path) as log:
                k = sum(1 for _ in log.messages(decode=decode))
            dt = time.perf_counter() - t
            label = "read + decode" if decode else "read bytes"
            print(f"  {n:5d} samples  {label:21s}{_rate(k, dt, n)}")


def _child(port: int, seconds: float) -> int:
    """Publisher process: 16 channels of 1000-sample blocks for ``seconds``."""
    session = tr.open_session(tr.loopback_settings(port, listen=False))
    acked = threading.Event()
    try:
        sub = tr.Subscriber(session, "bench", kinds={"status"},
                            callback=lambda m: acked.set() if m.decoded.get("ack") else None)
        with tr.Publisher(session, "bench") as pub:
            for ch in CHANNELS:
                if not pub.wait_for_subscribers("raw", ch, timeout=20):
                    return 3
            rng = np.random.default_rng(2)
            values = rng.standard_normal((64, 1000))
            sent = 0
            seq = 0
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                for k, ch in enumerate(CHANNELS):
                    pub.publish_block(SampleBlock(ch, seq * 10**9, 1000.0,
                                                  values[(seq + k) % 64], seq, "m", "bench"))
                sent += len(CHANNELS)
                seq += 1
            pub.publish_status({"done": True, "sent": sent})
            if not acked.wait(60):
                return 4
        sub.close()
    finally:
        session.close()
    return 0


def bench_zenoh(seconds: float) -> None:
    print(f"== Zenoh, two processes on loopback, 16 channels x 1000-sample blocks, "
          f"BLOCK congestion control, ~{seconds:.0f} s")
    listen = tr.loopback_settings()
    port = int(listen.listen[0].rsplit(":", 1)[1])
    with tr.Subscriber(listen, "bench", maxsize=1024) as sub:
        child = subprocess.Popen([sys.executable, "-m", "benchmarks.bench_io", "--child", str(port),
                                  str(seconds)])
        try:
            received = 0
            next_seq = dict.fromkeys(CHANNELS, 0)
            out_of_order = 0
            t_first = t_last = 0.0
            sent = None
            while sent is None or received < sent:
                try:
                    m = sub.get(timeout=30)
                except queue.Empty:
                    break
                if m.kind == "status":
                    sent = int(m.decoded["sent"])
                    continue
                b = m.decoded
                if b.seq != next_seq[b.channel]:
                    out_of_order += 1
                next_seq[b.channel] = b.seq + 1
                received += 1
                t_last = time.perf_counter()
                if received == 1:
                    t_first = t_last
            with tr.Publisher(sub.session, "bench") as pub:
                pub.wait_for_subscribers("status", timeout=10)
                pub.publish_status({"ack": True})
            child.wait(60)
        finally:
            if child.poll() is None:
                child.kill()
                child.wait(10)
    dt = t_last - t_first
    lost = (sent or 0) - received
    print(f"  sent {sent} blocks, received {received} (decoded, seq checked), lost {lost}, "
          f"out of order {out_of_order}, child exit {child.returncode}")
    if dt > 0:
        print(f"  throughput {_rate(received, dt, 1000)}")


def bench_history(n: int = 20_000) -> None:
    """Publishing cost of numbering and caching (pipeline/core/history.py), and how long a late
    subscriber takes to catch up: ``n`` 1 kB raw messages on one key (0.1 s blocks), a subscriber
    session and
    a publishing session in this process, on loopback."""
    print(f"== history: {n} messages of 1 kB on one key, two sessions in one process")
    payload = b"x" * 1000
    listen = tr.loopback_settings()  # the publishers listen, as an acquisition node can
    port = int(listen.listen[0].rsplit(":", 1)[1])
    session = tr.open_session(listen)
    pubs = [tr.Publisher(session, "bench", history_s=h) for h in (0.0, 3600.0)]
    sub = tr.Subscriber(tr.loopback_settings(port, listen=False), "bench", kinds={"raw"},
                        decode=False, callback=lambda m: None)
    try:
        assert tr.wait_connected(session, 10.0)
        plain = session.declare_publisher(tr.key_for("bench", "raw", "w:s1"),
                                          congestion_control=zenoh.CongestionControl.BLOCK)
        rows = [("plain zenoh publisher", lambda: plain.put(payload))]
        for pub in pubs:
            pub.wait_for_subscribers("raw", "w:s1", timeout=10)
            rows.append((f"bridgeid Publisher, history_s={pub.history_s:g}",
                         lambda pub=pub: pub.publish_bytes("raw", payload, "w:s1", 0.1)))
        for label, fn in rows:
            dt = _timeit(fn, n)
            print(f"  {label:38s} {n / dt:10,.0f} puts/s  {dt / n * 1e6:6.2f} us/put")
        plain.undeclare()
        late = tr.open_session(tr.loopback_settings(port, listen=False))
        got = [0]
        try:
            assert tr.wait_connected(late, 10.0)
            t = time.perf_counter()
            with tr.Subscriber(late, "bench", kinds={"raw"}, decode=False, history=True,
                               callback=lambda m: got.__setitem__(0, got[0] + 1)) as s2:
                s2.history_complete.wait(60)
                dt = time.perf_counter() - t
        finally:
            late.close()
        print(f"  late subscriber: catch-up complete after {dt * 1e3:.0f} ms with {got[0]} "
              f"messages from the cache (it keeps {tr.cache_depth('raw', 3600.0, 0.1)})")
    finally:
        for pub in pubs:
            pub.close()
        sub.close()
        session.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_io", description=__doc__)
    ap.add_argument("--seconds", type=float, default=10.0, help="Zenoh run length, s")
    ap.add_argument("--skip-zenoh", action="store_true")
    ap.add_argument("--child", nargs=2, metavar=("PORT", "SECONDS"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return _child(int(args.child[0]), float(args.child[1]))
    bench_codec()
    with tempfile.TemporaryDirectory() as tmp:
        bench_mcap(Path(tmp))
    if not args.skip_zenoh:
        bench_history()
        bench_zenoh(args.seconds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
