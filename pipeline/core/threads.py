"""One BLAS thread per streaming process.

Why: identification is many small dense operations (dot products over a passage, small least
squares), which a multi-threaded OpenBLAS splits across threads that spin-wait for each other.
On a shared 2-core machine a 20 000-sample dot product took a median 28 ms with numpy's default
OpenBLAS threads and 5 µs with one (measured, see the README's figures): that was most of the
pipeline's passage latency. The pipeline processes run beside acquisition, so one thread each.
"""

from __future__ import annotations

import os

_USER_SETTINGS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def single_blas_thread() -> bool:
    """Limit the BLAS libraries loaded now (threadpoolctl) and those loaded later in this
    process or its children (OPENBLAS_NUM_THREADS) to one thread, unless the user set a thread
    count in the environment. Returns whether it changed anything."""
    if any(name in os.environ for name in _USER_SETTINGS):
        return False
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    from threadpoolctl import threadpool_limits

    threadpool_limits(1, user_api="blas")
    return True
