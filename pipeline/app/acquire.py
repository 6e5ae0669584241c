"""An acquisition process with the site's simulated devices:
``bridgeid acquire --config SITE --connect EP [--mode client] [--passages N] [--pace X]``.

It is the acquisition half of a multi-host deployment (acquisition node → Zenoh router →
pipeline host) with simulated devices: the site's ``sim_*`` devices are fed with
:func:`~pipeline.sim.streams.passage_series` (``--passages`` overrides ``[simulation].passages``,
``--pace`` the devices' pace, × real time) and everything they produce is published through
:class:`~acquire.service.AcquisitionService` on a session opened from explicit settings
(``--connect`` and/or ``--listen``, multicast scouting off). It also subscribes to ``…/result``,
so results identified on the pipeline host come back to this node.

Standard output, one line each (JSON after the tag):

- ``READY`` once a subscriber for the first raw channel matched (it waits ``--wait-subscriber``
  s for one, exit 3 if none);
- ``RESULT {...}`` for every result received;
- ``PUBLISHED {"blocks", "last_seq", "samples", "events"}`` once the simulated signals are
  exhausted and the devices are stopped (partial blocks flushed);
- ``SUMMARY {...}`` at exit, after ``--results`` results arrived (default: ``--passages``) or
  ``--timeout`` s.

Exit status 0 when the expected results arrived, 1 otherwise, 2 on a configuration error.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from dataclasses import replace

from acquire.service import AcquisitionService
from pipeline.core.site.config import load_site
from pipeline.core.transport import Subscriber, open_session, parse_zenoh
from pipeline.sim.streams import passage_series


def _expected_samples(service: AcquisitionService, signals: dict) -> dict[str, int]:
    """Samples per sample channel that full blocks will have carried once a device is done."""
    out = {}
    for spec in service.specs:
        for ch in spec.channels:
            if not ch.is_event and ch.name in signals:
                n = len(signals[ch.name])
                out[ch.name] = (n // spec.block_size) * spec.block_size
    return out


def _sources_done(service: AcquisitionService) -> bool:
    """True when every simulated device has sent all its data (serial sensor or CAN node)."""
    for ad in service.adapters:
        src = getattr(ad, "sensor", None) or getattr(ad, "node", None)
        if src is None or not src.done.is_set():
            return False
    return True


def acquire(args: argparse.Namespace, stop: threading.Event) -> int:
    site = load_site(args.config)
    opts = site.simulation
    if args.passages is not None:
        opts = replace(opts, passages=args.passages)
    series = passage_series(site, opts)
    specs = list(site.devices)
    if args.pace is not None:
        specs = [replace(s, pace=args.pace) if s.kind.startswith("sim_") else s for s in specs]
    settings = parse_zenoh({"mode": args.mode, "listen": args.listen or [],
                            "connect": args.connect or []}, "bridgeid acquire command line")
    want = args.results if args.results is not None else opts.passages
    results: list[dict] = []
    got_all = threading.Event()

    def on_result(msg) -> None:
        results.append(msg.decoded)
        print("RESULT " + json.dumps(msg.decoded), flush=True)
        if len(results) >= want:
            got_all.set()

    session = open_session(settings)
    summary: dict = {}
    try:
        sub = Subscriber(session, site.name, kinds={"result"}, callback=on_result)
        acq = AcquisitionService(site, session, signals=series.signals, specs=specs)
        stopped = False
        try:
            first = acq.specs[0].channels[0].name
            if not acq.publisher.wait_for_subscribers("raw", first, timeout=args.wait_subscriber):
                print(f"pipeline.app.acquire: no subscriber for {first} via {settings}",
                      file=sys.stderr, flush=True)
                return 3
            print("READY", flush=True)
            t0 = time.monotonic()
            deadline = t0 + args.timeout
            acq.start()
            expected = _expected_samples(acq, series.signals)
            # Wait for the devices to finish: they stop by themselves when the simulated signals
            # are exhausted; the adapters then still read what is in the pty / on the bus.
            last_progress, last_total = time.monotonic(), -1
            while not stop.is_set() and time.monotonic() < deadline:
                c = acq.counters.samples
                if _sources_done(acq) and all(c.get(ch, 0) >= n for ch, n in expected.items()):
                    break
                total = sum(c.values())
                if total != last_total:
                    last_progress, last_total = time.monotonic(), total
                elif _sources_done(acq) and time.monotonic() - last_progress > 5.0:
                    break  # nothing more will come (e.g. rejected samples shortened a block)
                stop.wait(0.05)
            acq.stop()
            stopped = True
            c = acq.counters
            print("PUBLISHED " + json.dumps({"blocks": c.blocks, "last_seq": c.last_seq,
                                             "samples": c.samples, "events": c.events,
                                             "seconds": time.monotonic() - t0}), flush=True)
            while not stop.is_set() and not got_all.is_set() and time.monotonic() < deadline:
                got_all.wait(0.1)
            summary = {"results": len(results), "expected_results": want,
                       "node": {"items": acq.node.stats.items,
                                "sink_errors": acq.node.stats.sink_errors,
                                "faults": acq.node.stats.faults}}
        finally:
            if not stopped:
                acq.stop()
            sub.close()
    finally:
        session.close()
    print("SUMMARY " + json.dumps(summary), flush=True)
    return 0 if len(results) >= want else 1


def run(args) -> int:
    from pipeline.app.supervise import StopSignals

    # SIGTERM/SIGINT stop the devices and close the session; then one line, 128 + signal.
    with StopSignals() as signals:
        rc = acquire(args, signals.event)
    return signals.exit_status("acquire", None) or rc
