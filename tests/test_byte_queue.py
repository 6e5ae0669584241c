"""The queues between Zenoh, the pipeline and its MCAP writer: bounded in items and bytes
(pipeline/core/byte_queue.py); the writer thread (pipeline/service/log_writer.py) writes what is
put, in order, and a write that fails is raised to the thread that puts."""

from __future__ import annotations

import io
import queue
import threading
from pathlib import Path

import numpy as np
import pytest

from pipeline.core import wire
from pipeline.core.block import SampleBlock
from pipeline.core.byte_queue import ByteBoundedQueue
from pipeline.core.errors import LogError
from pipeline.service.log_writer import LogWriter
from pipeline.service.recorder import LoggingSettings, McapRecorder
from replay.reader import open_log
from tests.support.full_disk import FullAfter


def test_byte_bound_items_bound_fifo_and_a_big_item_alone() -> None:
    q = ByteBoundedQueue(maxsize=3, max_bytes=100)
    q.put("a", 60)
    with pytest.raises(queue.Full):
        q.put("b", 50, timeout=0)  # 110 bytes > 100
    q.put("c", 40)
    assert q.queued_bytes == 100 and q.qsize() == 2
    assert q.get() == "a" and q.get() == "c"
    q.put("big", 1000)  # larger than the bound: taken when the queue is empty
    with pytest.raises(queue.Full):
        q.put("d", 1, timeout=0)
    assert q.get() == "big"
    for x in "xyz":
        q.put(x, 0)
    with pytest.raises(queue.Full):
        q.put("w", 0, timeout=0)  # the item bound
    assert [q.get() for _ in range(3)] == list("xyz")
    with pytest.raises(queue.Empty):
        q.get(timeout=0)


def test_a_waiting_put_proceeds_when_room_is_made() -> None:
    q = ByteBoundedQueue(maxsize=10, max_bytes=10)
    q.put("a", 10)
    done = threading.Event()

    def producer() -> None:
        q.put("b", 5)  # waits for the get below
        done.set()

    t = threading.Thread(target=producer)
    t.start()
    assert not done.wait(0.05)  # (a bounded wait proving it is blocked, not a synchronisation)
    assert q.get() == "a"
    t.join(5)
    assert done.is_set() and q.get() == "b"


def _blocks(n: int):
    rng = np.random.default_rng(0)
    return [SampleBlock("w:s4", i * 10**8, 1000.0, rng.standard_normal(100), i, "m")
            for i in range(n)]


def test_writer_thread_logs_everything_in_order(tmp_path: Path) -> None:
    settings = LoggingSettings(flush_interval_s=0.0, fsync=False)
    rec = McapRecorder(tmp_path, "a9", '[site]\nname = "a9"\n', "t", settings)
    lw = LogWriter(rec, maxsize=4, max_bytes=2000)  # small: the puts wait on the writer
    blocks = _blocks(300)
    for i, b in enumerate(blocks):
        lw.put("raw", wire.encode_block(b), channel=b.channel, publish_time_ns=b.start_ns,
               log_time_ns=10**9 + i, sequence=b.seq)
    lw.wait()
    assert lw.written == 300 and lw.pending == 0
    lw.close()
    lw.close()
    rec.close()
    with open_log(rec.files[0]) as log:
        got = [(m.log_time_ns, m.decoded.seq) for m in log.messages(kinds=("raw",))]
    assert got == [(10**9 + i, i) for i in range(300)]


def test_a_failed_write_is_raised_to_the_thread_that_puts(tmp_path: Path) -> None:
    settings = LoggingSettings(flush_interval_s=0.0, chunk_size=4096, fsync=False)
    rec = McapRecorder(tmp_path, "a9", "", "t", settings,
                       opener=lambda p: io.BufferedWriter(FullAfter(p, 60_000)))
    lw = LogWriter(rec)
    with pytest.raises(LogError, match="disk full"):
        for b in _blocks(5000):
            lw.put("raw", wire.encode_block(b), channel=b.channel,
                   publish_time_ns=b.start_ns, sequence=b.seq)
        lw.wait()
    lw.close()
    rec.close()
