"""Files a site file names (dbc, eds, key and certificate files): a relative path means the
folder of the site file, whichever directory a command runs in."""

from __future__ import annotations

import os


def site_relative(value: str, where: str) -> str:
    """``value`` as an absolute path when it is relative to the site file ``where``.

    A site text without a file (``where`` like ``"<embedded demo.toml>"``) keeps a relative
    path as it is: relative to the working directory.
    """
    if os.path.isabs(value) or not where or where.startswith("<"):
        return value
    return os.path.join(os.path.dirname(os.path.abspath(where)), value)
