"""A simulated serial sensor on a real pty, speaking the protocols of ``serial_protocols.py``.

``SimulatedSerialSensor`` opens ``os.openpty()``, puts the slave in raw mode and exposes its path
(``port_path``) for :class:`~acquire.serial.adapter.SerialAdapter` to open like a USB-serial
device. A writer thread sends the protocol's encoding of the SI values it was given, as fast as
the pty accepts (``pace=None``) or paced at ``pace`` × real time: sample ``i`` leaves at
``i / (rate_hz · pace)`` s of host time after the start (``started_ns``, wall clock), when it is
taken, plus a delay (a USB-serial bridge's latency timer, a busy device): seeded uniform in [0,
``latency_s``], or each sample's own where ``latency_s`` is a sequence; in order (the line is a
FIFO: a sample waits for the one before it). ``close()`` closes the master:
to the adapter that is exactly an unplugged device (its read raises ``SerialException``, later
``OSError(EIO)``). The master fd is non-inheritable (``os.openpty`` default); a process that forks
a child while a sensor is open must close the master copy in the child, or the hang-up is never
seen.

Encoding (``si = raw * scale + offset`` inverted): ``raw = (si - offset) / scale``. Resolution is
that of the protocol: text sends ``decimals`` decimals of ``raw`` (resolution ``10**-decimals *
scale`` in SI), binary one int32 count (``scale`` in SI). NaN is sent as the device's "no valid
reading" (``XXXXXXXX`` / ``nan``), ±inf and out-of-range counts as over-range. Noise, offsets and
drift are not added here: the caller's values are sent as they are.

Device time (``plain_ts``, ``binary``): sample ``i`` carries ``(start_us + round(i * 1e6 /
rate_hz)) mod 2**32`` µs.

Faults, replacing sample ``i`` (row ``i``, first column, for multi-head sensors) -- ``faults={i:
kind}``: ``"malformed"`` (text: a garbled line -- for ``ascii`` its first digit becomes ``#``;
binary and frames: three junk bytes instead of the frame), ``"drop_byte"`` (frames: the frame's
middle byte is lost),
``"checksum"`` (binary: wrong CRC), ``"drop"`` (the sample is not sent), ``"time_ahead"`` /
``"time_back"`` (protocols with device time: sample ``i`` carries a device time
``TIME_JUMP_US`` later / earlier than it should, a glitching device clock; the rows of a
multi-head sensor share the jump).
"""

from __future__ import annotations

import errno
import fcntl
import os
import select
import struct
import termios
import time
from collections.abc import Mapping, Sequence

import numpy as np

from acquire.serial.adapter import SerialAdapter
from acquire.serial.frames import encode_frames
from acquire.serial.protocols import (
    CRC8_TABLE,
    FRAME_LEN,
    INT32_MAX,
    INT32_MIN,
    PAYLOAD_LEN,
    SYNC,
)
from acquire.sim_device import SimulatedDevice, close_fds, open_raw_pty, require_signals
from pipeline.core.errors import ConfigError
from pipeline.core.site.serial_formats import AsciiFormat, FrameFormat, number_text, sim_record

#: pty packet mode (Linux): the master reads a status byte when the slave flushes its input
_TIOCPKT = getattr(termios, "TIOCPKT", 0x5420)
_TIOCPKT_FLUSHREAD = getattr(termios, "TIOCPKT_FLUSHREAD", 0x01)
_FAULTS = ("malformed", "checksum", "drop", "drop_byte", "time_ahead", "time_back")
#: size of a simulated device-clock glitch (``time_ahead`` / ``time_back``), µs
TIME_JUMP_US = 1_000_000


def _per_column(x: float | Sequence[float], k: int, what: str) -> list[float]:
    if isinstance(x, (int, float)):
        return [float(x)] * k
    out = [float(v) for v in x]
    if len(out) != k:
        raise ValueError(f"{what}: expected {k} values (one per column), got {len(out)}")
    return out


