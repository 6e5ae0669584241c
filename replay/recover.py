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
import re
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from pipeline.core.errors import LogError
from pipeline.core.files import open_regular
from pipeline.core.text import shown

__all__ = ["RecoverReport", "exit_status", "recover"]

CHUNK_OPCODE = 0x06
_MAGIC = b"\x89MCAP0\r\n"
#: A record's start as a resynchronising scan looks for it: an opcode of the data section,
#: then a length below 2^48 (its two high bytes zero); overlapping, hence the lookahead.
_CANDIDATE = re.compile(rb"(?=[\x01-\x0f][\x00-\xff]{6}\x00\x00)", re.DOTALL)
#: opcode -> the reader of a top-level record's fields
_READERS = {0x03: Schema.read, 0x04: Channel.read, 0x06: Chunk.read, 0x09: Attachment.read,
            0x0C: Metadata.read, 0x0F: DataEnd.read}


class _Unreadable(McapError):
    """A record whose fields read but whose content does not (a chunk that does not
    decompress, an attachment whose CRC fails)."""


def _attachment_crc_ok(raw: bytes) -> bool:
    """Whether an attachment record's bytes (opcode to CRC) carry a CRC that checks (0: none
    written)."""
    (crc,) = struct.unpack_from("<I", raw, len(raw) - 4)
    return crc == 0 or crc == zlib.crc32(raw[9:-4])


def _valid_record(mm, p: int, end: int, *, allow_message: bool) -> bool:
    """Whether the bytes ``mm[p:end]`` are one whole, intact top-level record (see
    :meth:`_Copy._next_record`)."""
    opcode, length = mm[p], end - p - 9
    if opcode == 0x05:
        return allow_message and length >= 22  # channel id, sequence, two times
    read = _READERS.get(opcode)
    if read is None:
        return opcode in (0x07, 0x08, 0x0A, 0x0B, 0x0D, 0x0E, 0x02)  # index and summary
    stream = ReadDataStream(io.BytesIO(mm[p + 9:end]))
    try:
        rec = read(stream)
        if stream.count != length:
            return False
        if isinstance(rec, Chunk):
            breakup_chunk(rec, validate_crc=True)
        elif isinstance(rec, Attachment):
            return _attachment_crc_ok(mm[p:end])
    except Exception:  # noqa: BLE001 - not a record here
        return False
    return True


@dataclass(frozen=True)
class RecoverReport:
    """What :func:`recover` copied and lost.

    Attributes
    ----------
    messages : int
        Messages copied.
    channels : int
        MCAP channels (topics) copied.
    bytes_lost : int
        Bytes of the input not copied (damaged records skipped and the unfinished tail).
    complete : bool
        The input had its footer and nothing was skipped.
    error : str
        Why reading stopped (``""`` when complete).
    damaged : tuple of (int, int, str)
        (byte offset, length in bytes, reason) of each damaged record skipped.
    expected : int or None
        The messages the input's own summary counts (None when it has no readable summary,
        as after a kill).
    orphaned : int
        Intact messages dropped because no channel record (in the data or the summary)
        declares their channel.
    """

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
        """The one-line report both command lines print.

        Parameters
        ----------
        fixed : str or PathLike
            The recovered file, as the line names it.

        Returns
        -------
        str
            Escaped (:func:`pipeline.core.text.shown`): the reasons quote the damaged file.
        """
        skipped = (f"; {len(self.damaged)} damaged record(s) skipped "
                   f"({sum(n for _, n, _ in self.damaged)} bytes, first at offset "
                   f"{self.damaged[0][0]}: {self.damaged[0][2]})" if self.damaged else "")
        orphans = (f"; {self.orphaned} messages on undeclared channels dropped"
                   if self.orphaned else "")
        tail = "" if self.complete or not self.error else f"; reading ended: {self.error}"
        of = (f" of {self.expected} ({self.lost_messages} lost)"
              if self.expected is not None else "")
        # the reasons quote the damaged file: escaped (pipeline.core.text)
        return shown(f"recovered {self.messages}{of} messages on {self.channels} topics into "
                     f"{fixed}; {self.bytes_lost} bytes not recovered{skipped}{orphans}{tail}")


# Reading errors that mean "this record is damaged" (not "the file ends here"). struct.error:
# a record whose length fits in the file but whose fields do not (a file cut in its summary).
_DAMAGE = (McapError, ValueError, zlib.error, EOFError, UnicodeDecodeError, MemoryError,
           OverflowError, struct.error)


def _why(exc: Exception) -> str:
    """A reading error as the report names it (``struct.error``: a record cut inside)."""
    if isinstance(exc, _Unreadable):
        return str(exc)[:200]
    name = "struct.error" if isinstance(exc, struct.error) else type(exc).__name__
    return f"{name}: {exc}"[:200]


def _is_codec_error(exc: Exception) -> bool:
    return type(exc).__module__.split(".")[0] in ("zstandard", "lz4", "_zstd")


