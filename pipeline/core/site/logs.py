"""The ``[logging]`` table: where and how the MCAP logs are written (:mod:`pipeline.service.recorder`)."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.core.site.table import NUM, Table

#: MCAP chunk compressions the recorder offers
COMPRESSIONS = ("lz4", "none", "zstd")
#: the default free-space floor of the log's filesystem, bytes (200 MiB)
DEFAULT_MIN_FREE_BYTES = 200 << 20


@dataclass(frozen=True)
class LoggingSettings:
    """Validated ``[logging]`` settings.

    directory: where log files go (relative paths are relative to the caller's choice of base).
    rotate_bytes: start a new file past this size, bytes (0 = never).
    rotate_seconds: start a new file after this age, s (0 = never).
    flush_interval_s: longest time data stays in memory, s (0 = flush on every message).
    compression: ``zstd`` | ``lz4`` | ``none``.
    chunk_size: uncompressed chunk size, bytes.
    fsync: fsync after each flush (protects against power loss, not only process death).
    min_free_bytes: free space the log's filesystem must keep, bytes: a live run does not start
        below it and its log stops (closed, valid) when free space falls below it (0 = no floor).
    """

    directory: str = "logs"
    rotate_bytes: int = 1 << 30
    rotate_seconds: float = 3600.0
    flush_interval_s: float = 1.0
    compression: str = "zstd"
    chunk_size: int = 1 << 20
    fsync: bool = True
    min_free_bytes: int = DEFAULT_MIN_FREE_BYTES


def parse_logging(table: dict, where: str) -> LoggingSettings:
    """Validate a TOML ``[logging]`` table; ConfigError names ``where`` and the key."""
    t = Table(table, where, "logging")
    d = LoggingSettings()
    directory = t.get("directory", str, d.directory)
    if not directory:
        t.fail("logging.directory", "expected a path string, got ''")
    compression = t.get("compression", str, d.compression)
    if compression not in COMPRESSIONS:
        t.fail("logging.compression", f"expected one of {list(COMPRESSIONS)}, got {compression!r}")
    chunk_size = t.get("chunk_size", int, d.chunk_size, nonneg=True)
    if chunk_size < 1024:
        t.fail("logging.chunk_size", f"expected >= 1024 bytes, got {chunk_size}")
    settings = LoggingSettings(
        directory=directory, rotate_bytes=t.get("rotate_bytes", int, d.rotate_bytes, nonneg=True),
        rotate_seconds=t.get("rotate_seconds", NUM, d.rotate_seconds, nonneg=True),
        flush_interval_s=t.get("flush_interval_s", NUM, d.flush_interval_s,
                               nonneg=True),
        compression=compression, chunk_size=chunk_size, fsync=t.get("fsync", bool, d.fsync),
        min_free_bytes=t.get("min_free_bytes", int, d.min_free_bytes, nonneg=True))
    t.done()
    return settings
