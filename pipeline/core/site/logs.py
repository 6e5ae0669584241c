"""The ``[logging]`` table: where and how the MCAP logs are written (:mod:`pipeline.service.recorder`)."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.core.site.schema import NUM, Key, declare
from pipeline.core.site.table import Table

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


LOGGING = declare(
    "logging", "Where and how the MCAP logs are written.",
    Key("directory", str, "logs", doc="where log files go (relative: to the command's base)"),
    Key("rotate_bytes", int, 1 << 30, "byte", nonneg=True,
        doc="start a new file past this size (0: never)"),
    Key("rotate_seconds", NUM, 3600.0, "s", nonneg=True,
        doc="start a new file after this age (0: never)"),
    Key("flush_interval_s", NUM, 1.0, "s", nonneg=True,
        doc="longest time data stay in memory (0: flush on every message)"),
    Key("compression", str, "zstd", choices=COMPRESSIONS, doc="MCAP chunk compression"),
    Key("chunk_size", int, 1 << 20, "byte", nonneg=True,
        doc="uncompressed chunk size, ≥ 1024"),
    Key("fsync", bool, True, doc="fsync after each flush (survives a power loss)"),
    Key("min_free_bytes", int, DEFAULT_MIN_FREE_BYTES, "byte", nonneg=True,
        doc="free space the log's filesystem keeps: a live run does not start below it, its "
            "log stops closed when free space falls below it (0: no floor)"),
)


def parse_logging(table: dict, where: str) -> LoggingSettings:
    """Validate a TOML ``[logging]`` table; ConfigError names ``where`` and the key."""
    t = Table(table, where, "logging")
    values = {k.name: t.get(k.name) for k in LOGGING.keys}
    if not values["directory"]:
        t.fail("logging.directory", "expected a path string, got ''")
    if values["chunk_size"] < 1024:
        t.fail("logging.chunk_size", f"expected >= 1024 bytes, got {values['chunk_size']}")
    t.done()
    return LoggingSettings(**values)
