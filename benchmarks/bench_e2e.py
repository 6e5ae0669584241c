"""End-to-end benchmark: ``python -m benchmarks.bench_e2e [--seconds 60] [--skip-…]``; prints figures.

Nothing is asserted; every figure is measured on this machine, loopback only, multicast off.

a. **Sustained rate.** A synthetic publisher process (blocks of ``--block`` samples, N channels,
   paced at the nominal rate, channel k of block j due at ``(j + k/N)`` block periods, BLOCK
   congestion control) sends to a real ``bridgeid pipeline`` child process that logs to MCAP and
   runs the passage pipeline on every channel (the site has one displacement sensor per channel).
   Steps of channels × rate run ``--seconds`` s each, until one is not held. Per step: offered
   samples/s, received (pipeline), logged (read back from the MCAP: per-channel seq complete),
   lost blocks, the publisher's lag behind its schedule, the time the pipeline needed after the
   last send to have processed everything (its ``…/status`` every 1 s, so ±1 s), pipeline CPU
   (% of one core; user+system from /proc over the step). Held = no lost block, every channel's
   seq complete, publisher lag < 1 s and drained within 3 s.
b. **Latency** over ``--passages`` simulated passages of the demo site (2 channels at 200 Hz,
   the demo's 50-sample blocks, vehicle events as the axle tracker emits them) paced ``--pace`` ×
   real time into a ``bridgeid pipeline`` child: the pipeline's own ``latency_ms`` (arrival of the
   block that completed the passage → result published) and, from the publisher side, the time
   from sending the block that holds the window's end sample (``window_ns.end``, the sample that
   completes the decay hold) to receiving the result.
c. **Replay** of 16-channel, 1 kHz logs (``--replay-minutes``, default 10 and 60) written with
   McapRecorder (seeded noise, a simulated passage every 5 min from minute 2), replayed as fast
   as possible through the in-process PassagePipeline (open_log → feed_block/feed_event) in a
   child process: real-time factor, ru_maxrss, and in a second child the tracemalloc peak.
   Temporary logs are deleted.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pipeline.core import transport as tr
from pipeline.core.block import Event, FrameBlock, SampleBlock

NOISE_STD = 2.0e-5  # m, as the demo's simulated sensors
DEMO = Path(__file__).resolve().parent.parent / "pipeline" / "sites" / "demo.toml"

# The demo's five-span bridge; sensors and vehicles are added per benchmark.
_STRUCTURE = """\
[site]
name = "{name}"

[structure]
spans = [39.0, 46.8, 46.8, 46.8, 39.0]
mass_per_length = 4300.0
EI_design = 2.0214328317e10
damping_ratio = 0.02
elements_per_span = 12
{supports}
[[vehicles]]
id = "T1"
speed = 5.5556
entry_time = 5.0
[[vehicles.axles]]
id = "T1a1"
load = 152000.0
offset = 0.0
[[vehicles.axles]]
id = "T1a2"
load = 257000.0
offset = 4.5

[identify]
pre_window = 4.0

