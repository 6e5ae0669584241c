"""Run a test file (or any pytest selection) N times in a row and print failures per test.

Use it before relying on a timing-sensitive test::

    .venv/bin/python tests/repeat.py 50 tests/test_transport.py
    .venv/bin/python tests/repeat.py 20 "tests/test_transport.py::test_history_settings"
    .venv/bin/python tests/repeat.py 5 tests/test_transport.py --load 2  # 2 busy processes beside

Each run is a fresh ``python -m pytest`` process (as in CI: no state survives between runs) with
a JUnit XML report, read back for the outcome of every test. ``--load K`` starts K busy-looping
processes beside the runs (a crude stand-in for a suite running in parallel) and stops them at
the end. Exit status: 0 when no run failed, 1 otherwise.
"""

from __future__ import annotations

import argparse
import collections
import os
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET

_BUSY = "while True: pass"


def _outcomes(xml_path: str) -> dict[str, str]:
    """test id -> 'passed' | 'failed' | 'error' | 'skipped' from a JUnit XML report."""
    out: dict[str, str] = {}
    for case in ET.parse(xml_path).getroot().iter("testcase"):
        name = f"{case.get('classname', '')}::{case.get('name', '')}"
        state = "passed"
        for child in case:
            if child.tag in ("failure", "error", "skipped"):
                state = {"failure": "failed"}.get(child.tag, child.tag)
        out[name] = state
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("n", type=int, help="how many runs")
    ap.add_argument("selection", nargs="+", help="pytest selection (files, node ids, -k ...)")
    ap.add_argument("--load", type=int, default=0, help="busy processes beside the runs")
    args = ap.parse_args(argv)
    if args.n < 1:
        ap.error("n must be at least 1")
    hogs = [subprocess.Popen([sys.executable, "-c", _BUSY]) for _ in range(args.load)]
    failures: collections.Counter[str] = collections.Counter()
    seen: set[str] = set()
    failed_runs = 0
    t0 = time.monotonic()
    try:
        with tempfile.TemporaryDirectory(prefix="bridgeid-repeat-") as tmp:
            for run in range(1, args.n + 1):
                xml = os.path.join(tmp, f"run{run}.xml")
                t = time.monotonic()
                proc = subprocess.run(
                    [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                     f"--junitxml={xml}", *args.selection],
                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, check=False)
                outcomes = _outcomes(xml) if os.path.exists(xml) else {}
                seen.update(outcomes)
                bad = sorted(k for k, v in outcomes.items() if v in ("failed", "error"))
                failures.update(bad)
                if proc.returncode not in (0, 5) or bad:
                    failed_runs += 1
                    tail = "\n".join(proc.stdout.splitlines()[-15:])
                    print(f"run {run}: FAILED ({time.monotonic() - t:.1f} s): {bad}\n{tail}",
                          flush=True)
                else:
                    print(f"run {run}: ok, {len(outcomes)} tests ({time.monotonic() - t:.1f} s)",
                          flush=True)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    print(f"\n{args.n} runs of {' '.join(args.selection)} in {time.monotonic() - t0:.0f} s, "
          f"load {args.load}: {failed_runs} failed run(s); {len(seen)} tests")
    for name in sorted(seen):
        if failures[name]:
            print(f"  {failures[name]:4d} / {args.n} failed  {name}")
    if not failures:
        print("  no test failed")
    return 1 if failed_runs else 0


if __name__ == "__main__":
    sys.exit(main())
