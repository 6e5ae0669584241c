"""The BLAS thread count of a fresh bridgeid process: one unless BRIDGEID_BLAS_THREADS says."""

from __future__ import annotations

import os
import subprocess
import sys

SCRIPT = """
import numpy
from threadpoolctl import threadpool_info
from pipeline.core.threads import configure_blas_threads
try:
    got = configure_blas_threads()
except Exception as exc:
    print(type(exc).__name__, exc)
    raise SystemExit(0)
import scipy.linalg  # an OpenBLAS loaded afterwards reads OPENBLAS_NUM_THREADS
print(got, sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}))
"""


def run(value: str | None) -> str:
    env = {k: v for k, v in os.environ.items()
           if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "BRIDGEID_BLAS_THREADS")}
    if value is not None:
        env["BRIDGEID_BLAS_THREADS"] = value
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True,
                         text=True, timeout=60, check=True)
    return out.stdout.strip()


def test_blas_threads_one_by_default_and_on_request():
    assert run(None) == "1 [1]"
    assert run("1") == "1 [1]"
    assert run("2") == "2 [2]"
    assert run("zero") == ("ConfigError environment variable BRIDGEID_BLAS_THREADS: expected a "
                           "thread count >= 1, got 'zero'")