def encode_samples(values: np.ndarray, rate_hz: float, protocol: str,
                   heads: Sequence[int], scale: Sequence[float], offset: Sequence[float],
                   decimals: int = 4, start_us: int = 0,
                   faults: Mapping[int, str] | None = None,
                   fmt: AsciiFormat | FrameFormat | None = None) -> tuple[bytes, np.ndarray]:
    """Encode ``values`` (n × k, SI) -> (stream bytes, byte offset where each row ends);
    ``fmt``: the description of an ``ascii``/``frame``/``optoncdt`` device."""
    n, k = values.shape
    faults = dict(faults or {})
    raw = (values - np.asarray(offset)) / np.asarray(scale)
    t_us = start_us + np.round(np.arange(n) * 1e6 / rate_hz).astype(np.int64)
    for i, kind in list(faults.items()):
        if kind in ("time_ahead", "time_back"):
            if protocol not in ("plain_ts", "binary") and not (
                    isinstance(fmt, AsciiFormat) and fmt.timestamp_group is not None):
                raise ValueError(f"fault {kind!r} needs a protocol with device time")
            t_us[i] += TIME_JUMP_US if kind == "time_ahead" else -TIME_JUMP_US
            del faults[i]  # the sample itself is sent intact
    if isinstance(fmt, AsciiFormat):
        return _encode_ascii(fmt, raw, t_us, heads, decimals, faults)
    if isinstance(fmt, FrameFormat):
        return _encode_frame(fmt, raw, heads, faults)
    t_us %= 2**32
    if protocol == "binary":
        return _encode_binary(raw, t_us, heads, faults)
    pieces: list[bytes] = []
    ends = np.empty(n, dtype=np.int64)
    total = 0
    width = decimals + 4
    for i in range(n):
        row: list[bytes] = []
        for j in range(k):
            v = raw[i, j]
            if np.isnan(v):
                txt = "XXXXXXXX" if protocol == "keyence" else "nan"
            elif np.isinf(v):
                txt = ("+" if v > 0 else "-") + "FFFFFFF"
            else:
                txt = f"{v:+0{width}.{decimals}f}"
            if protocol == "keyence":
                line = f"M{heads[j]},{txt}\r"
            elif protocol == "plain":
                line = f"D{txt}\r\n"
            elif protocol == "plain_ts":
                line = f"T{t_us[i]},D{txt}\r\n"
            else:
                raise ValueError(f"unknown protocol {protocol!r}")
            b = line.encode("ascii")
            if j == 0 and i in faults:
                kind = faults[i]
                if kind == "drop":
                    b = b""
                elif kind == "malformed":
                    b = b[:2] + b"#" + b[3:]  # garble a character, keep the terminator
                else:
                    raise ValueError(f"fault {kind!r} needs the binary protocol")
            row.append(b)
        rb = b"".join(row)
        pieces.append(rb)
        total += len(rb)
        ends[i] = total
    return b"".join(pieces), ends


def _join(rows: list[bytes]) -> tuple[bytes, np.ndarray]:
    ends = np.cumsum([len(r) for r in rows], dtype=np.int64) if rows else np.zeros(0, np.int64)
    return b"".join(rows), ends


def _encode_ascii(fmt: AsciiFormat, raw: np.ndarray, t_us: np.ndarray, heads: Sequence[int],
                  decimals: int, faults: Mapping[int, str]) -> tuple[bytes, np.ndarray]:
    """One ``sim_format`` record per row; ``{k}`` = head k's raw value, ``{t}`` = device s."""
    if not fmt.sim_format:
        raise ConfigError("an ascii device is simulated by its sim_format, which this one lacks "
                          "(e.g. sim_format = \"{0} mm\\r\\n\")")
    rows: list[bytes] = []
    for i in range(raw.shape[0]):
        texts = [""] * raw.shape[1]
        for j, h in enumerate(heads):
            texts[h] = number_text(float(raw[i, j]), decimals, fmt.decimal)
        b = sim_record(fmt, texts, number_text(t_us[i] / 1e6, 6, fmt.decimal)).encode("utf-8")
        kind = faults.get(i)
        if kind == "drop":
            b = b""
        elif kind == "malformed":
            d = next(k for k, c in enumerate(b) if 0x30 <= c <= 0x39)
            b = b[:d] + b"#" + b[d + 1:]  # garble the first digit, keep the terminator
        elif kind is not None:
            raise ValueError(f"fault {kind!r} is not one of an ascii device")
        rows.append(b)
    return _join(rows)


