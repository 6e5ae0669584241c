"""single_blas_thread: one BLAS thread in a fresh process, the user's setting respected."""

from __future__ import annotations

import os
import subprocess
import sys

SCRIPT = """
import numpy
from threadpoolctl import threadpool_info
from pipeline.core.threads import single_blas_thread
changed = single_blas_thread()
import scipy.linalg  # an OpenBLAS loaded afterwards reads OPENBLAS_NUM_THREADS
print(changed, sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}))
"""


def run(env_extra: dict[str, str]) -> str:
    env = {k: v for k, v in os.environ.items()
           if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    env.update(env_extra)
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True,
                         text=True, timeout=60, check=True)
    return out.stdout.strip()


def test_one_blas_thread_unless_the_user_chose():
    assert run({}) == "True [1]"
    assert run({"OPENBLAS_NUM_THREADS": "2"}).startswith("False")
