"""MCAP recorder: every raw block, event, result, status and preview of a run, to rotating files.

Each file holds, before any message:
- a Metadata record ``bridgeid`` {site, software_version, file_index, created_ns, wire schema};
- an Attachment ``site.toml`` (media type ``application/toml``) with the site configuration text.

Messages are the wire bytes of :mod:`pipeline.core.wire` and :mod:`pipeline.core.wire_frame`
(the bytes on Zenoh), on topics ``/raw/<channel>``, ``/frame/<source>``, ``/preview/<channel>``, ``/event``, ``/result``, ``/status``.
``publish_time`` = the block's ``start_ns`` (the event's ``time_ns``), ``log_time`` = time of
receipt (host clock, ns since the epoch); ``sequence`` = the block's seq modulo 2**32.

Durability: the open chunk is closed (``Writer.flush()``) and the file flushed to the OS at most
every ``flush_interval_s`` seconds (on a write, and by a timer thread when writes stop), so a
SIGKILL loses at most that interval; ``fsync`` (default on) also forces it to the disk, against
power loss. A file killed before its footer is rebuilt by :func:`replay.recover.recover`.

Rotation: a new file when the current one reaches ``rotate_bytes`` (checked on the bytes already
written; the file may exceed it by at most one chunk and the summary) or is ``rotate_seconds``
old. File names: ``<site>_<UTC YYYYmmddTHHMMSS.ffffffZ>_<index 0000>.mcap``.

Disk full is a planned state. The free space of the log's filesystem is checked at most every
:data:`SPACE_CHECK_S` (``shutil.disk_usage``, not per message); below ``[logging]
min_free_bytes`` the recorder writes the current file's footer and stops. A space reserve
(:data:`RESERVE_NAME`, about two chunks, allocated beside the logs when the recorder starts) is
given back when a write meets ENOSPC anyway (the disk was filled faster than the check, by
something else): the write is retried into the freed space, the footer written after it, so the
file is closed and readable either way. Both raise :class:`LogSpaceError` (the live commands
exit with status 4) saying how much was kept and where. Any other OSError while writing (or
ENOSPC with the reserve spent): LogSpaceError naming the file, the recorder stops (later writes
raise it), and the data of every flush before the failure stays readable (through
``replay.recover``, since the footer could not be written).
"""

from __future__ import annotations

import datetime as _dt
import errno
import io
import logging
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any, Self

from mcap.writer import CompressionType, Writer

from pipeline.core import topics, wire, wire_frame
from pipeline.core.block import Event, FrameBlock, SampleBlock
from pipeline.core.errors import LogError, LogSpaceError
from pipeline.core.site.logs import LoggingSettings, parse_logging

__all__ = [
    "CONFIG_ATTACHMENT",
    "METADATA_NAME",
    "PROFILE",
    "LoggingSettings",
    "McapRecorder",
    "check_log_directory",
    "parse_logging",
]

log = logging.getLogger(__name__)

PROFILE = "bridgeid"
METADATA_NAME = "bridgeid"
CONFIG_ATTACHMENT = "site.toml"
COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}


SPACE_CHECK_S = 1.0  # free space is looked at this often while writing, s
RESERVE_NAME = ".bridgeid-space-reserve"  # + the process id, in the log folder
_MiB = 1 << 20
#: the reserve: two chunks (the open one and the one being written) and room for the summary,
#: which grows by up to about this much per chunk of a file (measured ≈ 750 B with 8 KiB chunks)
SUMMARY_BYTES_PER_CHUNK = 1 << 10
RESERVE_SUMMARY_RANGE = (256 << 10, 16 << 20)  # bytes, the least and the most kept for it


def reserve_bytes(settings: LoggingSettings) -> int:
    """Bytes the recorder keeps in reserve for a file's last write and footer."""
    chunks = (settings.rotate_bytes or 1 << 40) // settings.chunk_size + 1
    lo, hi = RESERVE_SUMMARY_RANGE
    return 2 * settings.chunk_size + min(max(chunks * SUMMARY_BYTES_PER_CHUNK, lo), hi)


def _mib(n: int) -> str:
    return f"{n / _MiB:.1f} MiB"


