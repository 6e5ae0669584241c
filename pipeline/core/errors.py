"""The project's exception tree: one root, a few branches.

Messages say what was expected, what came, and where (file, row, column, key, channel).
"""

from __future__ import annotations

from pipeline.core.exit_status import CONFIG, LOG_NOT_WRITABLE, PROCESS_LOST


class BridgeidError(Exception):
    """Root of every error this project raises on purpose. ``exit_status``: the command's exit
    status when it ends on this error (:mod:`pipeline.core.exit_status`)."""

    exit_status = CONFIG


class ConfigError(BridgeidError):
    """A site configuration is wrong: names the file, the key and the reason."""


class DataError(BridgeidError):
    """Measured data is wrong: names the file (or channel), the row and the column."""


class IdentifiabilityError(BridgeidError):
    """The requested parameters cannot be identified from the sensors at hand."""


class DeviceError(BridgeidError):
    """An acquisition device failed, went away or spoke something it should not."""


class LogError(BridgeidError):
    """An MCAP log cannot be written or read as expected."""


class LogSpaceError(LogError):
    """The log cannot be written on the live path: its folder cannot be made or written, the
    disk is full or below the free-space floor. Exit status 4."""

    exit_status = LOG_NOT_WRITABLE


class ProcessLostError(BridgeidError):
    """The other process of the acquisition/pipeline pair died or stopped answering. Exit
    status 5."""

    exit_status = PROCESS_LOST


def error_for_status(status: int, message: str) -> BridgeidError:
    """The error a parent raises for a child that ended with ``status`` and said ``message``."""
    return {LOG_NOT_WRITABLE: LogSpaceError, PROCESS_LOST: ProcessLostError}.get(
        status, BridgeidError)(message)
