"""The live pipeline's diagnosis thread stops within its bounded wait (pipeline/stream/
diagnosis_worker.py): queued jobs and a job still running are reported skipped, and a result
that comes after the stop is never published (its log is closed)."""

from __future__ import annotations

import threading

from pipeline.stream.diagnosis_worker import DiagnosisWorker


def _worker(release: threading.Event, started: threading.Event, finished: threading.Event):
    published: list = []

    def run(job):
        started.set()
        release.wait(30)  # the "diagnosis": held until the test lets it go
        finished.set()
        return ("done", job)

    w = DiagnosisWorker(run, published.append, lambda job, why: ("skipped", job, why))
    return w, published


def test_a_running_diagnosis_is_skipped_and_its_late_result_discarded():
    release, started, finished = threading.Event(), threading.Event(), threading.Event()
    w, published = _worker(release, started, finished)
    w.submit(1)
    w.submit(2)
    assert started.wait(10)
    w.close(wait_s=0.05)  # job 1 is still running: the stop does not wait for it
    assert [p[:2] for p in published] == [("skipped", 2), ("skipped", 1)]
    assert "while the loop was being closed" in published[1][2]
    release.set()
    assert finished.wait(10)
    w.close()  # idempotent
    assert len(published) == 2, published  # job 1's result came too late: discarded


def test_a_diagnosis_that_finishes_within_the_wait_is_published():
    release, started, finished = threading.Event(), threading.Event(), threading.Event()
    w, published = _worker(release, started, finished)
    release.set()
    w.submit(7)
    assert finished.wait(10)
    w.close(wait_s=10.0)
    assert published == [("done", 7)]
    assert w.pending == 0
