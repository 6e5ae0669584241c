"""The project's exception tree: one root, a few branches.

Messages say what was expected, what came, and where (file, row, column, key, channel).
"""

from __future__ import annotations


class BridgeidError(Exception):
    """Root of every error this project raises on purpose."""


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