def _frame_counts(fmt: FrameFormat, raw: np.ndarray) -> np.ndarray:
    """Device-unit values -> the integer fields that carry them (NaN/inf -> an error code
    above ``error_above`` where the field has one, else clipped to the field's range)."""
    out = np.empty(raw.shape, dtype=np.int64)
    for k, f in enumerate(fmt.fields):
        total = fmt.data_bits * f.width
        lo, hi = (-(1 << (total - 1)), (1 << (total - 1)) - 1) if f.signed else (0, (1 << total) - 1)
        top = hi if f.error_above is None else min(hi, f.error_above)
        with np.errstate(invalid="ignore"):
            x = np.round((raw[:, k] - f.zero) / f.factor)
        bad = ~np.isfinite(x)
        x = np.clip(np.nan_to_num(x, nan=0.0, posinf=top, neginf=lo), lo, top)
        if f.error_above is not None:
            x = np.where(bad, min(hi, f.error_above + 1), x)
        out[:, k] = x.astype(np.int64)
    return out


def _encode_frame(fmt: FrameFormat, raw: np.ndarray, heads: Sequence[int],
                  faults: Mapping[int, str]) -> tuple[bytes, np.ndarray]:
    by_field = np.zeros((raw.shape[0], len(fmt.fields)))
    for j, h in enumerate(heads):
        by_field[:, h] = raw[:, j]
    frames = encode_frames(fmt, _frame_counts(fmt, by_field))
    rows = [f.tobytes() for f in frames]
    for i, kind in faults.items():
        b = rows[i]
        if kind == "drop":
            b = b""
        elif kind == "drop_byte":
            b = b[:fmt.length // 2] + b[fmt.length // 2 + 1:]  # one byte lost on the line
        elif kind == "malformed":
            b = b"\x55\x13\x37"
        elif kind == "checksum" and fmt.checksum_width:
            b = b[:-1] + bytes([b[-1] ^ 0x5A])
        else:
            raise ValueError(f"fault {kind!r} is not one of this frame device")
        rows[i] = b
    return _join(rows)


def _encode_binary(raw: np.ndarray, t_us: np.ndarray, heads: Sequence[int],
                   faults: Mapping[int, str]) -> tuple[bytes, np.ndarray]:
    n, k = raw.shape
    frames = np.zeros((n, k, FRAME_LEN), dtype=np.uint8)
    frames[:, :, 0] = SYNC
    frames[:, :, 1] = PAYLOAD_LEN
    frames[:, :, 2] = np.asarray(heads, dtype=np.uint8)
    frames[:, :, 3:7] = t_us.astype("<u4").view(np.uint8).reshape(n, 1, 4)
    with np.errstate(invalid="ignore"):
        r = np.round(raw)
        counts = np.where(np.isnan(r), INT32_MIN, np.clip(np.nan_to_num(r), INT32_MIN + 1,
                                                          INT32_MAX - 1))
        counts = np.where(np.isinf(r), np.where(r > 0, INT32_MAX, INT32_MIN), counts)
    frames[:, :, 7:11] = counts.astype("<i4").view(np.uint8).reshape(n, k, 4)
    crc = np.zeros((n, k), dtype=np.uint8)
    for col in range(1, FRAME_LEN - 1):
        crc = CRC8_TABLE[crc ^ frames[:, :, col]]
    frames[:, :, FRAME_LEN - 1] = crc
    if not faults:
        ends = np.arange(1, n + 1, dtype=np.int64) * (k * FRAME_LEN)
        return frames.tobytes(), ends
    pieces: list[bytes] = []
    ends = np.empty(n, dtype=np.int64)
    total = 0
    for i in range(n):
        row = frames[i].copy()
        b = row.tobytes()
        if i in faults:
            kind = faults[i]
            first = row[0].tobytes()
            if kind == "checksum":
                first = first[:-1] + bytes([first[-1] ^ 0x5A])
            elif kind == "malformed":
                first = b"\x55\x13\x37"
            elif kind == "drop":
                first = b""
            else:
                raise ValueError(f"unknown fault {kind!r} (expected one of {_FAULTS})")
            b = first + row[1:].tobytes()
        pieces.append(b)
        total += len(b)
        ends[i] = total
    return b"".join(pieces), ends


class SimulatedSerialSensor(SimulatedDevice):
    """A serial sensor on a pty (see the module docstring).

    values: (n,) or (n, k) SI samples, column j from head ``heads[j]`` (default 0..k-1);
    rate_hz: sample rate, Hz (device time and pacing); protocol: ``keyence`` | ``plain`` |
    ``plain_ts`` | ``binary`` | ``ascii`` | ``frame`` | ``optoncdt`` (the last three with ``fmt``,
the device's description); pace: None = as fast as possible, else × real time; scale, offset:
    raw -> SI of the device (per column or one for all); decimals: decimals sent (text);
    start_us: device counter of sample 0; faults: ``{row: kind}``, kinds in the module docstring;
    latency_s, seed: the paced samples' delays (host s, a bound or one per sample, see the
    module docstring) and the seed of a bound's draws;
    wait_for_open: once started, send nothing until a reader has opened the port (for a
    process that opens it by path, e.g. ``bridgeid live``, whose open would flush what came
    before).
    """

    def __init__(self, values: np.ndarray, rate_hz: float, protocol: str = "keyence",
                 pace: float | None = None, *, heads: Sequence[int] | None = None,
                 scale: float | Sequence[float] = 1e-3, offset: float | Sequence[float] = 0.0,
                 decimals: int = 4, start_us: int = 0,
                 faults: Mapping[int, str] | None = None,
                 fmt: AsciiFormat | FrameFormat | None = None,
                 wait_for_open: bool = False, latency_s: float | Sequence[float] = 0.0,
                 seed: int = 0) -> None:
        v = np.asarray(values, dtype=np.float64)
        if v.ndim == 1:
            v = v[:, None]
        if v.ndim != 2:
            raise ValueError(f"values must be 1-D or 2-D, got shape {v.shape}")
        k = v.shape[1]
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        if pace is not None and not pace > 0:
            raise ValueError(f"pace must be > 0 or None, got {pace}")
        self.rate_hz = float(rate_hz)
        self.protocol = protocol
        self.pace = pace
        self.heads = list(heads) if heads is not None else list(range(k))
        if len(self.heads) != k:
            raise ValueError(f"heads: expected {k}, got {len(self.heads)}")
        self._data, self._ends = encode_samples(
            v, rate_hz, protocol, self.heads, _per_column(scale, k, "scale"),
            _per_column(offset, k, "offset"), decimals, start_us, faults, fmt)
        self.n_samples = v.shape[0]
        if np.ndim(latency_s) == 0:
            delay = np.random.default_rng(seed).uniform(0.0, float(latency_s), self.n_samples)
        else:
            delay = np.asarray(latency_s, dtype=np.float64)
            if delay.shape != (self.n_samples,):
                raise ValueError(f"latency_s: expected {self.n_samples} delays, got {delay.shape}")
        if not np.all(delay >= 0):
            raise ValueError("latency_s must be >= 0")
        if pace is not None:
            taken = np.arange(self.n_samples) / (self.rate_hz * pace)
            self._leaves_s = np.maximum.accumulate(taken + delay)  # host s after the start
        self.started_ns: int | None = None  # wall-clock time of the start (sample 0 taken)
        self._master, self._slave, self.port_path = open_raw_pty()
        self.wait_for_open = wait_for_open
        if wait_for_open:
            fcntl.ioctl(self._master, _TIOCPKT, struct.pack("i", 1))
        self.thread_name = f"sim-serial {self.port_path}"
        self.bytes_written = 0
        self._init_device()

    def _release(self) -> None:
        close_fds(self._master, self._slave)  # the adapter sees an unplugged device

    def _wait_opened(self) -> bool:
        """Wait until a reader opens the port: pyserial flushes the port's input when it opens
        it, which packet mode reports to the master as TIOCPKT_FLUSHREAD. False if closed."""
        while not self._stop.is_set():
            readable, _, _ = select.select([self._master], [], [], 0.05)
            if not readable:
                continue
            try:
                packet = os.read(self._master, 4096)
            except BlockingIOError:
                continue
            if packet and packet[0] & _TIOCPKT_FLUSHREAD:
                return True
        return False

    def _run(self) -> None:
        data = memoryview(self._data)
        total = len(data)
        try:
            if self.wait_for_open and not self._wait_opened():
                return
            t_start = self._wait_for_start()
            if t_start is None:
                return
            self.started_ns = time.time_ns() - round((time.monotonic() - t_start) * 1e9)
            while self.bytes_written < total and not self._stop.is_set():
                limit = total
                if self.pace is not None:
                    now = time.monotonic() - t_start
                    due = int(np.searchsorted(self._leaves_s, now, side="right"))
                    limit = int(self._ends[due - 1]) if due else 0
                    if limit <= self.bytes_written:
                        # pacing: wait for the next sample's time (not synchronisation)
                        self._stop.wait(min(0.01, max(0.0, self._leaves_s[due] - now)))
                        continue
                _, writable, _ = select.select([], [self._master], [], 0.05)
                if not writable:
                    continue
                end = min(limit, self.bytes_written + 65536)
                try:
                    self.bytes_written += os.write(self._master, data[self.bytes_written:end])
                except BlockingIOError:
                    continue
        except OSError as exc:
            if exc.errno not in (errno.EBADF, errno.EIO):
                self.error = exc
        finally:
            self.done.set()


class SimSerialAdapter(SerialAdapter):
    """Registry kind ``sim_serial``: a :class:`SimulatedSerialSensor` fed with ``signals``
    (channel -> SI values, all the same length), read through the real :class:`SerialAdapter`.

    Each ``open()`` starts a fresh simulated sensor (the signals replay from the start) and
    ``close()`` closes it. Text protocols send 9 decimals of the raw unit. ``faults`` (``{sample
    index: kind}``, see the module docstring) are injected into every run of the sensor.
    """

    kind = "sim_serial"

    def __init__(self, spec, signals: Mapping[str, np.ndarray],  # type: ignore[no-untyped-def]
                 faults: Mapping[int, str] | None = None) -> None:
        super().__init__(spec)
        self.faults = dict(faults or {})
        signals = require_signals(spec, signals)
        cols = [np.asarray(signals[ch.name], dtype=np.float64) for ch in spec.channels]
        if len({c.shape for c in cols}) != 1 or cols[0].ndim != 1:
            raise ConfigError(f"device {spec.id!r}: signals must be 1-D arrays of one length")
        self._values = np.stack(cols, axis=1)
        self.sensor: SimulatedSerialSensor | None = None

    def _open_device(self) -> None:
        spec = self.spec
        self.sensor = SimulatedSerialSensor(
            self._values, spec.rate_hz, spec.protocol, spec.pace,
            heads=[ch.head for ch in spec.channels], scale=[ch.scale for ch in spec.channels],
            offset=[ch.offset for ch in spec.channels], decimals=9, faults=self.faults,
            fmt=spec.serial_format)
        import serial

        try:
            self._ser = serial.Serial(self.sensor.port_path, spec.baudrate, timeout=0,
                                      exclusive=True)
        except BaseException:
            self.sensor.close()
            raise
        self.port_opened = self.sensor.port_path
        # only now: pyserial flushes the input buffer when it opens the port
        self.sensor.start()

    def _host_seconds_per_second(self) -> float:
        # The sensor sends rate_hz × pace samples per host second, or as fast as the pty takes
        # them (pace None), when the first read's samples were all sent at about the same time.
        return 1.0 / self.spec.pace if self.spec.pace else 0.0

    def _close_device(self) -> None:
        try:
            super()._close_device()
        finally:
            if self.sensor is not None:
                self.sensor.close()
