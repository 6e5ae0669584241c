"""Read bridgeid MCAP logs: metadata, a streaming message iterator, per-channel sample arrays.

Decoding uses only :mod:`pipeline.core.wire` and :mod:`pipeline.core.wire_frame` (protobuf
``bridgeid.SampleBlock``, ``bridgeid.FrameBlock`` and JSON), chosen by the channel's message
encoding and schema name; nothing in a log is unpickled or executed. Messages of unknown
schemas are yielded with ``decoded=None``.

Memory: :meth:`LogFile.messages` streams chunk by chunk (:mod:`replay.chunks`, a few chunks at
a time; or through mcap's heap merge, the chunks that overlap in time at a time, when they
overlap), so it does not grow with the log. Only :func:`load_passage_arrays`, whose result is
the arrays, holds the samples.

A file without footer (writer killed) raises LogError pointing at :func:`replay.recover.recover`.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, NamedTuple, Self

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.reader import SeekingReader, make_reader
from mcap.records import Channel, Message, Schema
from mcap.summary import Summary

from pipeline.core.block import SampleBlock
from pipeline.core.errors import DataError, LogError
from pipeline.core.files import open_regular
from pipeline.core.text import shown
from pipeline.core.topics import TOPICS, parse_mcap_topic
from pipeline.service.recorder import CONFIG_ATTACHMENT, METADATA_NAME
from replay.chunks import chunk_messages, file_order

__all__ = [
    "ChannelSeries",
    "Gap",
    "LogFile",
    "LogMessage",
    "LogMetadata",
    "PassageArrays",
    "TopicInfo",
    "describe_contents",
    "foreign_topics",
    "load_passage_arrays",
    "open_log",
]


@dataclass(frozen=True)
class TopicInfo:
    """One MCAP channel of a log.

    Attributes
    ----------
    topic : str
        The MCAP topic, e.g. ``/raw/w:s4``.
    kind, channel : str
        The bridgeid kind and channel name the topic gives (``""`` for a foreign topic or one
        whose schema or encoding is not bridgeid's).
    schema_name, message_encoding : str
        As recorded.
    count : int
        Messages on the topic.
    """

    topic: str
    kind: str
    channel: str
    schema_name: str
    message_encoding: str
    count: int


@dataclass(frozen=True)
class LogMetadata:
    """What a log says about itself.

    Attributes
    ----------
    path : Path
        The log file.
    site, software_version, site_config_text : str
        Written by the recorder (``""`` if absent).
    topics : dict of str to TopicInfo
        Per topic.
    counts : dict of str to int
        Per topic, its messages.
    start_ns, end_ns : int
        The log-time range (receipt times), integer ns.
    message_count : int
        All messages.
    extra : dict of str to dict of str to str
        Every Metadata record, by name.
    """

    path: Path
    site: str
    software_version: str
    site_config_text: str
    topics: dict[str, TopicInfo]
    counts: dict[str, int]
    start_ns: int
    end_ns: int
    message_count: int
    extra: dict[str, dict[str, str]] = field(default_factory=dict)


class LogMessage(NamedTuple):
    """One message: topic, its kind and channel, log and publish time (ns), the bytes as recorded
    (the bytes that were on Zenoh), and the decoded object (SampleBlock, Event, dict or None)."""

    topic: str
    kind: str
    channel: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes
    decoded: Any


def _kind_of(channel: Channel, schema: Schema | None) -> tuple[str, str]:
    """(kind, channel name) of an MCAP channel when it is a bridgeid topic, else ("", "")."""
    try:
        kind, name = parse_mcap_topic(channel.topic)
    except DataError:
        return "", ""
    spec = TOPICS[kind]
    if (schema is None or schema.name != spec.schema_name
            or channel.message_encoding != spec.message_encoding):
        return "", ""
    return kind, name


#: What a damaged log can raise from inside the mcap reader: a bad length or offset (struct,
#: overflow, a read of terabytes), a chunk that does not decompress (zstd, lz4), a bad record.
READ_ERRORS = (McapError, ValueError, EOFError, OSError, struct.error, OverflowError, MemoryError,
               zstandard.ZstdError, RuntimeError)
CHUNK_OPCODE = 0x06
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, record length, start, end, size, crc


MAX_COMPRESSION_NAME = 64  # bytes; the names in use are "", "zstd", "lz4"


def check_chunks(f: IO[bytes], size: int, chunk_indexes: Iterable[Any]) -> str:
    """Why a chunk named by the summary cannot be read as it says.

    Reads each chunk's header (fixed part, compression name, data length: one short read) and
    checks the lengths against the index and the file: a damaged length would make the reader
    allocate it.

    Parameters
    ----------
    f : binary file
        The open log, seekable.
    size : int
        Its size, bytes.
    chunk_indexes : iterable of ChunkIndex
        The summary's chunk indexes.

    Returns
    -------
    str
        The first problem found, naming the chunk's byte offset, or ``""`` when every chunk
        can be read.
    """
    for ci in chunk_indexes:
        where = f"chunk at byte offset {ci.chunk_start_offset}"
        if ci.chunk_start_offset + ci.chunk_length > size:
            return f"{where}: its {ci.chunk_length} bytes run past the end of the file ({size})"
        f.seek(ci.chunk_start_offset)
        head = f.read(_CHUNK_HEAD.size + 4 + MAX_COMPRESSION_NAME + 8)
        if len(head) < _CHUNK_HEAD.size + 4:
            return f"{where}: cut short"
        opcode, rec_len, _, _, usize, _ = _CHUNK_HEAD.unpack_from(head)
        (clen,) = struct.unpack_from("<I", head, _CHUNK_HEAD.size)
        if opcode != CHUNK_OPCODE or rec_len + 9 != ci.chunk_length:
            return f"{where}: not the chunk record its index describes"
        if clen > MAX_COMPRESSION_NAME:
            return f"{where}: damaged header (compression name of {clen} bytes)"
        at = _CHUNK_HEAD.size + 4 + clen
        if len(head) < at + 8:
            return f"{where}: cut short"
        (data_len,) = struct.unpack_from("<Q", head, at)
        if data_len > rec_len or usize > 1 << 32:
            return (f"{where}: damaged lengths (data {data_len} bytes, uncompressed {usize}, "
                    f"in a record of {rec_len})")
    return ""


def foreign_topics(metadata: LogMetadata, kinds: Iterable[str]) -> list[str]:
    """Topics named as bridgeid topics whose schema or message encoding is not the one
    bridgeid writes: their messages would be skipped, so a re-identification from such a log
    would silently miss them.

    Parameters
    ----------
    metadata : LogMetadata
    kinds : iterable of str
        The bridgeid kinds to check (``"raw"``, ``"event"``, ...).

    Returns
    -------
    list of str
        One phrase per such topic, naming it, its schema and encoding, and what was expected.
    """
    out = []
    for info in metadata.topics.values():
        try:
            kind, _ = parse_mcap_topic(info.topic)
        except DataError:
            continue
        spec = TOPICS[kind]
        if kind in kinds and not info.kind:
            out.append(f"{info.topic!r} has schema {info.schema_name!r} and encoding "
                       f"{info.message_encoding!r} (bridgeid writes {spec.schema_name!r}, "
                       f"{spec.message_encoding!r})")
    return out


def describe_contents(metadata: LogMetadata, most: int = 4) -> str:
    """What a log holds, for a message refusing it.

    Parameters
    ----------
    metadata : LogMetadata
    most : int
        The number of topics to list (the busiest first).

    Returns
    -------
    str
        The message count and the first ``most`` topics with schema, encoding and count,
        names escaped (:func:`pipeline.core.text.shown`: another program wrote them).
    """
    infos = sorted(metadata.topics.values(), key=lambda i: (-i.count, i.topic))
    if not infos:
        return f"{metadata.message_count} messages and no channels"
    listed = ", ".join(f"{shown(repr(i.topic))} (schema {shown(repr(i.schema_name))}, "
                       f"encoding {shown(repr(i.message_encoding))}, {i.count} messages)"
                       for i in infos[:most])
    more = f" and {len(infos) - most} more" if len(infos) > most else ""
    return f"{metadata.message_count} messages on {len(infos)} topic(s): {listed}{more}"


class LogFile:
    """An open MCAP log (use :func:`open_log`). A context manager; iterate :meth:`messages`.

    Parameters
    ----------
    path : str or PathLike
        The log file (a regular file).

    Raises
    ------
    LogError
        Not a regular file, empty, without footer or summary (a log cut short: see
        :func:`replay.recover.recover`), or with a damaged chunk.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        # A FIFO, a device (a symlink to /dev/zero) or a directory is refused by name, before
        # the reader blocks on it or seeks through it.
        fd, size = open_regular(self.path, "an MCAP log", LogError)
        self._file: IO[bytes] = os.fdopen(fd, "rb")
        if size == 0:
            self._file.close()
            raise LogError(f"{self.path}: empty file (0 bytes), not an MCAP log")
        try:
            # Chunk CRCs are checked: a flipped bit in an uncompressed chunk would otherwise
            # reach the decoder (or, worse, decode into wrong samples).
            self._reader = make_reader(self._file, validate_crcs=True)
            assert isinstance(self._reader, SeekingReader)
            self.metadata = self._read_metadata()
        except READ_ERRORS as exc:
            self._file.close()
            raise LogError(f"{self.path} is not a complete MCAP log ({type(exc).__name__}: "
                           f"{exc}); a log cut short by a crash has no footer: rebuild it "
                           f"with replay.recover.recover()") from exc
        except BaseException:
            self._file.close()
            raise

    def _read_metadata(self) -> LogMetadata:
        summary = self._reader.get_summary()
        if summary is None or summary.statistics is None:
            raise LogError(f"{self.path}: MCAP log has no summary/statistics section")
        stats = summary.statistics
        problem = check_chunks(self._file, self.path.stat().st_size, summary.chunk_indexes)
        if problem:
            raise LogError(f"{self.path} is damaged: {problem}; `bridgeid recover` copies every "
                           f"intact chunk to a new log")
        topics: dict[str, TopicInfo] = {}
        counts: dict[str, int] = {}
        for cid, ch in summary.channels.items():
            schema = summary.schemas.get(ch.schema_id)
            kind, name = _kind_of(ch, schema)
            n = int(stats.channel_message_counts.get(cid, 0))
            counts[ch.topic] = counts.get(ch.topic, 0) + n
            topics[ch.topic] = TopicInfo(ch.topic, kind, name, schema.name if schema else "",
                                         ch.message_encoding, counts[ch.topic])
        extra = {m.name: dict(m.metadata) for m in self._reader.iter_metadata()}
        ours = extra.get(METADATA_NAME, {})
        config_text = ""
        for att in self._reader.iter_attachments():
            if att.name == CONFIG_ATTACHMENT:
                config_text = att.data.decode("utf-8", errors="replace")
        return LogMetadata(
            path=self.path, site=ours.get("site", ""),
            software_version=ours.get("software_version", ""), site_config_text=config_text,
            topics=topics, counts=counts, start_ns=int(stats.message_start_time),
            end_ns=int(stats.message_end_time), message_count=int(stats.message_count),
            extra=extra,
        )

    def messages(self, topics: Iterable[str] | None = None, *, kinds: Iterable[str] | None = None,
                 decode: bool = True) -> Iterator[LogMessage]:
        """The messages in log-time order, streamed.

        Parameters
        ----------
        topics : iterable of str, optional
            MCAP topics to read; default all.
        kinds : iterable of str, optional
            Bridgeid kinds to read (``"raw"``, ``"frame"``, ``"event"``, ...); with
            ``topics``, the topics of these kinds.
        decode : bool
            Decode bridgeid messages; False gives ``decoded=None`` (replay republishes the
            bytes untouched).

        Yields
        ------
        LogMessage

        Raises
        ------
        DataError
            A message that does not decode (naming the file, topic and log time in ns).
        LogError
            The log is damaged.
        """
        wanted = None if topics is None else list(topics)
        if kinds is not None:
            kind_set = set(kinds)
            by_kind = [t for t, info in self.metadata.topics.items() if info.kind in kind_set]
            wanted = by_kind if wanted is None else [t for t in wanted if t in by_kind]
        summary = self._reader.get_summary()
        assert summary is not None  # checked at open
        # per channel id: topic, kind, channel name, decoder (None: not decoded)
        known: dict[int, tuple[str, str, str, Any]] = {}
        try:
            for channel, message in self._ordered(summary, wanted):
                kc = known.get(channel.id)
                if kc is None:
                    kind, name = _kind_of(channel, summary.schemas.get(channel.schema_id))
                    kc = known[channel.id] = (channel.topic, kind, name,
                                              TOPICS[kind].decoder if decode and kind else None)
                topic, kind, name, decoder = kc
                decoded = None
                if decoder is not None:
                    try:
                        decoded = decoder(message.data)
                    except DataError as exc:
                        raise DataError(f"{self.path}: topic {topic!r} message at log time "
                                        f"{message.log_time} ns: {exc}") from exc
                yield LogMessage(topic, kind, name, message.log_time, message.publish_time,
                                 message.data, decoded)
        except READ_ERRORS as exc:
            raise LogError(f"{self.path}: cannot read messages ({type(exc).__name__}: {exc}); "
                           f"the log is damaged: `bridgeid recover` copies every intact chunk "
                           f"to a new log") from exc

    def _ordered(self, summary: Summary, topics: list[str] | None
                 ) -> Iterator[tuple[Channel, Message]]:
        """(channel, message) of ``topics`` (None: all) in log-time order: chunk by chunk in
        file order when that is log-time order (:mod:`replay.chunks`), else through mcap's
        heap merge."""
        wanted = None if topics is None else set(topics)
        ids = None if wanted is None else {
            cid for cid, ch in summary.channels.items() if ch.topic in wanted}
        chunks = file_order(summary.chunk_indexes, ids) if summary.chunk_indexes else None
        if chunks is None:
            for _, channel, message in self._reader.iter_messages(topics=topics,
                                                                  log_time_order=True):
                yield channel, message
            return
        channels = summary.channels
        for message in chunk_messages(self._file, chunks, ids, validate_crc=True):
            yield channels[message.channel_id], message

    def close(self) -> None:
        """Close the file (harmless when closed)."""
        self._file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_log(path: str | os.PathLike) -> LogFile:
    """Open an MCAP log.

    Parameters
    ----------
    path : str or PathLike

    Returns
    -------
    LogFile
        ``.metadata`` (LogMetadata) and ``.messages()`` (LogMessage iterator).

    Raises
    ------
    LogError
        As :class:`LogFile`.
    """
    return LogFile(path)


# --------------------------------------------------------------------------------------------
# Per-channel arrays for offline identification


@dataclass(frozen=True)
class Gap:
    """Missing samples of a channel between two blocks (``on_gap="mark"`` fills them with NaN).

    Attributes
    ----------
    channel : str
    after_seq, next_seq : int
        The block numbers around the gap.
    missing : int
        Samples missing (0 when only block numbers are missing but the times join up).
    start_ns : int
        Time of the first missing sample, integer ns.
    """

    channel: str
    after_seq: int
    next_seq: int
    missing: int
    start_ns: int


@dataclass(frozen=True)
class ChannelSeries:
    """Uniformly sampled values of one channel: ``t_k = start_ns*1e-9 + k / rate_hz`` s.

    Attributes
    ----------
    channel : str
    start_ns : int
        Time of ``values[0]``, integer ns.
    rate_hz : float
        Sample rate, Hz.
    values : numpy.ndarray
        float64, SI units; NaN where a gap was marked.
    units : str
        SI unit string.
    first_seq, last_seq : int
        The first and last block numbers.
    """

    channel: str
    start_ns: int
    rate_hz: float
    values: np.ndarray
    units: str
    first_seq: int
    last_seq: int

    def times(self) -> np.ndarray:
        """Sample times, s since the epoch (float64)."""
        return self.start_ns * 1e-9 + np.arange(self.values.shape[0]) / self.rate_hz


@dataclass(frozen=True)
class PassageArrays:
    """Channels of a log reassembled from blocks.

    Attributes
    ----------
    series : dict of str to ChannelSeries
        Each channel on its own grid.
    t : numpy.ndarray
        The common grid, s relative to ``start_ns``, over the interval all channels cover,
        when they share one rate and their starts differ by whole samples; otherwise empty
        (use ``series``).
    channels : dict of str to numpy.ndarray
        The values on ``t``; empty when ``t`` is.
    start_ns : int
        Time of ``t = 0``, integer ns (without a common grid: the first series' start).
    rate_hz : float
        The common rate, Hz (without one: the first series' rate).
    gaps : list of Gap
        Every gap found (only with ``on_gap="mark"``).
    """

    series: dict[str, ChannelSeries]
    t: np.ndarray
    channels: dict[str, np.ndarray]
    start_ns: int
    rate_hz: float
    gaps: list[Gap]


#: Longest gap between two blocks of a channel that :func:`load_passage_arrays` fills with NaN
#: (a day; a passage's record is minutes).
MAX_GAP_NS = 86_400 * 10**9


class _Assembler:
    def __init__(self, first: SampleBlock, where: str, on_gap: str) -> None:
        self.first = first
        self.where = where
        self.on_gap = on_gap
        self.parts: list[np.ndarray] = [first.values]
        self.n = first.n
        self.last = first
        self.gaps: list[Gap] = []

    def add(self, b: SampleBlock) -> None:
        last, ch = self.last, b.channel
        if b.rate_hz != self.first.rate_hz:
            raise DataError(f"{self.where}: channel {ch!r} block seq {b.seq}: rate changed from "
                            f"{self.first.rate_hz} Hz to {b.rate_hz} Hz")
        dt_ns = 1e9 / b.rate_hz
        # Position of this block on the channel's grid, in samples from the first block.
        pos = (b.start_ns - self.first.start_ns) / dt_ns
        k = round(pos)
        if abs(pos - k) > 0.25:
            raise DataError(f"{self.where}: channel {ch!r} block seq {b.seq} starts at "
                            f"{b.start_ns} ns, {pos - k:+.2f} samples off the grid of the "
                            f"previous blocks")
        missing = k - self.n
        if missing * dt_ns > MAX_GAP_NS:
            # Filling it with NaN would allocate it: a block time no stream of this log has.
            raise DataError(f"{self.where}: channel {ch!r} block seq {b.seq} starts at "
                            f"{b.start_ns} ns, {missing * dt_ns / 1e9:.3g} s after the previous "
                            f"block (seq {last.seq}); more than {MAX_GAP_NS / 1e9:g} s: a damaged "
                            "or foreign block time")
        if b.seq <= last.seq or missing < 0:
            raise DataError(f"{self.where}: channel {ch!r}: block seq {b.seq} at {b.start_ns} ns "
                            f"overlaps or repeats block seq {last.seq} (ends {last.end_ns} ns)")
        if b.seq != last.seq + 1 or missing > 0:
            gap = Gap(ch, last.seq, b.seq, missing,
                      self.first.start_ns + round(self.n * dt_ns))
            if self.on_gap == "error":
                raise DataError(f"{self.where}: channel {ch!r}: gap after block seq {last.seq}: "
                                f"next seq {b.seq}, {missing} samples missing from "
                                f"{gap.start_ns} ns")
            self.gaps.append(gap)
            if missing:
                self.parts.append(np.full(missing, np.nan))
                self.n += missing
        self.parts.append(b.values)
        self.n += b.n
        self.last = b

    def series(self) -> ChannelSeries:
        return ChannelSeries(self.first.channel, self.first.start_ns, self.first.rate_hz,
                             np.concatenate(self.parts), self.first.units, self.first.seq,
                             self.last.seq)


def load_passage_arrays(path: str | os.PathLike, channels: Iterable[str] | None = None, *,
                        on_gap: str = "error") -> PassageArrays:
    """Reassemble per-channel uniformly sampled arrays from the raw blocks of a log (and the
    rows of its device frames, each row a block of that channel).

    Blocks of a channel must follow each other: seq + 1 and start on the grid where the previous
    block ended (within a quarter sample). A gap raises DataError naming the channel, seq and
    time (``on_gap="error"``, default) or is filled with NaN and listed (``on_gap="mark"``);
    it is never silently bridged. Overlaps, repeats and rate changes always raise.

    Parameters
    ----------
    path : str or PathLike
        The MCAP log.
    channels : iterable of str, optional
        The channels to load; default all.
    on_gap : {"error", "mark"}

    Returns
    -------
    PassageArrays

    Raises
    ------
    DataError
        A gap (with ``on_gap="error"``), an overlap, repeat, rate change, a block off the
        grid or more than a day after the previous one, a requested channel without blocks,
        a log without raw blocks, or another ``on_gap``.
    LogError
        The log cannot be opened or read (:func:`open_log`).
    """
    if on_gap not in ("error", "mark"):
        raise DataError(f"on_gap must be 'error' or 'mark', got {on_gap!r}")
    wanted = None if channels is None else set(channels)
    asm: dict[str, _Assembler] = {}
    where = str(path)
    with open_log(path) as log:
        topics = [t for t, info in log.metadata.topics.items()
                  if info.kind == "frame"
                  or info.kind == "raw" and (wanted is None or info.channel in wanted)]
        for msg in log.messages(topics):
            blocks = msg.decoded.blocks() if msg.kind == "frame" else (msg.decoded,)
            for b in blocks:
                if wanted is not None and b.channel not in wanted:
                    continue
                a = asm.get(b.channel)
                if a is None:
                    asm[b.channel] = _Assembler(b, where, on_gap)
                else:
                    a.add(b)
        if wanted is not None and wanted - set(asm):
            raise DataError(f"{where}: no raw blocks of channel(s) {sorted(wanted - set(asm))}")
    if not asm:
        raise DataError(f"{where}: the log holds no raw sample blocks")
    series = {name: a.series() for name, a in sorted(asm.items())}
    gaps = [g for a in asm.values() for g in a.gaps]
    return _common_grid(series, gaps)


def _common_grid(series: dict[str, ChannelSeries], gaps: list[Gap]) -> PassageArrays:
    rates = {s.rate_hz for s in series.values()}
    first = next(iter(series.values()))
    empty = PassageArrays(series, np.empty(0), {}, first.start_ns, first.rate_hz, gaps)
    if len(rates) != 1:
        return empty
    rate = first.rate_hz
    dt_ns = 1e9 / rate
    start = max(s.start_ns for s in series.values())
    offsets: dict[str, int] = {}
    for name, s in series.items():
        pos = (start - s.start_ns) / dt_ns
        if abs(pos - round(pos)) > 0.25:
            return empty
        offsets[name] = round(pos)
    n = min(s.values.shape[0] - offsets[name] for name, s in series.items())
    if n <= 0:
        return empty
    chans = {name: s.values[offsets[name]:offsets[name] + n] for name, s in series.items()}
    return PassageArrays(series, np.arange(n) / rate, chans, start, rate, gaps)