def check_log_directory(directory: str | os.PathLike, min_free_bytes: int) -> Path:
    """Make sure a live run can log to ``directory`` before anything starts: it exists or is
    created, a file can be created in it, and its filesystem has at least ``min_free_bytes``
    (bytes) free.

    Returns
    -------
    Path
        The directory.

    Raises
    ------
    LogSpaceError
        One line naming the directory, what failed and what to do (exit status 4).
    """
    path = Path(directory)
    hint = "choose another --log-dir"
    if path.exists() and not path.is_dir():
        raise LogSpaceError(f"log directory {path} is not a directory; {hint}")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogSpaceError(f"log directory {path} cannot be created: "
                            f"{exc.strerror or exc}; {hint}") from exc
    try:
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise LogSpaceError(f"log directory {path} is not writable: "
                            f"{exc.strerror or exc}; {hint}") from exc
    free = shutil.disk_usage(path).free
    if free < min_free_bytes:
        raise LogSpaceError(f"log directory {path} has {_mib(free)} free, below the floor of "
                            f"{_mib(min_free_bytes)} ([logging] min_free_bytes); free space "
                            f"there or {hint}")
    return path


class _Reserve:
    """Bytes allocated beside the logs, given back when a write meets a full disk, so that the
    write and the file's footer still fit."""

    def __init__(self, directory: Path, size: int) -> None:
        self.path = directory / f"{RESERVE_NAME}-{os.getpid()}"
        self.size = size
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.posix_fallocate(fd, 0, size)
        except OSError:
            os.close(fd)
            self.release()
            raise
        os.close(fd)

    def release(self) -> bool:
        """Delete the reserve; True when it was still there."""
        try:
            self.path.unlink()
        except FileNotFoundError:
            return False
        return True


class _ReservedFile(io.FileIO):
    """A log file whose write retries once into the reserve's space when the disk is full; it
    then sets :attr:`hit_full` so that the recorder closes the file and stops. The retry is at
    the raw level (below the buffer), so no byte is lost or written twice."""

    def __init__(self, path: Path, reserve: _Reserve | None) -> None:
        super().__init__(path, "xb")  # "x": never overwrite an existing log
        self.reserve = reserve
        self.hit_full = False

    def write(self, data) -> int:
        try:
            return super().write(data)
        except OSError as exc:
            if exc.errno != errno.ENOSPC or self.reserve is None or not self.reserve.release():
                raise
            self.hit_full = True
            return super().write(data)


def _open_exclusive(path: Path, reserve: _Reserve | None = None) -> IO[bytes]:
    # The recorder owns and closes the handle; the buffer sized as open() sizes it.
    raw = _ReservedFile(path, reserve)
    return io.BufferedWriter(raw, max(io.DEFAULT_BUFFER_SIZE, os.fstat(raw.fileno()).st_blksize))


def _utc_stamp(ns: int) -> str:
    t = _dt.datetime.fromtimestamp(ns / 1e9, tz=_dt.UTC)
    return t.strftime("%Y%m%dT%H%M%S.%fZ")