[simulation]
rate_hz = {rate}
pre = 6.0
noise_std = {noise}
passages = 1
seed = 7
"""
_SUPPORT_X = (0.0, 39.0, 85.8, 132.6, 179.4, 218.4)
# Sensor positions: span midpoints and quarter points (sensors beyond 8 share positions: the
# pipeline's work per channel does not depend on where the sensor is).
_SENSOR_X = (19.5, 62.4, 109.2, 156.0, 198.9, 50.7, 97.5, 144.3, 167.7, 29.25, 74.1, 120.9,
             191.1, 9.75, 208.65, 179.4 - 11.7)


def bench_site_text(name: str, n_sensors: int, rate_hz: float,
                    compression: str | None = None) -> str:
    """A site file: the demo bridge, ``n_sensors`` displacement sensors ``s0…`` (channels
    ``w:s<i>``), the demo truck, no devices (the bench publishes blocks itself); the MCAP
    chunk ``compression`` in ``[logging]`` when given (default: the site default, zstd)."""
    supports = "".join(f'[[structure.supports]]\nx = {x}\nkind = "pin"\n' for x in _SUPPORT_X)
    text = _STRUCTURE.format(name=name, supports=supports, rate=float(rate_hz), noise=NOISE_STD)
    for i in range(n_sensors):
        text += (f'\n[[sensors]]\nid = "s{i}"\nx = {_SENSOR_X[i % len(_SENSOR_X)]}\n'
                 f'quantity = "displacement"\n')
    if compression is not None:
        text += f'\n[logging]\ncompression = "{compression}"\n'
    return text


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (all its threads), s, from /proc/<pid>/stat."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _pipeline_child(config: Path, port: int, log_dir: Path, timeout: float):
    from pipeline.app.supervise import PipelineChild

    child = PipelineChild(str(config), f"tcp/127.0.0.1:{port}", log_dir=str(log_dir),
                          passages=None, timeout=timeout)
    if not child.ready.wait(60):
        child.stop()
        raise RuntimeError("pipeline child did not start: " + " | ".join(child.lines[-5:]))
    return child


def _json_line(proc: subprocess.Popen, tag: str) -> dict | None:
    out, _ = proc.communicate()
    for line in out.splitlines():
        if line.startswith(tag + " "):
            return json.loads(line[len(tag) + 1:])
    return None


# --------------------------------------------------------------------------------------------
# a. sustained rate


def _status_watcher(session, site: str):
    """A status subscriber; returns (subscriber, latest-status holder, event set per status)."""
    latest: dict = {}
    changed = threading.Event()

    def on_status(m) -> None:
        latest.clear()
        latest.update(m.decoded)
        changed.set()

    return tr.Subscriber(session, site, kinds={"status"}, callback=on_status), latest, changed


def publisher_main(args: argparse.Namespace) -> int:
    """Throughput publisher (child process): paced blocks of every channel, then waits until the
    pipeline's status says everything was received (or ``--drain`` s) and prints SENT."""
    n, rate, block, seconds = args.channels, args.rate, args.block, args.seconds
    names = [f"w:s{i}" for i in range(n)]
    pool = np.random.default_rng(2).standard_normal((64, block)) * NOISE_STD
    block_s = block / rate
    block_ns = round(block * 1e9 / rate)
    n_blocks = max(1, round(seconds / block_s))
    kind = "frame" if args.frames else "raw"
    session = tr.open_session(tr.loopback_settings(args.port, listen=False))
    try:
        sub, latest, changed = _status_watcher(session, args.site)
        # The history cache holds history_s of every message: 60 s (the default) at 10 M
        # samples/s would be 4.8 GB; a frame series keeps 2 s.
        pub = tr.Publisher(session, args.site, history_s=2.0 if args.frames else None)
        if not pub.wait_for_subscribers(kind, "bench" if args.frames else names[0],
                                        timeout=30):
            print("no subscriber", file=sys.stderr)
            return 3
        # Frames are windows of 32 MB of noise, none repeated within 32 MB of the stream:
        # zstd must not find repeats in a 1 MiB chunk that a device's noise would not have.
        noise = (np.random.default_rng(3).standard_normal(max(4 << 20, 2 * n * block))
                 * NOISE_STD if args.frames else np.zeros(0))

        def frame_at(j: int) -> np.ndarray:
            start = (j * n * block) % (noise.size - n * block + 1)
            return noise[start:start + n * block].reshape(n, block)

        print("READY", flush=True)
        base_ns = time.time_ns()
        t0 = time.monotonic()
        lag_max = 0.0
        lag = 0.0
        for j in range(n_blocks if args.frames else 0):  # one FrameBlock of every channel
            lag = time.monotonic() - (t0 + j * block_s)
            if lag < -1e-3:
                time.sleep(-lag)  # pacing at the nominal rate (not synchronisation)
                lag = 0.0
            lag_max = max(lag_max, lag)
            pub.publish_frame(FrameBlock("bench", base_ns + j * block_ns, rate, tuple(names),
                                         ("m",) * n, frame_at(j), j))
        for j in range(0 if args.frames else n_blocks):
            for k, ch in enumerate(names):
                due = t0 + (j + k / n) * block_s
                lag = time.monotonic() - due
                if lag < -1e-3:
                    time.sleep(-lag)  # pacing at the nominal rate (not synchronisation)
                    lag = 0.0
                lag_max = max(lag_max, lag)
                pub.publish_block(SampleBlock(ch, base_ns + j * block_ns, rate,
                                              pool[(j * 7 + k) % 64], j, "m", "bench"))
        t_sent = time.monotonic()
        sent = n_blocks * (1 if args.frames else n)
        drained = None
        while time.monotonic() - t_sent < args.drain:
            if latest.get("received", {}).get(kind, 0) >= sent:
                drained = time.monotonic() - t_sent
                break
            changed.wait(0.2)
            changed.clear()
        ru = resource.getrusage(resource.RUSAGE_SELF)
        print("SENT " + json.dumps({
            # the last message's slot ends block_s/n after it is due
            "blocks": sent, "per_channel": n_blocks,
            "send_s": t_sent - t0 + block_s / (1 if args.frames else n),
            "final_lag_s": lag, "max_lag_s": lag_max, "drained_s": drained,
            "received_status": latest.get("received", {}).get(kind, 0),
            "publisher_cpu_s": ru.ru_utime + ru.ru_stime}), flush=True)
        pub.close()
        sub.close()
    finally:
        session.close()
    return 0


