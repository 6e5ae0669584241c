"""Fixed-length binary frames described in the site file (``frame``) and their presets
(``optoncdt``): a pure, incremental parser with the interface of ``acquire/serial/protocols.py``.

The description (sync bytes, per-byte flag bits, fields, checksum) and the presets are in
``pipeline/core/site/serial_formats.py``. A frame is valid when its sync bytes and every byte's flag
bits are as described and its checksum matches. Valid frames are decoded many at a time
(numpy); a candidate value per field (head = field index) is ``raw · factor + zero`` in the
device's unit, then converted and checked like every protocol.

Resynchronisation: at a byte where no valid frame starts, the parser moves on by one byte; the
bytes skipped are collected and rejected as one ``"sync"`` reject per run (at most 4096 bytes
each), so a lost byte costs the frame it was in, and the flag bits (or sync bytes) find the next
frame. A frame whose sync and flags are right but whose checksum is wrong is rejected as
``"checksum"`` and skipped whole. A raw value above a field's ``error_above`` is a device error
code: ``"alarm"``. At the end of the stream, bytes that could still begin a frame are
``"truncated"``; others are ``"sync"``. Any split of the stream gives the same result.
"""

from __future__ import annotations

import bisect
from collections.abc import Mapping

import numpy as np

from acquire.serial.protocols import (
    CRC8_TABLE,
    Conversion,
    JunkRuns,
    Parser,
    ParseResult,
    Reject,
)
from pipeline.core.site.serial_formats import FrameFormat


def _crc16_table() -> np.ndarray:
    table = np.zeros(256, dtype=np.uint16)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0xA001 if c & 1 else c >> 1
        table[i] = c
    return table


CRC16_TABLE = _crc16_table()
_CRC8 = CRC8_TABLE.tolist()
_CRC16 = CRC16_TABLE.tolist()


def _checksum_scalar(kind: str, body: bytes) -> int:
    """:func:`checksum_of` for one frame's covered bytes."""
    if kind == "xor":
        c = 0
        for b in body:
            c ^= b
        return c
    if kind == "sum8":
        return sum(body) % 256
    if kind == "crc8":
        c = 0
        for b in body:
            c = _CRC8[c ^ b]
        return c
    c = 0xFFFF
    for b in body:
        c = (c >> 8) ^ _CRC16[(c ^ b) & 0xFF]
    return c


def checksum_of(kind: str, rows: np.ndarray) -> np.ndarray:
    """Checksum per row of ``rows`` (n × m uint8): xor, sum8, crc8 (SMBUS), crc16_modbus."""
    if kind == "xor":
        return np.bitwise_xor.reduce(rows, axis=1) if rows.shape[1] else np.zeros(len(rows))
    if kind == "sum8":
        return rows.sum(axis=1, dtype=np.int64) % 256
    if kind == "crc8":
        crc = np.zeros(len(rows), dtype=np.uint8)
        for col in range(rows.shape[1]):
            crc = CRC8_TABLE[crc ^ rows[:, col]]
        return crc
    crc16 = np.full(len(rows), 0xFFFF, dtype=np.uint16)
    for col in range(rows.shape[1]):
        crc16 = (crc16 >> 8) ^ CRC16_TABLE[(crc16 ^ rows[:, col]) & 0xFF]
    return crc16


def encode_frames(fmt: FrameFormat, raw: np.ndarray) -> np.ndarray:
    """Frames (n × length uint8) carrying the integer field values ``raw`` (n × fields) --
    the inverse of the parser, for the simulator and the tests."""
    n = raw.shape[0]
    out = np.zeros((n, fmt.length), dtype=np.uint8)
    out[:, :len(fmt.sync)] = np.frombuffer(fmt.sync, dtype=np.uint8)
    bits = fmt.data_bits
    for k, f in enumerate(fmt.fields):
        v = np.asarray(raw[:, k], dtype=np.int64) % (1 << (bits * f.width))
        order = range(f.width) if f.byte_order == "little" else range(f.width - 1, -1, -1)
        for j, col in enumerate(order):
            out[:, f.offset + col] = (v >> (bits * j)) & ((1 << bits) - 1)
    if fmt.flag_mask:
        out |= np.asarray(fmt.flags, dtype=np.uint8)
    w = fmt.checksum_width
    if w:
        ck = checksum_of(fmt.checksum, out[:, fmt.checksum_start:fmt.length - w])
        out[:, fmt.length - w] = ck & 0xFF
        if w == 2:
            out[:, fmt.length - 1] = (ck >> 8) & 0xFF
    return out


