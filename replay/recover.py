"""Rebuild a readable MCAP file from a log cut short (writer killed: no summary, no footer).

Every complete record is copied: schemas, channels, messages (with their original log/publish
times and sequence), metadata and attachments; the truncated tail (typically the chunk being
written, and Python's unflushed buffer) is lost and reported. Uses the mcap stream reader, which
reads records front to back and stops at the cut with ``EndOfFile``.

CLI: ``bridgeid recover BROKEN.mcap FIXED.mcap``.
"""

from __future__ import annotations

import io
import mmap
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import EndOfFile, McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from pipeline.core.errors import LogError

__all__ = ["RecoverReport", "exit_status", "recover"]

CHUNK_OPCODE = 0x06


@dataclass(frozen=True)
class RecoverReport:
    """messages: copied; channels: MCAP channels (topics) copied; bytes_lost: bytes of the input
    not copied (damaged records skipped and the unfinished tail); complete: the input had its
    footer and nothing was skipped; error: why reading stopped (``""`` when complete);
    damaged: (offset, length in bytes, reason) of each damaged record skipped;
    expected: the messages the input's own summary counts (None when it has no readable
    summary, as after a kill); orphaned: intact messages dropped because no channel record
    (in the data or the summary) declares their channel."""

    messages: int
    channels: int
    bytes_lost: int
    complete: bool
    error: str = ""
    damaged: tuple[tuple[int, int, str], ...] = ()
    expected: int | None = None
    orphaned: int = 0

    @property
    def lost_messages(self) -> int | None:
        """Messages of the input not recovered, when its summary says how many it had."""
        return None if self.expected is None else max(0, self.expected - self.messages)

    def line(self, fixed: str | os.PathLike) -> str:
        """The one-line report both command lines print."""
        skipped = (f"; {len(self.damaged)} damaged record(s) skipped "
                   f"({sum(n for _, n, _ in self.damaged)} bytes, first at offset "
                   f"{self.damaged[0][0]}: {self.damaged[0][2]})" if self.damaged else "")
        orphans = (f"; {self.orphaned} messages on undeclared channels dropped"
                   if self.orphaned else "")
        tail = "" if self.complete or not self.error else f"; reading ended: {self.error}"
        of = (f" of {self.expected} ({self.lost_messages} lost)"
              if self.expected is not None else "")
        return (f"recovered {self.messages}{of} messages on {self.channels} topics into "
                f"{fixed}; {self.bytes_lost} bytes not recovered{skipped}{orphans}{tail}")


# Reading errors that mean "this record is damaged" (not "the file ends here"). struct.error:
# a record whose length fits in the file but whose fields do not (a file cut in its summary).
_DAMAGE = (McapError, ValueError, zlib.error, EOFError, UnicodeDecodeError, MemoryError,
           OverflowError, struct.error)


def _why(exc: Exception) -> str:
    """A reading error as the report names it (``struct.error``: a record cut inside)."""
    name = "struct.error" if isinstance(exc, struct.error) else type(exc).__name__
    return f"{name}: {exc}"[:200]


def _is_codec_error(exc: Exception) -> bool:
    return type(exc).__module__.split(".")[0] in ("zstandard", "lz4", "_zstd")