@dataclass
class StepResult:
    """One throughput step (see the module docstring)."""

    channels: int
    rate_hz: float
    offered: float  # samples/s, nominal
    sent_rate: float  # samples/s, achieved by the publisher
    received: int  # blocks, pipeline status (processed)
    logged: int  # raw blocks in the MCAP log
    lost: int  # blocks sent and not logged
    seq_complete: bool
    max_lag_s: float
    drained_s: float | None
    pipeline_cpu: float  # % of one core
    publisher_cpu: float
    held: bool
    hung: bool  # the pipeline did not stop on SIGTERM (killed; its log recovered)
    frames: bool = False  # one FrameBlock per block time of every channel, not a block each
    limits: object = None  # benchmarks.e2e_limits.Limits of the step's messages, same run


def _log_blocks(log_dir: Path, complete: bool) -> tuple[int, dict[str, list[int]]]:
    """Raw blocks in the logs and their seqs per channel; a log whose writer was killed
    (``complete`` False) is first rebuilt with replay.recover."""
    from replay.reader import open_log
    from replay.recover import recover

    seqs: dict[str, list[int]] = {}
    total = 0
    for f in sorted(log_dir.glob("*.mcap")):
        if not complete:
            fixed = f.with_suffix(".recovered")
            recover(f, fixed)
            f.unlink()
            f = fixed.rename(f)
        with open_log(f) as log:
            for m in log.messages(kinds={"raw", "frame"}):
                names = m.decoded.channels if m.kind == "frame" else (m.channel,)
                for name in names:  # a frame is every channel's block of that seq
                    seqs.setdefault(name, []).append(m.decoded.seq)
                total += 1
    return total, seqs


def run_step(tmp: Path, channels: int, rate: float, block: int, seconds: float,
             frames: bool = False, compression: str | None = None) -> StepResult:
    site = "bench"
    cfg = tmp / f"site{channels}.toml"
    cfg.write_text(bench_site_text(site, channels, rate, compression))
    log_dir = tmp / f"log{channels}x{rate:g}"
    port = tr.free_port()
    child = _pipeline_child(cfg, port, log_dir, timeout=seconds + 300)
    try:
        pub = subprocess.Popen(
            [sys.executable, "-m", "benchmarks.bench_e2e", "--publisher", "--port", str(port),
             "--site", site, "--channels", str(channels), "--rate", str(rate), "--block",
             str(block), "--seconds", str(seconds), "--drain", "30",
             *(["--frames"] if frames else [])],
            stdout=subprocess.PIPE, text=True)
        assert pub.stdout is not None
        first = pub.stdout.readline()
        if not first.startswith("READY"):
            pub.kill()
            raise RuntimeError(f"publisher did not start: {first!r}")
        cpu0, w0 = cpu_seconds(child.proc.pid), time.monotonic()
        sent = _json_line(pub, "SENT") or {}
        cpu1, w1 = cpu_seconds(child.proc.pid), time.monotonic()
    finally:
        child.stop(30)
    hung = child.summary is None  # did not stop on SIGTERM within 30 s: killed
    logged, seqs = _log_blocks(log_dir, complete=not hung)
    per = sent.get("per_channel", 0)
    complete = all(sorted(seqs.get(f"w:s{i}", [])) == list(range(per)) for i in range(channels))
    for f in log_dir.glob("*.mcap"):
        f.unlink()
    log_dir.rmdir()
    lost = sent.get("blocks", 0) - logged
    drained = sent.get("drained_s")
    held = (not hung and lost == 0 and complete and sent.get("max_lag_s", 99) < 1.0 and drained is not None
            and drained < 3.0)
    received = ((child.summary or {}).get("received") or {}).get("frame" if frames else "raw", 0)
    per_msg = block * (channels if frames else 1)
    return StepResult(channels, rate, channels * rate,
                      sent.get("blocks", 0) * per_msg / max(sent.get("send_s", 1e-9), 1e-9),
                      received, logged, lost, complete, sent.get("max_lag_s", float("nan")),
                      drained, 100 * (cpu1 - cpu0) / (w1 - w0),
                      100 * sent.get("publisher_cpu_s", 0.0) / max(w1 - w0, 1e-9), held, hung,
                      frames)