class FrameParser(JunkRuns, Parser):
    """Parser of a :class:`~pipeline.core.site.serial_formats.FrameFormat` (module docstring)."""

    protocol = "frame"
    has_device_time = False

    def __init__(self, fmt: FrameFormat, conversions: Mapping[int, Conversion],
                 max_line: int = 256) -> None:
        super().__init__(conversions, max_line)
        self.fmt = fmt
        n = fmt.length
        self._mask = np.zeros(n, dtype=np.uint8)  # bits that must equal _want, per byte
        self._want = np.zeros(n, dtype=np.uint8)
        self._mask[:len(fmt.sync)] = 0xFF
        self._want[:len(fmt.sync)] = np.frombuffer(fmt.sync, dtype=np.uint8)
        if fmt.flag_mask:
            self._mask[len(fmt.sync):] |= fmt.flag_mask
            self._want |= np.asarray(fmt.flags, dtype=np.uint8) & self._mask
        self._anchored = bool(self._mask.any())  # a frame's start can be told by its bytes
        self._mask_want = [(int(m), int(w)) for m, w in zip(self._mask, self._want, strict=True)
                           if m]
        self.reset()

    def feed(self, data: bytes) -> ParseResult:
        buf = self._buf + bytes(data)
        n_len = self.fmt.length
        frames: list[np.ndarray] = []
        pre: list[tuple[int, Reject]] = []
        nframes = 0
        pos, end = 0, len(buf)
        starts = self._starts(buf)
        window = end  # frames checked at once; 1 after a failure, growing again on success
        while end - pos >= n_len:
            if window == 1 and not self._one_ok(buf, pos):
                # after a failure, look byte by byte without numpy's per-call cost
                if self._anchored and self._shape_ok(buf, pos):
                    self._flush_junk(pre, nframes)
                    pre.append((nframes, Reject("checksum", buf[pos:pos + n_len], None)))
                    pos += n_len
                    continue
                nxt = pos + 1 if starts is None else starts[bisect.bisect_right(starts, pos)]
                self._add_junk(buf[pos:nxt], pre, nframes)
                pos = nxt
                continue
            n = min((end - pos) // n_len, window)
            arr = np.frombuffer(buf, dtype=np.uint8, count=n * n_len, offset=pos).reshape(n, n_len)
            shape_ok = ((arr & self._mask) == self._want).all(axis=1)
            ok = shape_ok & self._checksum_ok(arr)
            k = n if ok.all() else int(np.argmin(ok))
            if k:
                self._flush_junk(pre, nframes)
                frames.append(arr[:k].copy())
                nframes += k
                pos += k * n_len
                window = max(8 * window, 8)
                continue
            window = 1
            if shape_ok[0] and self._anchored:
                self._flush_junk(pre, nframes)
                pre.append((nframes, Reject("checksum", bytes(arr[0]), None)))
                pos += n_len
                continue
            # no frame here: skip to the next byte that could start one
            nxt = pos + 1 if starts is None else starts[bisect.bisect_right(starts, pos)]
            self._add_junk(buf[pos:nxt], pre, nframes)
            pos = nxt
        self._buf = buf[pos:]
        return self._decode(frames, pre)

    def flush(self) -> ParseResult:
        pre: list[tuple[int, Reject]] = []
        buf, self._buf = self._buf, b""
        while buf and not self._could_start(buf):
            self._add_junk(buf[:1], pre, 0)
            buf = buf[1:]
        self._flush_junk(pre, 0)
        if buf:
            pre.append((0, Reject("truncated", buf, None)))
        return self._decode([], pre)

    def _starts(self, buf: bytes) -> list[int] | None:
        """Offsets where the first byte fits a frame's first byte, then ``len(buf)`` (None
        when any byte may start one)."""
        if not self._mask[0]:
            return None
        b = np.frombuffer(buf, dtype=np.uint8)
        idx = np.flatnonzero((b & self._mask[0]) == self._want[0]).tolist()
        idx.append(len(buf))
        return idx

    def _could_start(self, head: bytes) -> bool:
        b = np.frombuffer(head, dtype=np.uint8)
        return bool(((b & self._mask[:b.size]) == self._want[:b.size]).all())

    def _shape_ok(self, buf: bytes, pos: int) -> bool:
        return all((buf[pos + i] & m) == w for i, (m, w) in enumerate(self._mask_want))

    def _one_ok(self, buf: bytes, pos: int) -> bool:
        """The frame at ``pos`` is valid (the scalar form of the checks in ``feed``)."""
        if not self._shape_ok(buf, pos):
            return False
        fmt = self.fmt
        w = fmt.checksum_width
        if not w:
            return True
        body = buf[pos + fmt.checksum_start:pos + fmt.length - w]
        stored = int.from_bytes(buf[pos + fmt.length - w:pos + fmt.length], "little")
        return _checksum_scalar(fmt.checksum, body) == stored

    def _checksum_ok(self, arr: np.ndarray) -> np.ndarray:
        fmt = self.fmt
        w = fmt.checksum_width
        if not w:
            return np.ones(len(arr), dtype=bool)
        ck = checksum_of(fmt.checksum, arr[:, fmt.checksum_start:fmt.length - w])
        stored = arr[:, fmt.length - w].astype(np.int64)
        if w == 2:
            stored |= arr[:, fmt.length - 1].astype(np.int64) << 8
        return ck.astype(np.int64) == stored

    def _decode(self, frames: list[np.ndarray], pre: list[tuple[int, Reject]]) -> ParseResult:
        fmt = self.fmt
        nf = len(fmt.fields)
        if not frames and not pre:
            return ParseResult(np.zeros(0, np.int64), np.zeros(0), None, [])
        if not frames:  # rejects only
            return self._finish(np.zeros(0, np.int64), np.zeros(0), None, None,
                                [(pos * nf, rej) for pos, rej in pre], raw_of=None)
        rows = np.concatenate(frames)
        bits = fmt.data_bits
        data = (rows & (0xFF >> (8 - bits))).astype(np.int64)
        raw = np.empty((len(rows), nf))
        for k, f in enumerate(fmt.fields):
            cols = data[:, f.offset:f.offset + f.width]
            if f.byte_order == "big":
                cols = cols[:, ::-1]
            v = np.zeros(len(rows), dtype=np.int64)
            for j in range(f.width):
                v |= cols[:, j] << (bits * j)
            total = bits * f.width
            if f.signed:
                v = np.where(v >= 1 << (total - 1), v - (1 << total), v)
            x = v * f.factor + f.zero
            if f.error_above is not None:
                x = np.where(v > f.error_above, np.nan, x)  # a device error code: "alarm"
            raw[:, k] = x
        # candidates in stream order: frame by frame, field by field; pre positions are frames
        pre_c = [(pos * nf, rej) for pos, rej in pre]
        res = self._finish(np.tile(np.arange(nf), len(rows)), raw.ravel(), None, None, pre_c,
                           raw_of=lambda i: rows[i // nf].tobytes())
        # NaN can only come from an error code (integers times finite factors are finite)
        res.rejects = [Reject("alarm", r.raw, r.head, r.index) if r.reason == "nonfinite" else r
                       for r in res.rejects]
        return res