def recover(broken_path: str | os.PathLike, fixed_path: str | os.PathLike, *,
            compression: CompressionType = CompressionType.ZSTD) -> RecoverReport:
    """Copy every complete, intact record of ``broken_path`` into a new ``fixed_path``.

    A damaged record (a chunk whose CRC or compression fails) is skipped by its own length field and reading resynchronises on the next record, so every
    intact chunk after it is kept; reading ends at the end of the data, at a record that runs
    past the end (the cut of a killed writer) or at a length field that cannot be followed.
    A message whose channel record was lost is declared from the input's summary when that is
    intact; otherwise it is dropped and counted (``orphaned``).
    ``fixed_path`` must not exist (nothing is ever written over, the input least of all); the
    output is written beside it under a temporary name and linked into place only when done.
    """
    broken, fixed = Path(broken_path), Path(fixed_path)
    if fixed.exists() or broken.resolve() == fixed.resolve():
        raise LogError(f"recover: output {fixed} exists (recover never writes over a file, "
                       "the input least of all): give a new name")
    try:
        src = open(broken, "rb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise LogError(f"recover: cannot open {broken}: {exc}") from exc
    tmp = fixed.with_name(f".{fixed.name}.recovering-{os.getpid()}")
    try:
        with src, open(tmp, "xb") as dst:
            copy = _Copy(src, Writer(dst, compression=compression), broken)
            copy.run()
        if not copy.started:
            raise LogError(f"recover: {broken} has no complete MCAP header ({copy.error})")
        os.link(tmp, fixed)  # fails if fixed appeared meanwhile: still nothing written over
    finally:
        tmp.unlink(missing_ok=True)
    return copy.report()


class _Bounded:
    """The input file, never read past its end: a damaged length inside a record (a chunk's
    data length of 2⁴⁰) makes the mcap reader ask for that many bytes, which ``read`` would
    allocate before finding the file shorter; here the read is cut to what the file holds."""

    def __init__(self, f, size: int) -> None:
        self.f, self.size = f, size

    def read(self, n: int = -1) -> bytes:
        left = max(0, self.size - self.f.tell())
        return self.f.read(left if n is None or n < 0 else min(n, left))

    def tell(self) -> int:
        return self.f.tell()

    def seek(self, offset: int, whence: int = 0) -> int:
        return self.f.seek(offset, whence)

    def fileno(self) -> int:
        return self.f.fileno()


class _Copy:
    """The record-by-record copy behind :func:`recover`."""

    def __init__(self, src, writer: Writer, broken: Path) -> None:
        self.size = os.fstat(src.fileno()).st_size
        self.src, self.writer, self.broken = _Bounded(src, self.size), writer, broken
        self.schema_ids: dict[int, int] = {}
        self.channel_ids: dict[int, int] = {}
        self.messages = 0
        self.started = self.complete = False
        self.error = ""
        self.good_end = 0  # end of the last record read whole
        self.damaged: list[tuple[int, int, str]] = []
        self.orphaned = 0
        self.summary = _readable_summary(src, self.size)
        self.src.seek(0)

    def run(self) -> None:
        skip_magic = False
        while True:
            try:
                reader = StreamReader(self.src, skip_magic=skip_magic, validate_crcs=True,
                                      record_size_limit=self.size, emit_chunks=True)
                for record in reader.records:
                    if isinstance(record, Chunk):
                        self._copy_chunk(record)
                    else:
                        self._copy(record)
                    # Only top-level records are yielded (chunks whole), so the position after
                    # each ends a complete top-level record.
                    self.good_end = self.src.tell()
                break
            except EndOfFile as exc:
                if self.started and self._fits(self.good_end) and self._skip(exc):
                    skip_magic = True  # a record inside the file whose fields ran past its end
                    continue
                # the cut: a record that runs past the end of the file
                self.error = f"EndOfFile: {exc}" if str(exc) else "EndOfFile"
                break
            except Exception as exc:
                if not (isinstance(exc, _DAMAGE) or _is_codec_error(exc)):
                    raise  # not a damaged file: a bug of ours, let it show
                if not self.started:
                    self.error = _why(exc)
                    break
                if not self._skip(exc):
                    break
                skip_magic = True
        if self.started:
            self.writer.finish()

    def _skip(self, exc: Exception) -> bool:
        """Step over the damaged record at ``good_end``: by its own length when that lands on a
        record, else at the next intact chunk found by scanning. False when neither exists (the
        cut of a killed writer, or damage up to the end)."""
        reason = _why(exc)
        self.src.seek(self.good_end)
        head = self.src.read(9)
        length = int.from_bytes(head[1:9], "little") if len(head) == 9 else -1
        after = self.good_end + 9 + length
        if not (0 <= length and after < self.size and self._opcode_at(after)):
            after = self._next_intact_chunk(self.good_end + 1)
        if after is None:
            self.error = reason
            return False
        self.damaged.append((self.good_end, after - self.good_end, reason))
        self.src.seek(after)
        self.good_end = after
        return True

    def _copy_chunk(self, chunk: Chunk) -> None:
        """Copy the records of a chunk whose CRC checks. Reading resumes where the chunk ends
        by its record length: a damaged data length inside it made the reader read on past
        that end (the data decompress by their own frame, so its records are intact)."""
        records = breakup_chunk(chunk, validate_crc=True)
        read_to = self.src.tell()
        self.src.seek(self.good_end)
        head = self.src.read(9)
        self.src.seek(self.good_end + 9 + int.from_bytes(head[1:], "little")
                      if len(head) == 9 and head[0] == CHUNK_OPCODE else read_to)
        for record in records:
            self._copy(record)

    def _fits(self, offset: int) -> bool:
        """Whether the record at ``offset`` ends inside the file by its own length (so a read
        that met the end of the file inside it followed a damaged field, not the cut)."""
        self.src.seek(offset)
        head = self.src.read(9)
        return len(head) == 9 and offset + 9 + int.from_bytes(head[1:], "little") < self.size

    def _opcode_at(self, offset: int) -> bool:
        self.src.seek(offset)
        b = self.src.read(1)
        return len(b) == 1 and 0x01 <= b[0] <= 0x10

    def _next_intact_chunk(self, start: int) -> int | None:
        """Offset of the first chunk record at or after ``start`` whose CRC checks (a length
        field that cannot be followed: resynchronise on the record structure)."""
        with mmap.mmap(self.src.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            p = mm.find(b"\x06", start)
            while p != -1:
                length = int.from_bytes(mm[p + 1:p + 9], "little")
                end = p + 9 + length
                lands = end == self.size or (end < self.size and 0x01 <= mm[end] <= 0x10)
                if 40 <= length and lands:
                    try:
                        rec = next(iter(StreamReader(io.BytesIO(mm[p:end]), skip_magic=True,
                                                     emit_chunks=True).records))
                        if isinstance(rec, Chunk):
                            breakup_chunk(rec, validate_crc=True)
                            return p
                    except Exception:  # noqa: BLE001, S110 - not a chunk here: look further
                        pass
                p = mm.find(b"\x06", p + 1)
        return None

    def _copy(self, record) -> None:
        w = self.writer
        if isinstance(record, Header):
            if not self.started:
                w.start(profile=record.profile, library=record.library)
                self.started = True
            return
        if not self.started:
            raise McapError("the first record is not an MCAP header")
        if isinstance(record, Schema):
            if record.id not in self.schema_ids:
                self.schema_ids[record.id] = w.register_schema(record.name, record.encoding,
                                                               record.data)
        elif isinstance(record, Channel):
            if record.id not in self.channel_ids:
                self.channel_ids[record.id] = w.register_channel(
                    record.topic, record.message_encoding,
                    self.schema_ids.get(record.schema_id, 0), dict(record.metadata))
        elif isinstance(record, Message):
            cid = self._channel(record.channel_id)
            if cid is None:  # its channel record was in a damaged chunk, and no summary
                self.orphaned += 1
                return
            w.add_message(cid, record.log_time, record.data, record.publish_time,
                          record.sequence)
            self.messages += 1
        elif isinstance(record, Metadata):
            w.add_metadata(record.name, dict(record.metadata))
        elif isinstance(record, Attachment):
            w.add_attachment(record.create_time, record.log_time, record.name,
                             record.media_type, record.data)
        elif isinstance(record, Footer):
            self.complete = True

    def _channel(self, channel_id: int) -> int | None:
        """The output id of an input channel: declared in the data, else in the input's
        summary (its copy of every schema and channel, when the footer is intact), else None."""
        cid = self.channel_ids.get(channel_id)
        if cid is not None or self.summary is None:
            return cid
        ch = self.summary.channels.get(channel_id)
        if ch is None:
            return None
        sc = self.summary.schemas.get(ch.schema_id)
        if sc is not None:
            self._copy(sc)
        self._copy(ch)
        return self.channel_ids.get(channel_id)

    def report(self) -> RecoverReport:
        skipped = sum(n for _, n, _ in self.damaged)
        tail = 0 if self.complete else self.size - self.good_end
        return RecoverReport(messages=self.messages, channels=len(self.channel_ids),
                             bytes_lost=skipped + tail,
                             complete=self.complete and not self.damaged,
                             error="" if self.complete and not self.damaged else self.error,
                             damaged=tuple(self.damaged),
                             expected=_expected_messages(self.summary),
                             orphaned=self.orphaned)


def _readable_summary(src, size: int):
    """The input's summary (schemas, channels, statistics) when its footer and summary read
    whole, else None (a killed writer's file has none; a damaged one is not trusted)."""
    try:
        summary = make_reader(src, validate_crcs=True).get_summary()
    except Exception:  # noqa: BLE001 - any damage: recover goes by the data alone
        return None
    if summary is None or (summary.statistics is not None
                           and summary.statistics.message_count > size):
        return None
    return summary


def _expected_messages(summary) -> int | None:
    if summary is None or summary.statistics is None:
        return None
    return int(summary.statistics.message_count)


def exit_status(report: RecoverReport) -> int:
    """1 when anything of the input was lost past a damaged record (skipped records, messages
    on undeclared channels, fewer messages than the input's summary counts), else 0."""
    lost = report.lost_messages
    return 1 if report.damaged or report.orphaned or (lost is not None and lost > 0) else 0