def bench_throughput(args: argparse.Namespace) -> None:
    print(f"== a. sustained rate: publisher process -> Zenoh (loopback, BLOCK) -> bridgeid "
          f"pipeline process -> MCAP (zstd, fsync each 1 s flush); {args.block}-sample blocks, "
          f"{args.seconds:g} s per step; every channel is a site sensor (aligned, detected)")
    print(f"  {'channels x rate':>16} {'offered/s':>11} {'sent/s':>11} {'received':>9} "
          f"{'logged':>9} {'lost':>5} {'seq ok':>6} {'pub lag':>8} {'drain':>6} "
          f"{'pipe CPU':>8} {'pub CPU':>7}  held")
    best: StepResult | bool | None = None
    held: list[StepResult] = []
    with tempfile.TemporaryDirectory(prefix="bench-e2e-") as tmp:
        for step in _steps(args.steps):
            if step is None:  # next series: a failed step ends only its own series
                print("  --", flush=True)
                best = None
                continue
            ch, rate = step
            if best is False:
                continue
            r = run_step(Path(tmp), ch, rate, args.block, args.seconds)
            drain = "-" if r.drained_s is None else f"{r.drained_s:.1f}s"
            print(f"  {r.channels:>7d} x {r.rate_hz:>6.0f} {r.offered:>11,.0f} "
                  f"{r.sent_rate:>11,.0f} {r.received:>9d} {r.logged:>9d} {r.lost:>5d} "
                  f"{r.seq_complete!s:>6} {r.max_lag_s:>7.2f}s {drain:>6} "
                  f"{r.pipeline_cpu:>7.0f}% {r.publisher_cpu:>6.0f}%  "
                  f"{'yes' if r.held else 'NO'}"
                  f"{'  (pipeline hung: killed after SIGTERM, log recovered)' if r.hung else ''}",
                  flush=True)
            if not r.held:
                best = False  # skip the rest of this series
                continue
            held.append(r)
            best = r
    for r in sorted(held, key=lambda r: -r.offered)[:1]:
        print(f"  highest held: {r.channels} channels x {r.rate_hz:.0f} Hz = "
              f"{r.offered / 1e6:.3f} M samples/s for {args.seconds:g} s, no block lost")
    if not held:
        print("  held: none")


def bench_frame_throughput(args: argparse.Namespace) -> None:
    """a, with frames: one FrameBlock of every channel per ``--frame-s`` s, each step beside
    its limits measured right after it (benchmarks/e2e_limits.py)."""
    from benchmarks.e2e_limits import measure

    print(f"== a'. sustained rate, device frames: publisher process -> one bridgeid.FrameBlock "
          f"of every channel per {args.frame_s:g} s -> Zenoh (loopback, BLOCK) -> bridgeid "
          f"pipeline process (feed_frame; MCAP on its writer thread, "
          f"{args.compression or 'zstd'}, fsync each 1 s "
          f"flush); {args.seconds:g} s per step; limits of the same frames measured after "
          f"each step, M samples/s")
    print(f"  {'channels x rate':>16} {'frame':>6} {'offered/s':>11} {'sent/s':>11} "
          f"{'frames':>7} {'logged':>7} {'lost':>4} {'seq ok':>6} {'pub lag':>8} {'drain':>6} "
          f"{'pipe CPU':>8} {'pub CPU':>7}  held  {'cumsum':>7} {'zenoh':>7} {'mcap':>7}")
    held: list[StepResult] = []
    with tempfile.TemporaryDirectory(prefix="bench-e2e-") as tmp:
        stopped = False
        for step in _steps(args.frame_steps):
            if step is None:
                print("  --", flush=True)
                stopped = False
                continue
            if stopped:
                continue
            ch, rate = step
            n = max(1, round(rate * args.frame_s))
            r = run_step(Path(tmp), ch, rate, n, args.seconds, frames=True,
                         compression=args.compression)
            lim = measure(ch, n, args.compression or "zstd")
            drain = "-" if r.drained_s is None else f"{r.drained_s:.1f}s"
            print(f"  {r.channels:>7d} x {r.rate_hz:>6.0f} {n:>6d} {r.offered:>11,.0f} "
                  f"{r.sent_rate:>11,.0f} {r.received:>7d} {r.logged:>7d} {r.lost:>4d} "
                  f"{r.seq_complete!s:>6} {r.max_lag_s:>7.2f}s {drain:>6} "
                  f"{r.pipeline_cpu:>7.0f}% {r.publisher_cpu:>6.0f}%  "
                  f"{'yes ' if r.held else 'NO  '}  {lim.cumsum:>7.1f} {lim.zenoh:>7.1f} "
                  f"{lim.mcap:>7.1f}"
                  f"{'  (pipeline hung: killed after SIGTERM, log recovered)' if r.hung else ''}",
                  flush=True)
            if r.held:
                held.append(r)
            else:
                stopped = True  # the first step not held ends its series
    for r in sorted(held, key=lambda r: -r.offered)[:1]:
        print(f"  highest held: {r.channels} channels x {r.rate_hz:.0f} Hz = "
              f"{r.offered / 1e6:.3f} M samples/s for {args.seconds:g} s, no frame lost")
    if not held:
        print("  held: none")


