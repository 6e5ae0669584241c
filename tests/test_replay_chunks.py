"""Reading a log chunk by chunk in file order (replay/chunks.py) gives what mcap's heap merge
in log-time order gives, message for message: for logs whose chunks follow each other in time
(read in file order, messages out of order inside a chunk sorted), and for logs whose chunks
overlap in time (left to mcap's heap). Stopping early leaves no reader thread behind."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from pipeline.core import wire
from pipeline.core.block import SampleBlock
from pipeline.core.topics import TOPICS, mcap_topic
from replay.chunks import file_order
from replay.reader import open_log

RATE = 1000.0


def _write(path: Path, log_times: list[int], chunk_size: int) -> None:
    """A log of one-sample blocks on three channels, message k logged at ``log_times[k]``."""
    spec = TOPICS["raw"]
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema(spec.schema_name, spec.schema_encoding, spec.schema_data)
        cids = [w.register_channel(mcap_topic("raw", f"w:s{i}"), spec.message_encoding, sid)
                for i in range(3)]
        for k, t in enumerate(log_times):
            b = SampleBlock(f"w:s{k % 3}", t, RATE, np.array([float(k)]), k // 3)
            w.add_message(cids[k % 3], t, wire.encode_block(b), t, sequence=k)
        w.finish()


def _heap_order(path: Path, topics=None) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.data) for _, c, m in
                make_reader(f).iter_messages(topics=topics, log_time_order=True)]


def _ours(path: Path, topics=None) -> list[tuple[str, int, bytes]]:
    with open_log(path) as log:
        return [(m.topic, m.log_time_ns, m.data) for m in log.messages(topics)]


def _chunks_in_file_order(path: Path) -> bool:
    with open(path, "rb") as f:
        return file_order(make_reader(f).get_summary().chunk_indexes, None) is not None


T0 = 1_700_000_000_000_000_000


@pytest.mark.parametrize("layout", ["in order", "ties", "shuffled in chunks", "overlapping"])
def test_messages_come_in_the_order_of_mcaps_heap(tmp_path, layout: str) -> None:
    rng = np.random.default_rng(4)
    n = 600
    times = [T0 + k * 1000 for k in range(n)]
    if layout == "ties":
        times = [T0 + (k // 7) * 1000 for k in range(n)]  # runs of equal log times, across chunks
    path = tmp_path / "log.mcap"
    if layout == "shuffled in chunks":
        # out of order within each chunk only: find where the chunks break when in order,
        # then shuffle each chunk's times (the messages keep their sizes, so the chunks too)
        _write(path, times, chunk_size=2048)
        with open(path, "rb") as f:
            spans = [(ci.message_start_time, ci.message_end_time)
                     for ci in make_reader(f).get_summary().chunk_indexes]
        for lo, hi in spans:
            k = [i for i, t in enumerate(times) if lo <= t <= hi]
            times[k[0]:k[-1] + 1] = rng.permutation(times[k[0]:k[-1] + 1]).tolist()
        assert len(spans) > 10
    if layout == "overlapping":
        times = rng.permutation(times).tolist()  # every chunk spans most of the log
    _write(path, times, chunk_size=2048)
    assert _chunks_in_file_order(path) == (layout != "overlapping")
    assert _ours(path) == _heap_order(path)
    one = [mcap_topic("raw", "w:s1")]
    assert _ours(path, one) == _heap_order(path, one)
    assert len(_ours(path)) == n


def test_stopping_early_leaves_no_reader_thread(tmp_path) -> None:
    path = tmp_path / "log.mcap"
    _write(path, [T0 + k * 1000 for k in range(3000)], chunk_size=1024)
    before = set(threading.enumerate())
    with open_log(path) as log:
        it = log.messages()
        first = [next(it) for _ in range(10)]
        assert [m.log_time_ns for m in first] == [T0 + k * 1000 for k in range(10)]
        it.close()
    assert set(threading.enumerate()) == before