class McapRecorder:
    """Writes bridgeid messages to rotating MCAP files. Thread-safe; a context manager.

    directory: folder for the files (created if missing).
    site_name: site id, used in file names and metadata.
    site_config_text: the site's TOML configuration, stored in each file.
    software_version: stored in each file's metadata.
    settings: LoggingSettings (its ``directory`` is ignored in favour of ``directory``).
    on_new_file: called with the path of each new file (to publish it on status).
    on_flush: called (under the recorder's lock, keep it short) with ``messages_flushed`` after
        each flush.
    opener: ``opener(path) -> binary file`` (default ``open(path, "xb")``); tests pass a file
        that fails with ENOSPC to simulate a full disk.
    clock_ns: wall clock for log_time and file names (default ``time.time_ns``).
    """

    def __init__(self, directory: str | os.PathLike, site_name: str, site_config_text: str,
                 software_version: str, settings: LoggingSettings | None = None, *,
                 on_new_file: Callable[[Path], None] | None = None,
                 on_flush: Callable[[int], None] | None = None,
                 opener: Callable[[Path], IO[bytes]] | None = None,
                 clock_ns: Callable[[], int] = time.time_ns) -> None:
        self.directory = Path(directory)
        self.site_name = site_name
        self.site_config_text = site_config_text
        self.software_version = software_version
        self.settings = settings or LoggingSettings()
        self._on_new_file = on_new_file
        self._on_flush = on_flush
        self._opener = opener or _open_exclusive
        self._clock_ns = clock_ns
        self._lock = threading.RLock()
        self._stopped = threading.Event()
        self._failed: str = ""
        self._file: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._path: Path | None = None
        self._index = 0
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[str, int] = {}
        self._file_started = 0.0
        self._last_flush = 0.0
        self._unflushed = 0
        self.counts: dict[str, int] = {}
        """Messages written per MCAP topic, over all files."""
        self.files: list[Path] = []
        """Every file started, in order."""
        self.messages_written = 0
        self.messages_flushed = 0
        """Messages known to be in the OS (or on disk with fsync) at the last flush."""
        self._space_checked = 0.0  # monotonic time free space was last looked at
        self._raw: _ReservedFile | None = None  # the file under the buffer, when it is ours
        self.directory.mkdir(parents=True, exist_ok=True)
        self._reserve: _Reserve | None = None
        if opener is None:
            size = reserve_bytes(self.settings)
            try:
                self._reserve = _Reserve(self.directory, size)
            except OSError as exc:  # a disk this small fills without a clean stop
                log.warning("log directory %s: no room for a %s reserve (%s): a full disk "
                            "will leave the file without its footer", self.directory,
                            _mib(size), exc.strerror or exc)
        with self._lock:
            self._open_new_file()
        self._flusher: threading.Thread | None = None
        if self.settings.flush_interval_s > 0:
            self._flusher = threading.Thread(target=self._flush_loop, daemon=True,
                                             name=f"mcap-flush-{site_name}")
            self._flusher.start()

    # ---------------------------------------------------------------- file management

    @property
    def current_path(self) -> Path | None:
        """Path of the file being written (None once closed)."""
        return self._path

    def _guard(self, what: str, fn: Callable[[], Any]) -> Any:
        try:
            return fn()
        except OSError as exc:
            self._fail(exc, what)

    def _fail(self, exc: OSError, what: str) -> None:
        path = self._path
        if exc.errno == errno.ENOSPC:
            reason = (f"disk full while {what} {path}: recording stopped after "
                      f"{self.messages_written} messages; the {self.messages_flushed} flushed "
                      f"before are readable (the file has no footer: use replay.recover)")
        else:
            reason = (f"cannot write MCAP log {path} while {what}: {exc}; recording stopped "
                      f"after {self.messages_written} messages ({self.messages_flushed} flushed)")
        self._failed = reason
        self._stopped.set()
        f, self._file, self._writer = self._file, None, None
        if f is not None:
            try:
                f.close()
            except OSError:
                pass  # the buffered tail cannot be written either; it is the lost part
        self._drop_reserve()
        raise LogSpaceError(reason) from exc

    def _drop_reserve(self) -> None:
        if self._reserve is not None:
            self._reserve.release()

    def _kept(self) -> str:
        """How much the log holds and where: for the line that says why it stopped."""
        size = sum(p.stat().st_size for p in self.files if p.exists())
        last = self.files[-1] if self.files else self.directory
        return (f"{self.messages_written} messages ({_mib(size)}) kept in {len(self.files)} "
                f"file(s), the last {last}, closed and readable")

    def _stop_full(self, why: str) -> None:
        """Write the current file's footer and stop: the disk is full or below the floor."""
        self._finish_file()  # if even the footer does not fit, _fail says what is readable
        self._failed = f"log stopped: {why}; {self._kept()}; free space there and restart"
        self._stopped.set()
        self._drop_reserve()
        raise LogSpaceError(self._failed)

    def _check_space(self, now: float) -> None:
        """Stop cleanly when a write met a full disk (the reserve was used) or, looked at every
        SPACE_CHECK_S, free space is below ``min_free_bytes``."""
        if self._raw is not None and self._raw.hit_full:
            self._stop_full(f"disk full in {self.directory}")
        floor = self.settings.min_free_bytes
        if floor and now - self._space_checked >= SPACE_CHECK_S:
            self._space_checked = now
            try:
                free = shutil.disk_usage(self.directory).free
            except OSError:
                return  # not knowable now; a write will tell
            if self._reserve is not None and self._reserve.path.exists():
                free += self._reserve.size  # ours to give back: part of this log's room
            if free < floor:
                self._stop_full(f"{_mib(free)} free in {self.directory}, below the floor of "
                                f"{_mib(floor)} ([logging] min_free_bytes)")

    def _open_new_file(self) -> None:
        now = self._clock_ns()
        name = f"{self.site_name}_{_utc_stamp(now)}_{self._index:04d}.mcap"
        path = self.directory / name
        self._path = path
        if self._reserve is not None:
            self._file = self._guard("creating", lambda: _open_exclusive(path, self._reserve))
            self._raw = self._file.raw  # type: ignore[attr-defined]
        else:
            self._file = self._guard("creating", lambda: self._opener(path))
        s = self.settings
        self._writer = Writer(self._file, chunk_size=s.chunk_size,
                              compression=COMPRESSION[s.compression])
        self._schema_ids = {}
        self._channel_ids = {}

        def start() -> None:
            assert self._writer is not None
            self._writer.start(profile=PROFILE, library=f"bridgeid/{self.software_version}")
            self._writer.add_metadata(METADATA_NAME, {
                "site": self.site_name, "software_version": self.software_version,
                "file_index": str(self._index), "created_ns": str(now),
                "block_schema": wire.BLOCK_SCHEMA_NAME,
            })
            self._writer.add_attachment(create_time=now, log_time=now, name=CONFIG_ATTACHMENT,
                                        media_type="application/toml",
                                        data=self.site_config_text.encode("utf-8"))

        self._guard("starting", start)
        self._file_started = time.monotonic()
        self._last_flush = self._file_started
        self._index += 1
        self.files.append(path)
        if self._on_new_file is not None:
            self._on_new_file(path)

    def _finish_file(self) -> None:
        if self._writer is None:
            return
        writer, f = self._writer, self._file
        assert f is not None

        def finish() -> None:
            writer.finish()
            f.flush()
            if self.settings.fsync:
                os.fsync(f.fileno())
            f.close()

        self._guard("finishing", finish)
        self.messages_flushed = self.messages_written
        self._writer = self._file = None

    def rotate(self) -> None:
        """Finish the current file and start the next one now."""
        with self._lock:
            self._check_running()
            self._finish_file()
            self._open_new_file()

    def _check_running(self) -> None:
        if self._failed:
            raise LogSpaceError(self._failed)
        if self._writer is None:
            raise LogError(f"recorder of site {self.site_name!r} is closed")

    def _flush_locked(self) -> None:
        assert self._writer is not None and self._file is not None
        writer, f = self._writer, self._file

        def flush() -> None:
            writer.flush()  # closes the open chunk and flushes Python's buffer
            if self.settings.fsync:
                os.fsync(f.fileno())

        self._guard("flushing", flush)
        self._last_flush = time.monotonic()
        self.messages_flushed = self.messages_written
        self._unflushed = 0
        if self._on_flush is not None:
            self._on_flush(self.messages_flushed)

    def flush(self) -> None:
        """Close the open chunk and push everything written so far to the OS (and disk)."""
        with self._lock:
            self._check_running()
            if self._unflushed:
                self._flush_locked()

    def _flush_loop(self) -> None:
        # Wakes when the last flush is one interval old, so data written just after a flush
        # waits at most one interval even when no further write comes.
        interval = self.settings.flush_interval_s
        delay = interval
        while not self._stopped.wait(delay):
            with self._lock:
                delay = interval
                if self._writer is None or self._failed:
                    continue
                age = time.monotonic() - self._last_flush
                if age < interval:
                    delay = interval - age
                elif self._unflushed:
                    try:
                        self._flush_locked()
                        if self._raw is not None and self._raw.hit_full:
                            self._stop_full(f"disk full in {self.directory}")
                    except LogError:
                        return  # the reason is kept in self._failed for the next call

    # ---------------------------------------------------------------- writing

    def _channel_id(self, kind: str, topic: str) -> int:
        cid = self._channel_ids.get(topic)
        if cid is None:
            assert self._writer is not None
            spec = topics.topic_spec(kind)
            sid = self._schema_ids.get(kind)
            if sid is None:
                sid = self._writer.register_schema(spec.schema_name, spec.schema_encoding,
                                                   spec.schema_data)
                self._schema_ids[kind] = sid
            cid = self._writer.register_channel(topic, spec.message_encoding, sid,
                                                {"site": self.site_name})
            self._channel_ids[topic] = cid
        return cid

    def write_bytes(self, kind: str, data: bytes, *, channel: str = "",
                    publish_time_ns: int | None = None, log_time_ns: int | None = None,
                    sequence: int = 0) -> None:
        """Record already-encoded wire bytes of a topic kind (the bytes received on Zenoh).

        For ``raw`` (``frame``) without ``channel`` (the source) or ``publish_time_ns`` the block
        is decoded to find them (costs a decode). ``log_time_ns`` defaults to now; ``publish_time_ns`` to the block start
        (raw) or the log time.
        """
        if kind in ("raw", "frame") and (not channel or publish_time_ns is None):
            b = wire.decode_block(data) if kind == "raw" else wire_frame.decode_frame(data)
            channel = channel or (b.channel if kind == "raw" else b.source)
            publish_time_ns = b.start_ns if publish_time_ns is None else publish_time_ns
            sequence = sequence or b.seq
        topic = topics.mcap_topic(kind, channel)
        log_time = self._clock_ns() if log_time_ns is None else int(log_time_ns)
        publish_time = log_time if publish_time_ns is None else int(publish_time_ns)
        with self._lock:
            self._check_running()
            s = self.settings
            now = time.monotonic()
            if ((s.rotate_seconds and now - self._file_started >= s.rotate_seconds)
                    or (s.rotate_bytes and self._tell() >= s.rotate_bytes)):
                self._finish_file()
                self._open_new_file()
            cid = self._channel_id(kind, topic)
            writer = self._writer
            assert writer is not None
            self._guard("writing", lambda: writer.add_message(
                channel_id=cid, log_time=log_time, data=data, publish_time=publish_time,
                sequence=sequence & 0xFFFFFFFF))
            self.counts[topic] = self.counts.get(topic, 0) + 1
            self.messages_written += 1
            self._unflushed += 1
            if now - self._last_flush >= s.flush_interval_s:
                self._flush_locked()
            self._check_space(now)

    def _tell(self) -> int:
        assert self._file is not None
        return self._guard("measuring", self._file.tell)

    def write_block(self, b: SampleBlock, log_time_ns: int | None = None) -> bytes:
        """Encode and record a block; returns the bytes written."""
        data = wire.encode_block(b)
        self.write_bytes("raw", data, channel=b.channel, publish_time_ns=b.start_ns,
                         log_time_ns=log_time_ns, sequence=b.seq)
        return data

    def write_frame(self, f: FrameBlock, log_time_ns: int | None = None) -> bytes:
        """Encode and record a frame on ``/frame/<source>``; returns the bytes written."""
        data = wire_frame.encode_frame(f)
        self.write_bytes("frame", data, channel=f.source, publish_time_ns=f.start_ns,
                         log_time_ns=log_time_ns, sequence=f.seq)
        return data

    def write_event(self, e: Event, log_time_ns: int | None = None) -> bytes:
        data = wire.encode_event(e)
        self.write_bytes("event", data, publish_time_ns=e.time_ns, log_time_ns=log_time_ns)
        return data

    def write_result(self, result: dict, log_time_ns: int | None = None) -> bytes:
        data = wire.encode_json(result, "bridgeid.Result")
        self.write_bytes("result", data, log_time_ns=log_time_ns)
        return data

    def write_status(self, status: dict, log_time_ns: int | None = None) -> bytes:
        data = wire.encode_json(status, "bridgeid.Status")
        self.write_bytes("status", data, log_time_ns=log_time_ns)
        return data

    def write_preview(self, b: SampleBlock, factor: int, log_time_ns: int | None = None) -> bytes:
        data = wire.encode_preview(b, factor)
        self.write_bytes("preview", data, channel=b.channel, publish_time_ns=b.start_ns,
                         log_time_ns=log_time_ns, sequence=b.seq)
        return data

    # ---------------------------------------------------------------- closing

    @property
    def failed(self) -> str:
        """The reason the recorder stopped on an error, or ``""``."""
        return self._failed

    def close(self) -> None:
        """Write the footer of the current file and stop. Idempotent; after a failure it only
        stops the timer (the failure was raised already)."""
        self._stopped.set()
        if self._flusher is not None and self._flusher is not threading.current_thread():
            self._flusher.join()
        with self._lock:
            try:
                if self._writer is not None and not self._failed:
                    self._finish_file()
            finally:
                self._path = None
                self._drop_reserve()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def summary(self) -> dict:
        """Counters for a status message (JSON-serialisable)."""
        return {"files": [str(p) for p in self.files], "current_path": str(self._path or ""),
                "counts": dict(self.counts), "messages_written": self.messages_written,
                "messages_flushed": self.messages_flushed, "failed": self._failed}
