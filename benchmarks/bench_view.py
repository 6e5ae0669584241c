"""Cost of the Foxglove live view: ``python -m benchmarks.bench_view``.

The pipeline process's own path (:class:`~pipeline.service.process.PipelineService` taking each
message: the streaming identification, then the hand-over to the view) fed a synthetic record
(16 channels × 1 kHz, passages every 90 s, 100-sample blocks) as fast as it goes, then paced at
``--pace`` × real time, each in one run: without the view, then with the view on a free loopback
port and a WebSocket client (another process) subscribed to every channel, so every message is
encoded and sent, then without again. Prints the
pipeline's throughput and CPU (this process: pipeline, view thread and server) for each, the
messages the view served per second, and what it dropped. No log is written; the Zenoh session
is opened on loopback and carries nothing. Asserts nothing.
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import time

import numpy as np

from pipeline.core.block import SampleBlock
from pipeline.core.site.config import parse_site
from pipeline.core.site.live_view import LiveViewRequest
from pipeline.core.transport import Received, free_port, loopback_settings
from pipeline.service.live_view import LiveView
from pipeline.service.process import PipelineService
from tests.support.foxglove_client import FoxgloveClient
from tests.support.synth import SynthPassage, synth_record

SITE = """
[site]
name = "bench-view"
[structure]
spans = [30.0]
mass_per_length = 5000.0
EI_design = 5e9
[[vehicles]]
id = "T1"
speed = 10.0
entry_time = 0.0
[[vehicles.axles]]
id = "T1a1"
load = 1e5
"""


def _site(channels: int):
    sensors = "".join(f'[[sensors]]\nid = "s{k}"\nx = {30.0 * (k + 1) / (channels + 1):.3f}\n'
                      for k in range(channels))
    return parse_site(SITE + sensors, "<bench-view>")


def _messages(args) -> list[Received]:
    passages = [SynthPassage(t, 3.0) for t in np.arange(30.0, args.seconds - 60.0, 90.0)]
    rec = synth_record(0, args.seconds, passages, rate_hz=args.rate, n_response=args.channels)
    out = []
    n = len(next(iter(rec.channels.values())))
    for i, p in enumerate(range(0, n, args.block)):
        for c, values in rec.channels.items():
            block = SampleBlock(c, rec.t0_ns + round(p * 1e9 / args.rate), args.rate,
                                values[p:p + args.block], i, "m")
            out.append(Received("raw", f"bridgeid/bench-view/raw/{c}", c, b"", block))
    return out


def _client(url: str) -> int:
    """``--client URL``: subscribe to every channel until stdin closes, then print how many
    messages came (a process of its own: its decoding must not weigh on the pipeline's)."""
    client = FoxgloveClient(url)
    print("subscribed" if client.wait_for(lambda: len(client.channels) > 0, 10.0) else "none",
          flush=True)
    sys.stdin.read()
    client.close()
    print(sum(len(v) for v in client.messages.values()), flush=True)
    return 0


class _ClientProcess:
    def __init__(self, url: str, channels: int) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "benchmarks.bench_view", "--client",
                                      url], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True)
        assert self.proc.stdout.readline().strip() == "subscribed"

    def received(self) -> int:
        out, _ = self.proc.communicate(timeout=60)
        return int(out.split()[-1])


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _run(site, messages, view: LiveView | None, pace: float | None,
         rate: float) -> tuple[float, float, float]:
    """Feed every message, as fast as it goes or at ``pace`` × real time: (pipeline wall s,
    CPU s of the process meanwhile, s the view then took to show what was still queued)."""
    svc = PipelineService(site, loopback_settings(free_port()), log_dir=None, diagnose=False,
                          view=view)
    t0_ns = messages[0].decoded.start_ns
    try:
        wall, cpu = time.perf_counter(), _cpu()
        for msg in messages:
            if pace:  # the block is due when its data has been acquired (scaled by pace)
                due = wall + (msg.decoded.end_ns - t0_ns) / 1e9 / pace
                time.sleep(max(0.0, due - time.perf_counter()))
            svc._feed(msg)  # what run() does with each message taken from the subscriber
        wall, cpu = time.perf_counter() - wall, _cpu() - cpu
        drain = time.perf_counter()
        if view is not None:
            view.close(timeout=60.0, drain=True)
        return wall, cpu, time.perf_counter() - drain
    finally:
        svc.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--channels", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=300.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--block", type=int, default=100)
    ap.add_argument("--max-rate", type=float, default=100.0, help="view bins per channel, Hz")
    ap.add_argument("--pace", type=float, default=10.0,
                    help="the paced runs: × real time (default 10)")
    ap.add_argument("--client", metavar="URL", help=argparse.SUPPRESS)  # the client process
    args = ap.parse_args(argv)
    if args.client:
        return _client(args.client)

    site = _site(args.channels)
    messages = _messages(args)
    samples = args.channels * args.seconds * args.rate
    print(f"{args.channels} channels × {args.rate:g} Hz × {args.seconds:g} s in "
          f"{args.block}-sample blocks ({len(messages)} blocks), view bins ≤ {args.max_rate:g} Hz")
    print(f"  {'feed, view':<28} {'wall s':>7} {'CPU s':>7} {'CPU %':>6} {'M samples/s':>12}"
          f" {'× real time':>12} {'drain s':>8} {'served msg/s':>13} {'dropped blocks':>15}")
    runs = [(pace, label) for pace in (None, args.pace)
            for label in ("off", "on, client subscribed", "off (again)")]
    for pace, label in runs:
        view = client = None
        if label.startswith("on"):
            port = free_port()
            view = LiveView.start(site, LiveViewRequest("127.0.0.1", port, args.max_rate, True))
            client = _ClientProcess(f"ws://127.0.0.1:{port}", args.channels)
        wall, cpu, drain = _run(site, messages, view, pace, args.rate)
        served = dropped = ""
        note = None
        if view is not None:
            got = client.received()
            served = f"{view.served / (wall + drain):13,.0f}"
            dropped = f"{view.dropped:15d}"
            note = f"  (client received {got} of the {view.served} messages served)"
        feed = f"{'max' if pace is None else f'{pace:g}x'}, {label}"
        print(f"  {feed:<28} {wall:7.2f} {cpu:7.2f} {100 * cpu / wall:6.0f} "
              f"{samples / wall / 1e6:12.2f} {args.seconds / wall:12.1f} {drain:8.2f} "
              f"{served:>13} {dropped:>15}", flush=True)
        if note:
            print(note)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
