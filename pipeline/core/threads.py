"""BLAS threads of a bridgeid process, on request (``BRIDGEID_BLAS_THREADS``).

Why: identification is many small dense operations (dot products over a passage, small least
squares), which a multi-threaded OpenBLAS splits across threads that spin-wait for each other.
On the shared 2-core development machine a 20 000-sample dot product took a median 28 ms with
numpy's default OpenBLAS threads and 5 µs with one, and the passage latency fell from a median
51 ms to 12 ms with one thread (README, Figures). It is not the default because the thread
count changes how OpenBLAS splits a dot product, so the last bit of an identification: the
recorded results (recordings/demo-golden.mcap) were computed with the default threads and are
reproduced exactly only with them.
"""

from __future__ import annotations

import os

from pipeline.core.errors import ConfigError

ENV = "BRIDGEID_BLAS_THREADS"


def limit_blas_threads(n: int) -> None:
    """Limit the BLAS libraries loaded now (threadpoolctl) and those loaded later in this
    process or its children (OPENBLAS_NUM_THREADS) to ``n`` threads."""
    os.environ["OPENBLAS_NUM_THREADS"] = str(n)
    from threadpoolctl import threadpool_limits

    threadpool_limits(n, user_api="blas")


def blas_threads_from_env() -> int | None:
    """Apply ``BRIDGEID_BLAS_THREADS`` (a count ≥ 1) if set; returns it, or None if unset."""
    raw = os.environ.get(ENV, "").strip()
    if not raw:
        return None
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise ConfigError(f"environment variable {ENV}: expected a thread count >= 1, got {raw!r}")
    limit_blas_threads(n)
    return n
