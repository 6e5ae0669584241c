"""Benchmark: ``bridgeid series`` on a simulated campaign, serially, on a local process pool and
on a Dask cluster (all on this machine, loopback only).

``python -m benchmarks.bench_series [--passages N] [--dir DIR] [--no-diagnose]`` writes a
campaign (tests/support/campaign.py: a 24 m span, three sensors, two axle detectors, 100 Hz,
speeds 10–18 m/s, EI following a daily temperature cycle with α = −0.4 %/°C) into DIR (default:
a temporary folder, removed), then times the command with ``--workers 1``, ``--workers 2`` and
``--scheduler`` on a ``distributed.LocalCluster`` of two worker processes, and prints the
series each found. Keep DIR to run ``bridgeid series DIR/passages.csv --config DIR/site.toml``
yourself.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

from pipeline.app.cli import main as cli
from tests.support.campaign import write_campaign
from tests.support.scenarios import EI_TRUE

ALPHA = -0.004


def _run(args: list[str]) -> tuple[float, dict]:
    out = Path(args[args.index("--json") + 1])
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        status = cli(args)
    if status:
        raise SystemExit(f"bridgeid {' '.join(args)}: exit {status}")
    return time.perf_counter() - t0, json.loads(out.read_text())


def _line(label: str, seconds: float, js: dict, n: int) -> str:
    c = js["series"]["combined"]
    slope = c["params"]["slope"] / EI_TRUE
    return (f"{label:<28} {seconds:7.1f} s  {seconds / n:5.2f} s/passage  failed "
            f"{js['series']['n_failed']}  slope {slope:+.4%}/°C ± "
            f"{c['params_std']['slope'] / EI_TRUE:.4%} (true {ALPHA:+.4%})  scatter "
            f"{c['scatter_raw']:.3%} → {c['scatter_corrected']:.3%}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_series", description=__doc__)
    ap.add_argument("--passages", type=int, default=24)
    ap.add_argument("--dir", help="write the campaign here and keep it")
    ap.add_argument("--no-diagnose", action="store_true", help="identification only")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(a.dir or tmp)
        t0 = time.perf_counter()
        site, manifest, _ = write_campaign(d, a.passages, alpha=ALPHA)
        print(f"campaign: {a.passages} passages written to {d} in "
              f"{time.perf_counter() - t0:.1f} s")
        base = ["series", str(manifest), "--config", str(site), "--json", str(d / "out.json")]
        if a.no_diagnose:
            base.append("--no-diagnose")
        for workers in (1, 2):
            s, js = _run(base + ["--workers", str(workers)])
            print(_line(f"--workers {workers}", s, js, a.passages), flush=True)
        from distributed import LocalCluster

        with LocalCluster(n_workers=2, threads_per_worker=1, host="127.0.0.1",
                          dashboard_address=None) as cluster:
            s, js = _run(base + ["--scheduler", cluster.scheduler_address])
        print(_line("--scheduler (2 processes)", s, js, a.passages))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