def _steps(spec: str) -> list[tuple[int, float] | None]:
    """``"16x1000,64x1000/16x16000"`` -> steps, None between series."""
    out: list[tuple[int, float] | None] = []
    for k, series in enumerate(spec.split("/")):
        if k:
            out.append(None)
        for step in series.split(","):
            ch, rate = step.lower().split("x")
            out.append((int(ch), float(rate)))
    return out


# --------------------------------------------------------------------------------------------
# b. latency


def latency_publisher_main(args: argparse.Namespace) -> int:
    """Latency publisher (child): the demo site's simulated passages as blocks and vehicle
    events, paced; records when each block was sent and when each result arrived."""
    from pipeline.core.site.config import load_site
    from pipeline.sim.streams import passage_series

    site = load_site(args.config)
    opts = replace(site.simulation, passages=args.passages,
                   interval=args.interval)
    series = passage_series(site, opts)
    names = [n for n in series.signals if n.startswith("w:")]
    rate = series.rate_hz
    block = args.block
    n = len(series.signals[names[0]])
    n_blocks = n // block
    dt_ns = 1e9 / rate
    results: list[tuple[float, dict]] = []
    got = threading.Event()

    def on_result(m) -> None:
        # Each passage gives an identification (stage "identify", published once the response
        # has decayed) and then a slower "diagnosis" result; latency is about the first.
        results.append((time.monotonic(), m.decoded))
        ident = [r for _, r in results if r.get("stage") != "diagnosis"]
        ok = sum(1 for r in ident if r.get("status") in ("ok", "timed_out"))
        diag = sum(1 for _, r in results if r.get("stage") == "diagnosis")
        if len(ident) >= args.passages and (not args.wait_diagnosis or diag >= ok):
            got.set()

    session = tr.open_session(tr.loopback_settings(args.port, listen=False))
    try:
        sub = tr.Subscriber(session, site.name, kinds={"result"}, callback=on_result)
        pub = tr.Publisher(session, site.name)
        if not pub.wait_for_subscribers("raw", names[0], timeout=30):
            return 3
        base_ns = time.time_ns()
        # What the acquisition publishes: every axle hit at the detectors (before the bridge),
        # then the axle tracker's vehicle event, once the rear axle has passed the last detector
        # and the detectors were quiet for 1 s (here: last hit + 1 s).
        events: list[tuple[int, Event]] = []
        for v in series.vehicles:
            entry_ns = round(base_ns + v.entry_time * 1e9)
            hits = [(round(entry_ns + (d.x + a.offset) / v.speed * 1e9), d.id)
                    for a in v.axles for d in site.axle_detectors]
            for t_hit, det in hits:
                events.append((t_hit, Event("axle", t_hit, "can-node", "axle:detectors",
                                            data={"detector": det})))
            t_v = max(t for t, _ in hits) + 1_000_000_000 if hits else entry_ns
            events.append((t_v, Event("vehicle", t_v, "axles", data={
                "vehicle": v.id.split(".")[0], "speed": v.speed, "entry_time_ns": entry_ns,
                "n_axles": len(v.axles)})))
        events.sort(key=lambda e: e[0])
        sent_at = np.zeros(n_blocks)
        t0 = time.monotonic()
        block_s = block / rate / args.pace
        for j in range(n_blocks):
            due = t0 + j * block_s
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)  # pacing at pace × real time (not synchronisation)
            start_ns = base_ns + round(j * block * dt_ns)
            while events and events[0][0] <= start_ns:
                pub.publish_event(events.pop(0)[1])
            for k, ch in enumerate(names):
                pub.publish_block(SampleBlock(ch, start_ns, rate,
                                              series.signals[ch][j * block:(j + 1) * block],
                                              j, "m", "bench"))
            sent_at[j] = time.monotonic()  # the last channel's block of this period is out
        got.wait(300)
        ident = [(t, r) for t, r in results if r.get("stage") != "diagnosis"]
        diag_at = {r.get("passage"): t for t, r in results if r.get("stage") == "diagnosis"}
        e2e = []
        for t_rx, r in ident:
            end = (r.get("window_ns") or {}).get("end")
            if end is None:
                continue
            j = int((end - base_ns) / dt_ns) // block
            if 0 <= j < n_blocks:
                e2e.append((t_rx - sent_at[j]) * 1e3)
        print("LATENCY " + json.dumps({
            "results": len(ident), "status": [r.get("status") for _, r in ident],
            "reasons": [r.get("reason") for _, r in ident if r.get("reason")],
            "pipeline_ms": [r.get("latency_ms") for _, r in ident], "e2e_ms": e2e,
            "diagnosis_after_ms": [(diag_at[r.get("passage")] - t) * 1e3 for t, r in ident
                                   if r.get("passage") in diag_at],
            "EI": [r.get("EI") for _, r in ident if r.get("status") == "ok"],
            "truth": series.recording.EI}), flush=True)
        pub.close()
        sub.close()
    finally:
        session.close()
    return 0


