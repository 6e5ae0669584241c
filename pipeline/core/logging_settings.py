"""The ``[logging]`` table: where and how the MCAP logs are written (:mod:`pipeline.service.recorder`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from pipeline.core.errors import ConfigError

#: MCAP chunk compressions the recorder offers
COMPRESSIONS = ("lz4", "none", "zstd")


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
    """

    directory: str = "logs"
    rotate_bytes: int = 1 << 30
    rotate_seconds: float = 3600.0
    flush_interval_s: float = 1.0
    compression: str = "zstd"
    chunk_size: int = 1 << 20
    fsync: bool = True


def parse_logging(table: dict, where: str) -> LoggingSettings:
    """Validate a TOML ``[logging]`` table; ConfigError names ``where`` and the key."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: [logging] must be a table, got {type(table).__name__}")
    defaults = LoggingSettings()
    allowed = set(LoggingSettings.__dataclass_fields__)
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"{where}: [logging] unknown key {unknown[0]!r} "
                          f"(allowed: {sorted(allowed)})")

    def number(key: str, integer: bool) -> Any:
        value = table.get(key, getattr(defaults, key))
        ok_types = (int,) if integer else (int, float)
        if isinstance(value, bool) or not isinstance(value, ok_types) or value < 0:
            kind = "a non-negative integer" if integer else "a non-negative number"
            raise ConfigError(f"{where}: [logging] {key}: expected {kind}, got {value!r}")
        return value

    directory = table.get("directory", defaults.directory)
    if not isinstance(directory, str) or not directory:
        raise ConfigError(f"{where}: [logging] directory: expected a path string, got "
                          f"{directory!r}")
    compression = table.get("compression", defaults.compression)
    if compression not in COMPRESSIONS:
        raise ConfigError(f"{where}: [logging] compression: expected one of "
                          f"{sorted(COMPRESSIONS)}, got {compression!r}")
    chunk_size = number("chunk_size", True)
    if chunk_size < 1024:
        raise ConfigError(f"{where}: [logging] chunk_size: expected >= 1024 bytes, "
                          f"got {chunk_size}")
    fsync = table.get("fsync", defaults.fsync)
    if not isinstance(fsync, bool):
        raise ConfigError(f"{where}: [logging] fsync: expected true or false, got {fsync!r}")
    return LoggingSettings(
        directory=directory, rotate_bytes=number("rotate_bytes", True),
        rotate_seconds=float(number("rotate_seconds", False)),
        flush_interval_s=float(number("flush_interval_s", False)),
        compression=compression, chunk_size=chunk_size, fsync=fsync,
    )