def recover(broken_path: str | os.PathLike, fixed_path: str | os.PathLike, *,
            compression: CompressionType = CompressionType.ZSTD) -> RecoverReport:
    """Copy every complete, intact record of ``broken_path`` into a new ``fixed_path``.

    A damaged record (a chunk whose CRC fails or whose data do not decompress as its
    compression says, an attachment whose CRC fails) is skipped by its own length field when
    that lands on a record; a length field that cannot be followed (a metadata record claiming
    1 GiB) is skipped by resynchronising on the next valid record (:meth:`_Copy._next_record`),
    so every intact record after it -- messages, metadata, attachments -- is kept. Reading ends
    at the end of the data or at a record that runs past the end (the cut of a killed writer).
    A message whose channel record was lost is declared from the input's summary when that is
    intact; otherwise it is dropped and counted (``orphaned``).
    ``fixed_path`` must not exist (nothing is ever written over, the input least of all); the
    output is written beside it under a temporary name and linked into place only when done.

    Parameters
    ----------
    broken_path : str or PathLike
        The damaged or unfinished log (a regular file).
    fixed_path : str or PathLike
        The new log to write.
    compression : CompressionType
        The output's chunk compression.

    Returns
    -------
    RecoverReport

    Raises
    ------
    LogError
        ``fixed_path`` exists or is the input, the input is not a regular file, the output
        cannot be written, or the input has no complete MCAP header.
    """
    broken, fixed = Path(broken_path), Path(fixed_path)
    if fixed.exists() or broken.resolve() == fixed.resolve():
        raise LogError(f"recover: output {fixed} exists (recover never writes over a file, "
                       "the input least of all): give a new name")
    # A FIFO or a device is refused by name (a FIFO would block the open, /dev/zero never end).
    fd, _ = open_regular(broken, "an MCAP log to recover", LogError)
    src = os.fdopen(fd, "rb")
    tmp = fixed.with_name(f".{fixed.name}.recovering-{os.getpid()}")
    try:
        dst = open(tmp, "xb")  # noqa: SIM115 - closed below
    except OSError as exc:
        src.close()
        raise LogError(f"recover: cannot write {fixed}: {exc.strerror}") from None
    try:
        with src, dst:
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
        self.chunked = False  # a chunk was read: messages live in chunks, never bare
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
                    elif isinstance(record, Attachment) and not self._intact_attachment():
                        raise _Unreadable(f"attachment {shown(repr(record.name))} at byte offset "
                                          f"{self.good_end}: its CRC does not check")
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
            after = self._next_record(self.good_end + 1)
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
        try:
            records = breakup_chunk(chunk, validate_crc=True)
        except Exception as exc:
            # A chunk labelled lz4 that holds zstd makes lz4 raise a bare RuntimeError; whatever
            # the codec raises, the chunk is reported by its offset and skipped.
            raise _Unreadable(f"chunk at byte offset {self.good_end} (compression "
                              f"{chunk.compression!r}) does not decompress: {_why(exc)}") from exc
        self.chunked = True
        read_to = self.src.tell()
        self.src.seek(self.good_end)
        head = self.src.read(9)
        self.src.seek(self.good_end + 9 + int.from_bytes(head[1:], "little")
                      if len(head) == 9 and head[0] == CHUNK_OPCODE else read_to)
        for record in records:
            self._copy(record)

    def _intact_attachment(self) -> bool:
        """Whether the attachment just read (from ``good_end`` to here) has a CRC that checks:
        the mcap reader does not check it."""
        here = self.src.tell()
        self.src.seek(self.good_end)
        raw = self.src.read(here - self.good_end)
        self.src.seek(here)
        return _attachment_crc_ok(raw)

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

    def _next_record(self, start: int) -> int | None:
        """Offset of the first valid record at or after ``start`` (a length field that cannot
        be followed: resynchronise on the record structure), or None.

        A candidate is an opcode of a data-section record followed by a length that ends inside
        the file on another opcode (or on the closing magic); it is valid when its fields parse
        to exactly that length and, for a chunk or an attachment, its CRC checks (a chunk must
        also decompress). In a chunked file a bare message record is never a candidate: the
        records inside a damaged uncompressed chunk look like messages but are not checked by
        any CRC, so they are skipped with their chunk."""
        with mmap.mmap(self.src.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            for m in _CANDIDATE.finditer(mm, start):
                p = m.start()
                length = int.from_bytes(mm[p + 1:p + 9], "little")
                end = p + 9 + length
                if end > self.size or not (end == self.size or 0x01 <= mm[end] <= 0x0F
                                          or mm[end:end + 8] == _MAGIC):
                    continue
                if _valid_record(mm, p, end, allow_message=not self.chunked):
                    return p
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
    """The exit status of a recovery for the command line.

    Parameters
    ----------
    report : RecoverReport

    Returns
    -------
    int
        1 when anything of the input was lost past a damaged record (skipped records,
        messages on undeclared channels, fewer messages than the input's summary counts),
        else 0 (an unfinished tail alone is 0).
    """
    lost = report.lost_messages
    return 1 if report.damaged or report.orphaned or (lost is not None and lost > 0) else 0