def pipeline_child_main(args: argparse.Namespace) -> int:
    """``bridgeid pipeline`` (the product's entry point) with, for ``--no-diagnosis``, the
    PassagePipeline's diagnosis stage off (a benchmark-only switch; product code unchanged)."""
    import functools

    from pipeline.app.cli import main as cli_main
    from pipeline.stream import identifier as passages

    if args.no_diagnosis:
        init = passages.PassagePipeline.__init__
        passages.PassagePipeline.__init__ = functools.partialmethod(init, diagnose=False)
    return cli_main(args.cli_args)


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def bench_latency(args: argparse.Namespace) -> None:
    print(f"== b. latency: {args.passages} simulated passages of the demo site (2 channels, "
          f"200 Hz, 50-sample blocks, {args.interval:g} s apart) at {args.pace:g}x real time into a bridgeid pipeline "
          f"process (MCAP on)")
    if not args.latency_diagnosis:
        print("  the per-passage diagnosis stage (forward-model fit after each identification) "
              "is switched off in the pipeline child (--latency-diagnosis turns it on)")
    with tempfile.TemporaryDirectory(prefix="bench-lat-") as tmp:
        port = tr.free_port()
        cmd = [sys.executable, "-m", "benchmarks.bench_e2e", "--pipeline-child"]
        if not args.latency_diagnosis:
            cmd.append("--no-diagnosis")
        cmd += ["--", "pipeline", "--config", str(DEMO), "--listen", f"tcp/127.0.0.1:{port}",
                "--log-dir", str(Path(tmp) / "log"), "--timeout", "1800", "--json-lines"]
        child = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        assert child.stdout is not None
        if child.stdout.readline().strip() != "READY":
            child.kill()
            raise RuntimeError("pipeline child did not start")
        try:
            pub = subprocess.Popen(
                [sys.executable, "-m", "benchmarks.bench_e2e", "--latency-publisher", "--port",
                 str(port), "--config", str(DEMO), "--passages", str(args.passages),
                 "--interval", str(args.interval),
                 "--pace", str(args.pace), "--block", "50"]
                + (["--wait-diagnosis"] if args.latency_diagnosis else []),
                stdout=subprocess.PIPE, text=True)
            lat = _json_line(pub, "LATENCY") or {}
        finally:
            child.terminate()
            try:
                child.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                child.kill()
                child.communicate()
    pm = [x for x in lat.get("pipeline_ms", []) if x is not None]
    e2e = lat.get("e2e_ms", [])
    ok = [s for s in lat.get("status", []) if s == "ok"]
    truth = lat.get("truth") or float("nan")
    errs = [abs(e / truth - 1) for e in lat.get("EI", []) if e]
    print(f"  results {lat.get('results', 0)} ({len(ok)} ok), max |EI/truth - 1| "
          f"{max(errs) if errs else float('nan'):.3%}")
    print(f"  statuses: {dict(Counter(lat.get('status', [])))}"
          + (f"; first failure: {lat['reasons'][0]}" if lat.get("reasons") else ""))
    for label, v in (("pipeline latency_ms (block arrival -> result published)", pm),
                     ("end to end (block with window end sent -> result received)", e2e),
                     ("diagnosis result after the identification (received)",
                      lat.get("diagnosis_after_ms", []))):
        if v:
            print(f"  {label}: median {statistics.median(v):.1f} ms, p99 {_pct(v, 99):.1f} ms, "
                  f"min {min(v):.1f}, max {max(v):.1f} (n = {len(v)})")


# --------------------------------------------------------------------------------------------
# c. replay


REPLAY_CHANNELS = 16
REPLAY_RATE = 1000.0
PASSAGE_EVERY_S = 300
FIRST_PASSAGE_S = 120


