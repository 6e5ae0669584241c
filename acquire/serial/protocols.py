"""Pure, incremental parsers for the serial sensor protocols (no I/O, no clock).

Each parser turns bytes into raw readings, converts them to SI and checks them::

    parser = make_parser("keyence", {0: Conversion(scale=1e-3)})
    res = parser.feed(chunk)        # any split of the stream gives the same concatenated result
    tail = parser.flush()           # end of stream: a partial line/frame becomes "truncated"

``feed`` returns a :class:`ParseResult`: accepted ``values`` (SI, float64) with their ``heads``
(channel index on the device) and, for protocols with a device clock, ``device_times`` (raw µs
counter); and ``rejects``, each with its reason and the raw bytes. Nothing is dropped silently.

ASCII line protocols (lines end in CR, LF or CRLF; empty lines are ignored; a line longer than
``max_line`` bytes is rejected as ``"overlong"`` with its first ``max_line`` bytes as raw):

``keyence``  ``M<head>,<value>`` e.g. ``M0,+01.3450`` -- head index (0..255) and value in the
             sensor's unit (mm for a Keyence LK head). Over-range readings ``M0,+FFFFFFF`` /
             ``M0,-FFFFFFF`` are rejected as ``"saturated"``; ``M0,XXXXXXXX`` (no valid
             measurement, e.g. no target) as ``"alarm"``.
``plain``    ``D<value>`` e.g. ``D+012.3456``; one channel (head 0).
``plain_ts`` ``T<µs>,D<value>`` e.g. ``T12345678,D+012.3456``; ``<µs>`` is the device's uint32
             microsecond counter (decimal, wraps at 2**32; the adapter unwraps it).

``<value>`` is a decimal number ``[+-]digits[.digits][e[+-]digits]``. ``nan``/``inf`` (or a
number that overflows to inf) is rejected as ``"nonfinite"``; anything else unparseable as
``"malformed"``.

Binary framed protocol ``binary`` (laser rangefinder style), 12 bytes per sample::

    offset size  field
    0      1     sync 0xAA
    1      1     length = 9 (bytes of channel + time + value)
    2      1     channel (head index, uint8)
    3      4     device time, uint32 little-endian, µs (wraps at 2**32)
    7      4     value, int32 little-endian, raw counts (INT32_MAX / INT32_MIN = over-range)
    11     1     CRC-8 over bytes 1..10: polynomial 0x07, init 0x00, no reflection, no final XOR
                 (CRC-8/SMBUS; check value of b"123456789" is 0xF4)

Bytes that are not part of a frame (noise, a false sync) are collected and rejected as one
``"sync"`` reject per run (at most 4096 bytes each). A frame with a bad CRC is rejected as
``"checksum"`` and its 12 bytes are skipped. Over-range counts are ``"saturated"``.

Conversion and checks (all protocols): ``si = raw * scale + offset``; a non-finite result is
``"nonfinite"``; ``si`` outside ``[lo, hi]`` is ``"saturated"``; a head without a conversion is
``"unknown_head"``. Resolution is what the sender transmits: text sends as many decimals as the
device prints, binary one count (= ``scale`` in SI).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

SYNC = 0xAA
FRAME_LEN = 12
PAYLOAD_LEN = 9
INT32_MAX = 2**31 - 1
INT32_MIN = -(2**31)
_JUNK_MAX = 4096


def _crc8_table() -> np.ndarray:
    table = np.zeros(256, dtype=np.uint8)
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ 0x07) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table[i] = c
    return table


CRC8_TABLE = _crc8_table()
_CRC8_LIST = CRC8_TABLE.tolist()


def crc8(data: bytes) -> int:
    """CRC-8/SMBUS (poly 0x07, init 0, no reflection, no final XOR) of ``data``."""
    c = 0
    for b in data:
        c = _CRC8_LIST[c ^ b]
    return c


@dataclass(frozen=True)
class Conversion:
    """raw -> SI for one head: ``si = raw * scale + offset``; valid SI range ``[lo, hi]``."""

    scale: float = 1.0
    offset: float = 0.0
    lo: float = -math.inf
    hi: float = math.inf


@dataclass(frozen=True)
class Reject:
    """One rejected line/frame: ``reason``, the ``raw`` bytes, the head if it could be read, and
    ``index`` = number of accepted values of the same ParseResult that precede it."""

    reason: str
    raw: bytes
    head: int | None = None
    index: int = 0


@dataclass
class ParseResult:
    """Accepted readings (stream order) and rejects of one ``feed``/``flush`` call.

    heads: int64 head index per value; values: float64 SI; device_times: int64 raw µs counter
    per value, or None for protocols without device time.
    """

    heads: np.ndarray
    values: np.ndarray
    device_times: np.ndarray | None
    rejects: list[Reject] = field(default_factory=list)

    @staticmethod
    def concat(parts: list[ParseResult]) -> ParseResult:
        """Join results of consecutive calls (reject indices are shifted accordingly)."""
        rejects: list[Reject] = []
        n = 0
        for p in parts:
            rejects.extend(Reject(r.reason, r.raw, r.head, r.index + n) for r in p.rejects)
            n += p.values.size
        times = None
        if parts and parts[0].device_times is not None:
            times = np.concatenate([p.device_times for p in parts])
        return ParseResult(
            heads=np.concatenate([p.heads for p in parts]) if parts else np.zeros(0, np.int64),
            values=np.concatenate([p.values for p in parts]) if parts else np.zeros(0),
            device_times=times, rejects=rejects,
        )


class Parser:
    """Base of the incremental parsers: holds the per-head conversions and the SI checks."""

    protocol = ""
    has_device_time = False

    def __init__(self, conversions: Mapping[int, Conversion], max_line: int = 256) -> None:
        self.conversions = dict(conversions)
        self.max_line = int(max_line)

    def feed(self, data: bytes) -> ParseResult:  # pragma: no cover - abstract
        raise NotImplementedError

    def flush(self) -> ParseResult:  # pragma: no cover - abstract
        raise NotImplementedError

    def reset(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _finish(self, heads: list[int] | np.ndarray, raw: list[float] | np.ndarray,
                times: list[int] | np.ndarray | None, raws: list[bytes] | None,
                pre: list[tuple[int, Reject]], raw_of=None) -> ParseResult:
        """Convert candidate readings to SI, reject bad ones and order all rejects.

        ``pre`` holds parse-level rejects as (number of candidates before it, Reject);
        ``raws[i]`` (or ``raw_of(i)``) gives the raw bytes of candidate ``i`` for rejects.
        """
        h = np.asarray(heads, dtype=np.int64)
        x = np.asarray(raw, dtype=np.float64)
        t = None if times is None else np.asarray(times, dtype=np.int64)
        si = np.empty_like(x)
        reason = np.zeros(x.size, dtype=np.int8)  # 0 ok, 1 unknown head, 2 nonfinite, 3 saturated
        known = np.zeros(x.size, dtype=bool)
        for head, conv in self.conversions.items():
            m = h == head
            if not m.any():
                continue
            known |= m
            with np.errstate(over="ignore", invalid="ignore"):
                v = x[m] * conv.scale + conv.offset
            si[m] = v
            r = np.zeros(v.size, dtype=np.int8)
            r[~((v >= conv.lo) & (v <= conv.hi))] = 3
            r[~np.isfinite(v)] = 2
            reason[m] = r
        reason[~known] = 1
        bad = np.flatnonzero(reason)
        if bad.size == 0 and not pre:
            return ParseResult(h, si, t, [])
        keyed: list[tuple[float, Reject]] = []
        names = {1: "unknown_head", 2: "nonfinite", 3: "saturated"}
        for c in bad.tolist():
            rawb = raws[c] if raws is not None else raw_of(c)
            keyed.append((c, Reject(names[int(reason[c])], rawb, int(h[c]), 0)))
        for pos, rej in pre:
            keyed.append((pos - 0.5, rej))
        keyed.sort(key=lambda kr: kr[0])
        good = reason == 0
        # index = accepted values before the reject = candidates before it minus bad ones before
        bad_sorted = bad  # already ascending
        rejects = []
        for key, rej in keyed:
            cands_before = math.ceil(key) if key != int(key) else int(key)
            n_bad_before = int(np.searchsorted(bad_sorted, cands_before, side="left"))
            rejects.append(Reject(rej.reason, rej.raw, rej.head, cands_before - n_bad_before))
        return ParseResult(h[good], si[good], None if t is None else t[good], rejects)


# ---- ASCII line protocols -------------------------------------------------------------------

_NUM = rb"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?"
_SAT = re.compile(rb"[+-]?F{4,}")
_ALARM = re.compile(rb"X{4,}")
_NONFIN = re.compile(rb"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)
_NUM_RE = re.compile(_NUM)


class LineParser(Parser):
    """ASCII line protocols (``keyence``, ``plain``, ``plain_ts``); see the module docstring."""

    def __init__(self, protocol: str, conversions: Mapping[int, Conversion],
                 max_line: int = 256) -> None:
        super().__init__(conversions, max_line)
        if protocol == "keyence":
            self._fast = re.compile(rb"M(\d{1,3}),(" + _NUM + rb")")
            self._loose = re.compile(rb"M(\d{1,3}),(.*)", re.DOTALL)
        elif protocol == "plain":
            self._fast = re.compile(rb"D(" + _NUM + rb")")
            self._loose = re.compile(rb"D(.*)", re.DOTALL)
        elif protocol == "plain_ts":
            self._fast = re.compile(rb"T(\d{1,10}),D(" + _NUM + rb")")
            self._loose = re.compile(rb"T(\d{1,10}),D(.*)", re.DOTALL)
        else:
            raise ValueError(f"unknown line protocol {protocol!r}")
        self.protocol = protocol
        self.has_device_time = protocol == "plain_ts"
        self._partial = b""
        self._discarding = False  # inside an overlong line, dropping bytes until its end

    def reset(self) -> None:
        self._partial = b""
        self._discarding = False

    def feed(self, data: bytes) -> ParseResult:
        data = self._partial + bytes(data)
        lines = data.replace(b"\r", b"\n").split(b"\n")
        self._partial = lines.pop()
        return self._parse(lines)

    def flush(self) -> ParseResult:
        partial, self._partial = self._partial, b""
        discarding, self._discarding = self._discarding, False
        pre: list[tuple[int, Reject]] = []
        if partial and not discarding:
            pre.append((0, Reject("truncated", partial, None)))
        return self._finish([], [], [] if self.has_device_time else None, [], pre)

    def _parse(self, lines: list[bytes]) -> ParseResult:
        heads: list[int] = []
        vals: list[float] = []
        times: list[int] | None = [] if self.has_device_time else None
        raws: list[bytes] = []
        pre: list[tuple[int, Reject]] = []
        fast = self._fast.fullmatch
        max_line = self.max_line
        proto = self.protocol
        if self._discarding and lines:
            # the overlong line already rejected ends here
            lines[0] = b""
            self._discarding = False
        for line in lines:
            if not line:
                continue
            m = fast(line)
            if m is not None and len(line) <= max_line:
                if proto == "keyence":
                    heads.append(int(m[1]))
                    vals.append(float(m[2]))
                elif proto == "plain":
                    heads.append(0)
                    vals.append(float(m[1]))
                else:
                    heads.append(0)
                    times.append(int(m[1]))  # type: ignore[union-attr]
                    vals.append(float(m[2]))
                raws.append(line)
                continue
            rej = self._classify(line)
            pre.append((len(vals), rej))
        # a partial line already longer than max_line cannot become valid: reject it now (the
        # same reject a one-shot parse gives), then drop the rest of it when it ends
        if len(self._partial) > max_line and not self._discarding:
            pre.append((len(vals), Reject("overlong", self._partial[:max_line], None)))
            self._partial = b""
            self._discarding = True
        elif self._discarding:
            self._partial = b""
        return self._finish(heads, vals, times, raws, pre)

    def _classify(self, line: bytes) -> Reject:
        """Reason for a line the fast pattern did not accept (the rare path)."""
        if len(line) > self.max_line:
            return Reject("overlong", line[:self.max_line], None)
        m = self._loose.fullmatch(line)
        if m is None:
            return Reject("malformed", line, None)
        head = int(m[1]) if self.protocol == "keyence" else 0
        value = m[m.lastindex]
        if _SAT.fullmatch(value):
            return Reject("saturated", line, head)
        if _ALARM.fullmatch(value):
            return Reject("alarm", line, head)
        if _NONFIN.fullmatch(value):
            return Reject("nonfinite", line, head)
        return Reject("malformed", line, head)


# ---- binary framed protocol -----------------------------------------------------------------

_TIME_DT = np.dtype("<u4")
_VALUE_DT = np.dtype("<i4")


class JunkRuns:
    """Binary parsers' state: a partial frame (``_buf``) and bytes outside any frame, rejected as
    one ``"sync"`` reject per run of ≤ ``_JUNK_MAX`` bytes before the ``position``-th value."""

    _buf: bytes
    _junk: bytearray

    def reset(self) -> None:
        """Forget a partial frame and the junk collected (after a reconnect)."""
        self._buf = b""
        self._junk = bytearray()

    def _add_junk(self, data: bytes, pre: list[tuple[int, Reject]], position: int) -> None:
        self._junk += data
        while len(self._junk) >= _JUNK_MAX:
            pre.append((position, Reject("sync", bytes(self._junk[:_JUNK_MAX]), None)))
            del self._junk[:_JUNK_MAX]

    def _flush_junk(self, pre: list[tuple[int, Reject]], position: int) -> None:
        if self._junk:
            pre.append((position, Reject("sync", bytes(self._junk), None)))
            self._junk = bytearray()


class BinaryParser(JunkRuns, Parser):
    """12-byte framed binary protocol with CRC-8 (layout in the module docstring)."""

    protocol = "binary"
    has_device_time = True

    def __init__(self, conversions: Mapping[int, Conversion], max_line: int = 256) -> None:
        super().__init__(conversions, max_line)
        self.reset()

    def feed(self, data: bytes) -> ParseResult:
        buf = self._buf + bytes(data)
        heads: list[np.ndarray] = []
        raw: list[np.ndarray] = []
        times: list[np.ndarray] = []
        frames: list[np.ndarray] = []  # decoded frame rows, for the raw bytes of value rejects
        pre: list[tuple[int, Reject]] = []
        ncand = 0
        pos = 0
        end = len(buf)
        while pos < end:
            if buf[pos] != SYNC:
                j = buf.find(b"\xaa", pos)
                j = end if j < 0 else j
                self._add_junk(buf[pos:j], pre, ncand)
                pos = j
                continue
            n = (end - pos) // FRAME_LEN
            if n == 0:
                break  # a frame's start: wait for the rest of it
            arr = np.frombuffer(buf, dtype=np.uint8, count=n * FRAME_LEN, offset=pos)
            arr = arr.reshape(n, FRAME_LEN)
            ok = (arr[:, 0] == SYNC) & (arr[:, 1] == PAYLOAD_LEN)
            crc = np.zeros(n, dtype=np.uint8)
            for col in range(1, FRAME_LEN - 1):
                crc = CRC8_TABLE[crc ^ arr[:, col]]
            ok &= crc == arr[:, FRAME_LEN - 1]
            k = n if ok.all() else int(np.argmin(ok))
            if k:
                self._flush_junk(pre, ncand)
                good = arr[:k]
                heads.append(good[:, 2].astype(np.int64))
                times.append(np.ascontiguousarray(good[:, 3:7]).view(_TIME_DT).ravel()
                             .astype(np.int64))
                counts = np.ascontiguousarray(good[:, 7:11]).view(_VALUE_DT).ravel()
                raw.append(np.where((counts == INT32_MAX) | (counts == INT32_MIN), np.inf,
                                    counts.astype(np.float64)))
                frames.append(good.copy())
                ncand += k
                pos += k * FRAME_LEN
                continue
            # the frame at pos is bad
            if buf[pos + 1] != PAYLOAD_LEN:
                self._add_junk(buf[pos:pos + 1], pre, ncand)  # a false sync byte
                pos += 1
                continue
            self._flush_junk(pre, ncand)
            frame = buf[pos:pos + FRAME_LEN]
            pre.append((ncand, Reject("checksum", frame, None)))
            pos += FRAME_LEN
        self._buf = buf[pos:]
        all_frames = np.concatenate(frames) if frames else np.zeros((0, FRAME_LEN), np.uint8)
        res = self._finish(
            np.concatenate(heads) if heads else np.zeros(0, np.int64),
            np.concatenate(raw) if raw else np.zeros(0),
            np.concatenate(times) if times else np.zeros(0, np.int64),
            None, pre, raw_of=lambda i: all_frames[i].tobytes(),
        )
        # over-range counts were mapped to inf so that they fail the checks; report them as such
        res.rejects = [
            Reject("saturated", r.raw, r.head, r.index) if r.reason == "nonfinite"
            and len(r.raw) == FRAME_LEN and _is_overrange(r.raw) else r
            for r in res.rejects
        ]
        return res

    def flush(self) -> ParseResult:
        pre: list[tuple[int, Reject]] = []
        self._flush_junk(pre, 0)
        if self._buf:
            pre.append((0, Reject("truncated", self._buf, None)))
        self._buf = b""
        return self._finish([], [], [], [], pre)



def _is_overrange(frame: bytes) -> bool:
    value = int.from_bytes(frame[7:11], "little", signed=True)
    return value in (INT32_MAX, INT32_MIN)


def encode_frame(channel: int, device_us: int, counts: int) -> bytes:
    """One binary frame (used by the simulator and tests)."""
    body = bytes([PAYLOAD_LEN, channel & 0xFF]) + (device_us % 2**32).to_bytes(4, "little") + \
        int(counts).to_bytes(4, "little", signed=True)
    return bytes([SYNC]) + body + bytes([crc8(body)])


def make_parser(protocol: str, conversions: Mapping[int, Conversion],
                max_line: int = 256) -> Parser:
    """Parser for ``protocol`` (``keyence``, ``plain``, ``plain_ts``, ``binary``)."""
    if protocol == "binary":
        return BinaryParser(conversions, max_line)
    return LineParser(protocol, conversions, max_line)
