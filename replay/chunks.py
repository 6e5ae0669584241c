"""A log's messages chunk by chunk in file order, the next chunks read and decompressed ahead.

Why not ``SeekingReader.iter_messages(log_time_order=True)`` for every log: it merges every
message through a heap of Python objects, two or three comparisons per message, which is a
quarter of the reader's time on a log of one message per channel and second. A log whose
chunks follow each other in time (none starts before an earlier one ends, the chunk indexes say)
is in log-time order already when read chunk by chunk, once each chunk's messages are in order:
what :class:`~pipeline.service.recorder.McapRecorder` writes, whose one writer thread stamps
the log times. Within a chunk, messages out of order are sorted by log time, ties kept in file
order, which is the order the heap gives (it breaks ties by chunk offset, then position in the
chunk). Logs whose chunks overlap in time are left to mcap's heap (:func:`file_order` says
None).

The chunks ahead are read, decompressed and CRC-checked on one worker thread, through mcap's
own ``Chunk.read`` and ``breakup_chunk``: zstandard's decompression and ``zlib.crc32`` release
the GIL, so that work overlaps the consumer's. At most :data:`CHUNKS_AHEAD` chunks are held,
so memory does not grow with the log.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Collection, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from itertools import pairwise
from typing import IO

from mcap.data_stream import ReadDataStream
from mcap.records import Chunk, ChunkIndex, Message
from mcap.stream_reader import breakup_chunk

__all__ = ["CHUNKS_AHEAD", "chunk_messages", "file_order"]

#: Chunks read and decompressed ahead of the one being consumed (the recorder's are 1 MiB).
CHUNKS_AHEAD = 2
_CHUNK_BODY = 1 + 8  # a chunk record's opcode and length, before the fields Chunk.read reads


def file_order(chunk_indexes: Collection[ChunkIndex],
               channel_ids: Collection[int] | None) -> list[ChunkIndex] | None:
    """The chunks that may hold messages of ``channel_ids`` (None: all), in file order, when
    no chunk starts before an earlier one ends (then file order is log-time order); else None.

    A chunk without message indexes may hold any channel and is kept."""
    chunks = sorted((ci for ci in chunk_indexes
                     if channel_ids is None or not ci.message_index_offsets
                     or any(c in ci.message_index_offsets for c in channel_ids)),
                    key=lambda ci: ci.chunk_start_offset)
    end = None
    for ci in chunks:
        if end is not None and ci.message_start_time < end:
            return None
        end = ci.message_end_time if end is None else max(end, ci.message_end_time)
    return chunks


def _load(f: IO[bytes], ci: ChunkIndex, channel_ids: Collection[int] | None,
          validate_crc: bool) -> list[Message]:
    """The messages of one chunk (of ``channel_ids``), in log-time order, ties in file order."""
    f.seek(ci.chunk_start_offset + _CHUNK_BODY)
    chunk = Chunk.read(ReadDataStream(f))
    out = [r for r in breakup_chunk(chunk, validate_crc=validate_crc)
           if isinstance(r, Message) and (channel_ids is None or r.channel_id in channel_ids)]
    if any(a.log_time > b.log_time for a, b in pairwise(out)):
        out.sort(key=lambda m: m.log_time)  # stable: ties stay in file order
    return out


def chunk_messages(f: IO[bytes], chunks: list[ChunkIndex],
                   channel_ids: Collection[int] | None, *,
                   validate_crc: bool = True) -> Iterator[Message]:
    """The messages of ``chunks`` (from :func:`file_order`), in order, chunk after chunk.

    ``f`` is read only by the worker thread while this runs. An error reading a chunk is raised
    here, when its messages are reached; closing the iterator early stops the worker."""
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mcap-chunks")
    ahead: deque[Future[list[Message]]] = deque()
    try:
        for ci in chunks:
            ahead.append(pool.submit(_load, f, ci, channel_ids, validate_crc))
            if len(ahead) > CHUNKS_AHEAD:
                yield from ahead.popleft().result()
        while ahead:
            yield from ahead.popleft().result()
    finally:
        for fut in ahead:
            fut.cancel()
        pool.shutdown(wait=True)
