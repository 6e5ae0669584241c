"""BLAS threads of a bridgeid process: one by default, ``BRIDGEID_BLAS_THREADS`` to change it.

Why one: identification is many small dense operations (dot products over a passage, small
least squares), which a multi-threaded OpenBLAS splits across threads that spin-wait for each
other. On the shared 2-core development machine a 20 000-sample dot product took a median 28 ms
with numpy's default OpenBLAS threads and 5 µs with one, and the passage latency fell from a
median 37 ms to 9 ms with one thread (README, Figures). The streaming product already runs its
stages in separate processes and threads, so a second BLAS thread buys nothing there.

Why it matters for reproduction: the thread count changes how OpenBLAS splits a dot product and
so the last bit of an identification (6.6e-16 relative between one and two threads). With
numpy's default — one thread per core — a log recorded on a 4-core laptop would not reproduce
bit for bit on a 2-core office machine; with one thread everywhere it does (on the same CPU
family: OpenBLAS also picks its kernels by CPU). ``recordings/demo-golden.mcap`` was recorded
with one thread, and the test suite runs with one (tests/conftest.py).
"""

from __future__ import annotations

import os

from pipeline.core.errors import ConfigError

ENV = "BRIDGEID_BLAS_THREADS"
DEFAULT_THREADS = 1


def limit_blas_threads(n: int) -> None:
    """Limit the BLAS libraries loaded now (threadpoolctl) and those loaded later in this
    process or its children (OPENBLAS_NUM_THREADS) to ``n`` threads."""
    os.environ["OPENBLAS_NUM_THREADS"] = str(n)
    from threadpoolctl import threadpool_limits

    threadpool_limits(n, user_api="blas")


def configure_blas_threads() -> int:
    """Apply ``BRIDGEID_BLAS_THREADS`` (a count ≥ 1), or :data:`DEFAULT_THREADS` when unset;
    returns the count applied. Every ``bridgeid`` command calls it first."""
    raw = os.environ.get(ENV, "").strip()
    if not raw:
        n = DEFAULT_THREADS
    else:
        try:
            n = int(raw)
        except ValueError:
            n = 0
        if n < 1:
            raise ConfigError(
                f"environment variable {ENV}: expected a thread count >= 1, got {raw!r}")
    limit_blas_threads(n)
    return n
