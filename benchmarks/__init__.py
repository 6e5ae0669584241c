"""Benchmarks that print figures (``make bench``). Not part of the installed product.

They run with the BLAS thread count every ``bridgeid`` command uses (one, unless
``BRIDGEID_BLAS_THREADS`` says otherwise: pipeline/core/threads.py), so their figures are the
product's.
"""

from pipeline.core.threads import configure_blas_threads

configure_blas_threads()