def write_replay_log(directory: Path, minutes: float, passage: dict[str, np.ndarray],
                     frames: bool = False) -> Path:
    """A ``minutes`` long 16-channel 1 kHz log of 1000-sample blocks: seeded noise, and the
    simulated ``passage`` (channel -> samples) every 5 min from minute 2; with ``frames`` each
    second's 16 blocks are one device frame (``bridgeid.FrameBlock``). Returns its path."""
    from pipeline.core.block import FrameBlock
    from pipeline.core.version import __version__
    from pipeline.service.recorder import LoggingSettings, McapRecorder

    names = [f"w:s{i}" for i in range(REPLAY_CHANNELS)]
    text = bench_site_text("replay", REPLAY_CHANNELS, REPLAY_RATE)
    settings = LoggingSettings(rotate_bytes=0, rotate_seconds=0, fsync=False)
    rng = np.random.default_rng(3)
    block = 1000
    n_blocks = int(minutes * 60 * REPLAY_RATE) // block
    total = n_blocks * block
    plen = len(passage[names[0]])
    starts = [int(s * REPLAY_RATE) for s in range(FIRST_PASSAGE_S, int(minutes * 60),
                                                  PASSAGE_EVERY_S)]
    starts = [s for s in starts if s + plen <= total]
    base_ns = 1_800_000_000_000_000_000
    with McapRecorder(directory, "replay", text, __version__, settings) as rec:
        for j in range(n_blocks):
            a = j * block
            vals = rng.standard_normal((REPLAY_CHANNELS, block)) * NOISE_STD
            for s in starts:
                lo, hi = max(a, s), min(a + block, s + plen)
                if lo < hi:
                    for i, ch in enumerate(names):
                        vals[i, lo - a:hi - a] = passage[ch][lo - s:hi - s]
            t_ns = base_ns + j * 1_000_000_000
            if frames:
                rec.write_frame(FrameBlock("bench", t_ns, REPLAY_RATE, tuple(names),
                                           ("m",) * len(names), vals, j),
                                log_time_ns=t_ns + 1_000_000_000)
                continue
            for i, ch in enumerate(names):
                rec.write_block(SampleBlock(ch, t_ns, REPLAY_RATE, vals[i], j, "m", "bench"),
                                log_time_ns=t_ns + 1_000_000_000)
        path = rec.current_path
    assert path is not None
    return path


def replay_child_main(args: argparse.Namespace) -> int:
    """Replay one log through the in-process PassagePipeline as fast as possible; print REPLAY."""
    if args.tracemalloc:
        import tracemalloc

        tracemalloc.start()
    from pipeline.core.site.config import parse_site
    from pipeline.core.threads import configure_blas_threads
    from pipeline.stream.identifier import PassagePipeline
    from replay.reader import open_log

    configure_blas_threads()  # as the bridgeid CLI does at start
    t = time.perf_counter()
    samples = 0
    with open_log(args.replay_child) as log:
        site = parse_site(log.metadata.site_config_text, str(args.replay_child))
        # The per-passage diagnosis (forward-model fit) is a separate, much slower stage; it
        # is off unless --diagnose (it would dominate: see the report).
        try:
            pipe = PassagePipeline(site, diagnose=args.diagnose)
        except TypeError:  # a PassagePipeline without the diagnosis stage
            pipe = PassagePipeline(site)
        span_s = (log.metadata.end_ns - log.metadata.start_ns) / 1e9 + 1.0
        for m in log.messages(kinds={"raw", "frame", "event"}):
            if m.kind == "raw":
                pipe.feed_block(m.decoded)
                samples += m.decoded.n
            elif m.kind == "frame":
                pipe.feed_frame(m.decoded)
                samples += m.decoded.values.size
            else:
                pipe.feed_event(m.decoded)
    wall = time.perf_counter() - t
    out = {"wall_s": wall, "log_s": span_s, "samples": samples,
           "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
           "results": [(r.get("status"), r.get("EI")) for r in pipe.results]}
    if args.tracemalloc:
        import tracemalloc

        out["tracemalloc_peak_mb"] = tracemalloc.get_traced_memory()[1] / 2**20
    print("REPLAY " + json.dumps(out), flush=True)
    return 0


def _replay_run(path: Path, tracemalloc: bool, diagnose: bool) -> dict:
    cmd = [sys.executable, "-m", "benchmarks.bench_e2e", "--replay-child", str(path)]
    if diagnose:
        cmd.append("--diagnose")
    if tracemalloc:
        cmd.append("--tracemalloc")
    return _json_line(subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True), "REPLAY") or {}


