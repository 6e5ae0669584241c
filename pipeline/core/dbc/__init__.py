"""DBC files for the CAN adapter and a cached loader (cantools)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from pipeline.core.files import read_bytes_limited

#: the shipped database: displacement sensors, truck axle loads, axle detector
BRIDGEID_DBC = str(Path(__file__).with_name("bridgeid.dbc"))


#: Largest DBC file read, bytes: a vehicle network's whole database is a few hundred KiB.
MAX_DBC_BYTES = 16 * 2**20


@lru_cache(maxsize=16)
def _load(path: str, mtime_ns: int):
    import cantools

    # Read here, bounded (pipeline.core.files), rather than by cantools.load_file, which reads
    # any file whole; decoded as load_file does (cp1252, errors replaced, universal newlines).
    raw = read_bytes_limited(path, MAX_DBC_BYTES, "a DBC file")
    text = raw.decode("cp1252", errors="replace").replace("\r\n", "\n").replace("\r", "\n")
    return cantools.database.load_string(text, database_format="dbc", strict=True)


def load_dbc(path: str | Path = BRIDGEID_DBC):
    """Load (and cache, keyed by path and mtime) a DBC file as a cantools Database."""
    p = str(Path(path).resolve())
    return _load(p, Path(p).stat().st_mtime_ns)


# ---- how lost frames of a message are seen -------------------------------------------------

#: the signal taken as a message's frame counter when the site file names none
DEFAULT_COUNTER = "Counter"
#: largest relative difference between a message's stated period and 1 / rate_hz
PERIOD_TOLERANCE = 0.02


class TimingError(ValueError):
    """A message whose lost frames cannot be seen; ``key`` is the channel key to blame
    (``counter``, ``period_ms`` or ``message``)."""

    def __init__(self, key: str, why: str) -> None:
        super().__init__(why)
        self.key = key


@dataclass(frozen=True)
class MessageTiming:
    """How the frames of one sample message are numbered.

    counter: the signal counting the frames (wraps at ``2**counter_bits``), or None;
    period_s: the frame period, s, when there is no counter (from ``period_ms`` or the DBC's
    ``GenMsgCycleTime``, which cantools gives as ``message.cycle_time`` in ms); source: where
    the numbering comes from, for messages (``"counter 'seq'"``, ``"period_ms"``,
    ``"GenMsgCycleTime"``).
    """

    counter: str | None
    counter_bits: int
    period_s: float | None
    source: str


def message_timing(msg, rate_hz: float, counter: str = "",
                   period_ms: float | None = None) -> MessageTiming:
    """The numbering of a cantools message's frames: the named ``counter`` signal, else a
    signal named ``Counter``, else the period (``period_ms``, else the DBC cycle time), which
    must agree with ``rate_hz`` (one sample per frame) within ``PERIOD_TOLERANCE``. Raises
    :class:`TimingError` when the counter is not a signal of the message, when neither a
    counter nor a period is known, or when the period contradicts the rate."""
    signals = {s.name: s for s in msg.signals}
    if counter:
        if counter not in signals:
            raise TimingError("counter", f"no signal {counter!r} in message {msg.name!r} "
                                         f"(signals: {', '.join(sorted(signals))})")
        return MessageTiming(counter, signals[counter].length, None, f"counter {counter!r}")
    if period_ms is None and DEFAULT_COUNTER in signals:
        return MessageTiming(DEFAULT_COUNTER, signals[DEFAULT_COUNTER].length, None,
                             f"counter {DEFAULT_COUNTER!r}")
    key, source, period = "period_ms", "period_ms", period_ms
    if period is None:
        key, source, period = "message", "GenMsgCycleTime", msg.cycle_time or None
    if period is None:
        raise TimingError("message", f"message {msg.name!r} has no counter signal (no "
                                     f"{DEFAULT_COUNTER!r}, no 'counter' key) and no period (no "
                                     "GenMsgCycleTime in the DBC, no 'period_ms' key): lost "
                                     "frames could not be seen")
    expected_ms = 1e3 / rate_hz
    if abs(period / expected_ms - 1.0) > PERIOD_TOLERANCE:
        raise TimingError(key, f"message {msg.name!r}: period {period:g} ms ({source}) "
                               f"contradicts rate_hz = {rate_hz:g} (one sample per frame: "
                               f"{expected_ms:g} ms)")
    return MessageTiming(None, 0, period * 1e-3, source)
