"""Files read whole, bounded before they are read.

Every input bridgeid reads into memory at once (a site file, a DBC, a campaign manifest, a CSV
record, a password file) goes through :func:`read_bytes_limited`: the file is opened without
blocking (a FIFO would otherwise wait for a writer forever), ``fstat`` of the open descriptor
says what it is and how big (no race with a rename between the check and the read), and
anything that is not a regular file is refused: a directory, a FIFO, a socket, a character
device such as ``/dev/zero`` (whose size is 0 and whose content never ends), through a symlink
or not. At most ``limit + 1`` bytes are then read, so a file that grows after the check is
still refused rather than read whole.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from pipeline.core.errors import BridgeidError, ConfigError

__all__ = ["describe_kind", "open_regular", "read_bytes_limited", "read_text_limited"]


def describe_kind(mode: int) -> str:
    """What a file of ``st_mode`` is, in words, for an error message."""
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def open_regular(path: str | os.PathLike, what: str,
                 error: type[BridgeidError] = ConfigError) -> tuple[int, int]:
    """Open ``path`` for reading when it is a regular file: (descriptor, size in bytes).

    Parameters
    ----------
    path : path of the file (a symlink is followed; what it points at is judged).
    what : what the file is for the message, e.g. ``"a site file"``.
    error : the exception class raised.

    Returns
    -------
    (fd, size) : an open descriptor (the caller closes it) and ``st_size`` in bytes.

    Raises
    ------
    error : the file cannot be opened, or is a directory, FIFO, device or socket.
    """
    p = Path(path)
    try:
        # O_NONBLOCK: opening a FIFO without a writer returns at once instead of waiting.
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise error(f"{p}: cannot read {what}: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise error(f"{p}: {describe_kind(st.st_mode)}, expected {what} (a regular file)")
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd, st.st_size


def read_bytes_limited(path: str | os.PathLike, limit: int, what: str,
                       error: type[BridgeidError] = ConfigError, hint: str = "") -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes, checked before reading.

    Parameters
    ----------
    path : the file.
    limit : largest size accepted, bytes.
    what : what the file is for the message, e.g. ``"a site file"``.
    error : the exception class raised.
    hint : what to do about a file too large (default: ``"is this the right file?"``).

    Returns
    -------
    bytes : the whole file.

    Raises
    ------
    error : not a regular file (see :func:`open_regular`), larger than ``limit`` (the message
        gives both sizes), or unreadable.
    """
    p = Path(path)
    fd, size = open_regular(p, what, error)
    with os.fdopen(fd, "rb") as f:
        if size > limit:
            raise error(f"{p}: {size} bytes; {what} has at most {limit} "
                        f"({hint or 'is this the right file?'})")
        try:
            # size + 1, not limit + 1: read(n) allocates n bytes before reading (512 MiB for
            # a CSV record of a few kB, a MemoryError under RLIMIT_AS)
            data = f.read(size + 1)
            if len(data) > size:  # it grew after the check: read on, in steps, to the limit
                parts = [data]
                total = len(data)
                while total <= limit:
                    more = f.read(min(2**20, limit + 1 - total))
                    if not more:
                        break
                    parts.append(more)
                    total += len(more)
                data = b"".join(parts)
        except OSError as exc:
            raise error(f"{p}: cannot read {what}: {exc.strerror}") from None
    if len(data) > limit:  # it grew after the check
        raise error(f"{p}: more than {limit} bytes; {what} has at most {limit}")
    return data


def read_text_limited(path: str | os.PathLike, limit: int, what: str,
                      error: type[BridgeidError] = ConfigError, encoding: str = "utf-8") -> str:
    """:func:`read_bytes_limited` decoded; bytes that are not ``encoding`` are an ``error``
    naming the line and the byte offset, never a ``UnicodeDecodeError``."""
    data = read_bytes_limited(path, limit, what, error)
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as exc:
        name = {"utf-8": "UTF-8", "utf-8-sig": "UTF-8"}.get(encoding, encoding)
        if data[:2] in (b"\xff\xfe", b"\xfe\xff"):
            raise error(f"{Path(path)}: UTF-16 text (it starts with a UTF-16 byte-order mark); "
                        f"{what} must be {name}: save it as {name}") from None
        line = data.count(b"\n", 0, exc.start) + 1
        raise error(f"{Path(path)}: line {line}: byte {data[exc.start]:#04x} at offset "
                    f"{exc.start} is not {name} text ({what} must be {name})") from None
