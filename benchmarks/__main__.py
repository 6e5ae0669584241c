"""``python -m benchmarks [NAME ...]`` (``make bench``): run the named benchmarks, or all of them,
one after another in this process's interpreter, each printing its own figures, and write what
they printed to ``benchmarks/RESULTS.md`` (``benchmarks/results.py``).

Each benchmark is also a module of its own (``python -m benchmarks.bench_stream --help``) with
options for sizes and repeats; this runner uses their defaults. A benchmark that fails (an
exception, a non-zero status) has that recorded in its section, and the runner goes on with the
next; its exit status is then 1. ``RESULTS.md`` is rewritten after each benchmark, so an
interrupted run keeps the sections it finished.
"""

from __future__ import annotations

import importlib
import sys
import time
import traceback

from benchmarks import results

#: name -> module; the order puts the short ones first.
BENCHMARKS = {
    "core": "benchmarks.bench_core",
    "stream": "benchmarks.bench_stream",
    "acquire": "benchmarks.bench_acquire",
    "loop": "benchmarks.bench_loop",
    "series": "benchmarks.bench_series",
    "io": "benchmarks.bench_io",
    "e2e": "benchmarks.bench_e2e",
    "view": "benchmarks.bench_view",
    "demo_coverage": "benchmarks.bench_demo_coverage",
    "loop_table": "benchmarks.loop_table",
}


def run_one(name: str) -> results.Run:
    module_name = BENCHMARKS[name]
    started, load, machine = results._now(), results.describe_load(), results.machine()
    print(f"== {name} ({module_name})", flush=True)
    t0 = time.perf_counter()
    with results.CapturedStdout() as captured:
        try:
            module = importlib.import_module(module_name)
            code = module.main([])
            status = "ok" if not code else f"exit status {code}"
        except KeyboardInterrupt:
            raise
        except SystemExit as exc:
            status = "ok" if exc.code in (None, 0) else f"exit status {exc.code}"
        except BaseException as exc:  # noqa: BLE001 - recorded in its section, then the next
            print(traceback.format_exc(), end="", flush=True)
            status = f"failed: {type(exc).__name__}: {exc}".splitlines()[0]
        sys.stdout.flush()
    return results.Run(name, module_name, started, time.perf_counter() - t0, status,
                       captured.text, machine, load, results.describe_load())


def main(argv: list[str]) -> int:
    names = argv or list(BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        print(f"unknown benchmark(s) {', '.join(unknown)}; choose from {', '.join(BENCHMARKS)}",
              file=sys.stderr)
        return 2
    failed = []
    for name in names:
        run = run_one(name)
        if run.status != "ok":
            failed.append(name)
            print(f"benchmarks: {name}: {run.status}", file=sys.stderr)
        results.write(results.RESULTS, list(BENCHMARKS), {name: results.section(run)})
    print(f"benchmarks: wrote {results.RESULTS}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
