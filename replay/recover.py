"""Rebuild a readable MCAP file from a log cut short (writer killed: no summary, no footer).

Every complete record is copied: schemas, channels, messages (with their original log/publish
times and sequence), metadata and attachments; the truncated tail (typically the chunk being
written, and Python's unflushed buffer) is lost and reported. Uses the mcap stream reader, which
reads records front to back and stops at the cut with ``EndOfFile``.

CLI: ``python -m replay.recover BROKEN.mcap FIXED.mcap``.
"""

from __future__ import annotations

import argparse
import os
import sys
import zlib
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import EndOfFile, McapError
from mcap.records import Attachment, Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from pipeline.errors import LogError

__all__ = ["RecoverReport", "main", "recover"]


@dataclass(frozen=True)
class RecoverReport:
    """messages: copied; channels: MCAP channels (topics) copied; bytes_lost: bytes of the input
    after the last complete record; complete: the input had its footer (nothing was lost);
    error: why reading stopped (``""`` when complete)."""

    messages: int
    channels: int
    bytes_lost: int
    complete: bool
    error: str = ""


def recover(broken_path: str | os.PathLike, fixed_path: str | os.PathLike, *,
            compression: CompressionType = CompressionType.ZSTD) -> RecoverReport:
    """Copy every complete record of ``broken_path`` into a new, complete ``fixed_path``."""
    broken, fixed = Path(broken_path), Path(fixed_path)
    if broken.resolve() == fixed.resolve():
        raise LogError(f"recover: output {fixed} must differ from the input")
    size = broken.stat().st_size
    messages = 0
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    complete = False
    error = ""
    good_end = 0
    try:
        src = open(broken, "rb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise LogError(f"recover: cannot open {broken}: {exc}") from exc
    with src, open(fixed, "wb") as dst:
        writer = Writer(dst, compression=compression)
        started = False
        try:
            for record in StreamReader(src, validate_crcs=True).records:
                if isinstance(record, Header):
                    writer.start(profile=record.profile, library=record.library)
                    started = True
                    continue
                if not started:
                    error = "the first record is not an MCAP header"
                    break
                if isinstance(record, Schema):
                    if record.id not in schema_ids:
                        schema_ids[record.id] = writer.register_schema(
                            record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    if record.id not in channel_ids:
                        channel_ids[record.id] = writer.register_channel(
                            record.topic, record.message_encoding,
                            schema_ids.get(record.schema_id, 0), dict(record.metadata))
                elif isinstance(record, Message):
                    cid = channel_ids.get(record.channel_id)
                    if cid is None:
                        raise LogError(f"recover: {broken}: message on unknown channel id "
                                       f"{record.channel_id} at offset {src.tell()}")
                    writer.add_message(cid, record.log_time, record.data, record.publish_time,
                                       record.sequence)
                    messages += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                elif isinstance(record, Attachment):
                    writer.add_attachment(record.create_time, record.log_time, record.name,
                                          record.media_type, record.data)
                elif isinstance(record, Footer):
                    complete = True
                # Records inside a chunk are yielded after the whole chunk was read, so the
                # position after any yielded record is the end of a complete top-level record.
                good_end = src.tell()
        except (EndOfFile, McapError, ValueError, zlib.error, EOFError, UnicodeDecodeError) as exc:
            # The cut: a record whose length or body runs past the end of the file.
            error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        except Exception as exc:  # zstd/lz4 raise their own types on a truncated chunk
            if type(exc).__module__.split(".")[0] not in ("zstandard", "lz4", "_zstd"):
                raise
            error = f"{type(exc).__name__}: {exc}"
        if started:
            writer.finish()
    if not started:
        fixed.unlink(missing_ok=True)  # leave no empty "fixed" file behind
        raise LogError(f"recover: {broken} has no complete MCAP header ({error})")
    return RecoverReport(messages=messages, channels=len(channel_ids),
                         bytes_lost=0 if complete else size - good_end, complete=complete,
                         error="" if complete else error)


def main(argv: list[str] | None = None) -> int:
    """``python -m replay.recover BROKEN FIXED``: prints the report; 0 on success."""
    ap = argparse.ArgumentParser(prog="python -m replay.recover", description=__doc__.split("\n")[0])
    ap.add_argument("broken")
    ap.add_argument("fixed")
    args = ap.parse_args(argv)
    try:
        r = recover(args.broken, args.fixed)
    except LogError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"{args.fixed}: {r.messages} messages on {r.channels} channels recovered; "
          f"{r.bytes_lost} bytes lost" + (f" ({r.error})" if r.error else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
