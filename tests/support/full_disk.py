"""A real file on a simulated full disk, for the tests of the log's writers."""

from __future__ import annotations

import errno
import io
import os
from pathlib import Path


class FullAfter(io.FileIO):
    """A real file whose writes fail with ENOSPC once ``limit`` bytes are in it (simulated full
    disk, like a write(2) on a full filesystem: a short write, then the error)."""

    def __init__(self, path: Path, limit: int) -> None:
        super().__init__(path, "xb")
        self.limit = limit

    def write(self, data) -> int:
        room = self.limit - self.tell()
        if room <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return super().write(bytes(data)[:room])