def bench_replay(args: argparse.Namespace) -> None:
    from pipeline.core.site.config import parse_site
    from pipeline.sim.scenario import simulate_site

    print(f"== c. replay: {REPLAY_CHANNELS} channels x {REPLAY_RATE:.0f} Hz logs (1000-sample "
          f"blocks, zstd), a passage every {PASSAGE_EVERY_S // 60} min, in-process "
          f"PassagePipeline, as fast as possible, one child process per run")
    site = parse_site(bench_site_text("replay", REPLAY_CHANNELS, REPLAY_RATE))
    rec = simulate_site(site, site.simulation)
    passage = dict(rec.channels)
    truth = rec.EI
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        for frames in (False, True):
            print("  one message per channel and block:" if not frames else
                  "  one bridgeid.FrameBlock per second (16 channels):")
            for minutes in (float(m) for m in args.replay_minutes.split(",")):
                d = Path(tmp) / f"m{minutes:g}{'f' if frames else ''}"
                t = time.perf_counter()
                path = write_replay_log(d, minutes, passage, frames)
                wt = time.perf_counter() - t
                size = path.stat().st_size
                r = _replay_run(path, False, args.diagnose)
                m = _replay_run(path, True, args.diagnose)
                path.unlink()
                d.rmdir()
                res = r.get("results", [])
                ok = [ei for s, ei in res if s == "ok"]
                err = max((abs(ei / truth - 1) for ei in ok), default=float("nan"))
                rtf = r["log_s"] / r["wall_s"]
                print(f"  {minutes:4.0f} min log: {size / 2**20:7.1f} MiB written in {wt:5.1f} s; "
                      f"replay {r['samples'] / 1e6:6.1f} M samples in {r['wall_s']:6.2f} s = "
                      f"{rtf:6.0f}x real time ({r['samples'] / r['wall_s'] / 1e6:.1f} M "
                      f"samples/s); maxrss {r['maxrss_mb']:.0f} MB; tracemalloc peak "
                      f"{m.get('tracemalloc_peak_mb', float('nan')):.1f} MB; passages "
                      f"{len(ok)} ok / {len(res)} (max |EI/truth - 1| {err:.3%})", flush=True)


# --------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_e2e",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="a: seconds per step")
    ap.add_argument("--steps", default="16x1000,64x1000,256x1000,1024x1000,1536x1000,2048x1000"
                    "/16x16000,16x64000,16x128000,16x256000",
                    help="a: channels x rate steps, comma separated; '/' starts another series "
                    "(each series stops at its first step not held)")
    ap.add_argument("--block", type=int, default=1000, help="a: samples per block")
    ap.add_argument("--frame-steps", default="1024x1000,2048x1000,4096x1000,6144x1000,8192x1000,"
                    "12288x1000/16x128000,16x320000,16x640000,16x960000,16x1280000",
                    help="a': channels x rate steps of frames ('/' starts another series)")
    ap.add_argument("--frame-s", type=float, default=0.1, help="a': seconds of data per frame")
    ap.add_argument("--frames", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--compression", choices=("zstd", "lz4", "none"),
                    help="a': the site's [logging] compression (default the site default, zstd)")
    ap.add_argument("--passages", type=int, default=20, help="b: passages")
    ap.add_argument("--pace", type=float, default=50.0, help="b: × real time")
    ap.add_argument("--interval", type=float, default=120.0,
                    help="b: s between passages (the demo's 55 s lets passages merge, see report)")
    ap.add_argument("--replay-minutes", default="10,60", help="c: log lengths, minutes")
    for part in ("throughput", "frames", "latency", "replay"):
        ap.add_argument(f"--skip-{part}", action="store_true")
    # child process modes
    ap.add_argument("--publisher", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--latency-publisher", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--replay-child", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--tracemalloc", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--diagnose", action="store_true",
                    help="c: run the per-passage diagnosis in the replay too (slow)")
    ap.add_argument("--wait-diagnosis", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--latency-diagnosis", action="store_true",
                    help="b: keep the per-passage diagnosis stage on in the pipeline process")
    ap.add_argument("--pipeline-child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--no-diagnosis", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("cli_args", nargs="*", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--site", default="bench", help=argparse.SUPPRESS)
    ap.add_argument("--config", help=argparse.SUPPRESS)
    ap.add_argument("--channels", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--rate", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--drain", type=float, default=30.0, help=argparse.SUPPRESS)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.pipeline_child:
        return pipeline_child_main(args)
    if args.publisher:
        return publisher_main(args)
    if args.latency_publisher:
        return latency_publisher_main(args)
    if args.replay_child:
        return replay_child_main(args)
    print(f"bridgeid end-to-end benchmark ({os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.2f})", flush=True)
    if not args.skip_throughput:
        bench_throughput(args)
    if not args.skip_frames:
        bench_frame_throughput(args)
    if not args.skip_latency:
        bench_latency(args)
    if not args.skip_replay:
        bench_replay(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
