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
import zlib
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import EndOfFile, McapError
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from pipeline.core.errors import LogError

__all__ = ["RecoverReport", "exit_status", "recover"]


@dataclass(frozen=True)
class RecoverReport:
    """messages: copied; channels: MCAP channels (topics) copied; bytes_lost: bytes of the input
    not copied (damaged records skipped and the unfinished tail); complete: the input had its
    footer and nothing was skipped; error: why reading stopped (``""`` when complete);
    damaged: (offset, length in bytes, reason) of each damaged record skipped."""

    messages: int
    channels: int
    bytes_lost: int
    complete: bool
    error: str = ""
    damaged: tuple[tuple[int, int, str], ...] = ()

    def line(self, fixed: str | os.PathLike) -> str:
        """The one-line report both command lines print."""
        skipped = (f"; {len(self.damaged)} damaged record(s) skipped "
                   f"({sum(n for _, n, _ in self.damaged)} bytes, first at offset "
                   f"{self.damaged[0][0]}: {self.damaged[0][2]})" if self.damaged else "")
        tail = "" if self.complete or not self.error else f"; reading ended: {self.error}"
        return (f"recovered {self.messages} messages on {self.channels} topics into {fixed}; "
                f"{self.bytes_lost} bytes not recovered{skipped}{tail}")


class _Damaged(Exception):
    """A record that cannot be read although the file goes on (bad CRC, bad compression, a
    message on a channel never declared): skip it by its own length and read on."""


# Reading errors that mean "this record is damaged" (not "the file ends here").
_DAMAGE = (McapError, ValueError, zlib.error, EOFError, UnicodeDecodeError, MemoryError,
           OverflowError, _Damaged)


def _is_codec_error(exc: Exception) -> bool:
    return type(exc).__module__.split(".")[0] in ("zstandard", "lz4", "_zstd")


def recover(broken_path: str | os.PathLike, fixed_path: str | os.PathLike, *,
            compression: CompressionType = CompressionType.ZSTD) -> RecoverReport:
    """Copy every complete, intact record of ``broken_path`` into a new ``fixed_path``.

    A damaged record (a chunk whose CRC or compression fails, a message on an unknown channel)
    is skipped by its own length field and reading resynchronises on the next record, so every
    intact chunk after it is kept; reading ends at the end of the data, at a record that runs
    past the end (the cut of a killed writer) or at a length field that cannot be followed.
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


class _Copy:
    """The record-by-record copy behind :func:`recover`."""

    def __init__(self, src, writer: Writer, broken: Path) -> None:
        self.src, self.writer, self.broken = src, writer, broken
        self.size = os.fstat(src.fileno()).st_size
        self.schema_ids: dict[int, int] = {}
        self.channel_ids: dict[int, int] = {}
        self.messages = 0
        self.started = self.complete = False
        self.error = ""
        self.good_end = 0  # end of the last record read whole
        self.damaged: list[tuple[int, int, str]] = []

    def run(self) -> None:
        skip_magic = False
        while True:
            try:
                reader = StreamReader(self.src, skip_magic=skip_magic, validate_crcs=True,
                                      record_size_limit=self.size)
                for record in reader.records:
                    self._copy(record)
                    # Records inside a chunk are yielded after the whole chunk was read, so the
                    # position after any yielded record ends a complete top-level record.
                    self.good_end = self.src.tell()
                break
            except EndOfFile as exc:  # the cut: a record that runs past the end of the file
                self.error = f"EndOfFile: {exc}" if str(exc) else "EndOfFile"
                break
            except Exception as exc:
                if not (isinstance(exc, _DAMAGE) or _is_codec_error(exc)):
                    raise  # not a damaged file: a bug of ours, let it show
                if not self.started:
                    self.error = f"{type(exc).__name__}: {exc}"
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
        reason = f"{type(exc).__name__}: {exc}"[:200]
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
            cid = self.channel_ids.get(record.channel_id)
            if cid is None:
                raise _Damaged(f"message on unknown channel id {record.channel_id}")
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

    def report(self) -> RecoverReport:
        skipped = sum(n for _, n, _ in self.damaged)
        tail = 0 if self.complete else self.size - self.good_end
        return RecoverReport(messages=self.messages, channels=len(self.channel_ids),
                             bytes_lost=skipped + tail,
                             complete=self.complete and not self.damaged,
                             error="" if self.complete and not self.damaged else self.error,
                             damaged=tuple(self.damaged))


def exit_status(report: RecoverReport) -> int:
    """1 when intact data could not be reached past a damaged record, else 0."""
    return 1 if report.damaged else 0
