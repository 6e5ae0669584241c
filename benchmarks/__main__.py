"""``python -m benchmarks [NAME ...]`` (``make bench``): run the named benchmarks, or all of them,
one after another in this process's interpreter, each printing its own figures.

Each benchmark is also a module of its own (``python -m benchmarks.bench_stream --help``) with
options for sizes and repeats; this runner uses their defaults.
"""

from __future__ import annotations

import importlib
import sys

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
}


def main(argv: list[str]) -> int:
    names = argv or list(BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        print(f"unknown benchmark(s) {', '.join(unknown)}; choose from {', '.join(BENCHMARKS)}",
              file=sys.stderr)
        return 2
    for name in names:
        print(f"== {name} ({BENCHMARKS[name]})", flush=True)
        module = importlib.import_module(BENCHMARKS[name])
        status = module.main([])
        if status:
            return status
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
