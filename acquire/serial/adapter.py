"""Serial (RS-232/RS-422/USB-serial) sensor adapter using pyserial.

The port is opened by path with ``serial.Serial(path, baudrate, timeout=0, exclusive=True)`` at
every ``open()`` (so a udev symlink or a ``port`` callable that now points elsewhere is followed)
and read in bulk: ``select`` on the descriptor up to the poll timeout, then
``read(max(1, in_waiting))`` until the input buffer is empty. ``readline()`` is never used: it reads
byte by byte and caps a port near 14 k lines/s.

Time base (see ``acquire/adapter.py``):

* ``plain_ts``, ``binary`` and ``ascii`` with a ``timestamp_group`` carry a device clock: ``time_source="device"``. A sample's
  device axis ``d`` is its clock reading less the first one's, and it is stamped ``T + d``.
* ``keyence``, ``plain``, ``frame`` and ``optoncdt`` do not: ``time_source="host"``; sample slot ``i`` of a head is at
  ``T + i / rate_hz`` (``d = i / rate_hz``).

``T`` is the host time of the device's first sample, anchored on the *last* sample of each read:
it arrived with that read, while the read's earlier samples waited in the port's buffer, by as
long as the host took to come round (a busy host reads late and many samples at once). So a read
ending at ``d`` that arrived at ``a`` bounds ``T ≤ a − d`` (anchoring on a read's first sample put
the whole wait into every time stamp, a lag against the other devices that the closed loop then
found as ``time_lag``). Even the last sample of a read came some time after it was taken, so
``T`` is the least bound over the reads of the first quarter second
(``acquire/arrival_anchor.py``): the samples of that quarter second are held, then stamped once
``T`` is fixed.

A rejected line whose head is known (saturated, alarm, non-finite) still occupies its head's
slot, so the time base does not slip; on a one-channel device so does a malformed line. On a
multi-head device a malformed line cannot be given a head and occupies no slot (the rejected
event records it). A frame protocol's ``sync``/``checksum`` reject occupies ceil(bytes / frame
length) slots: the time base assumes the junk replaced frames (a dropped byte costs exactly one).
"""

from __future__ import annotations

import os
import select
import time

import numpy as np

from acquire.adapter import Adapter, DeviceClock
from acquire.arrival_anchor import ArrivalAnchor
from acquire.serial.ascii import AsciiParser
from acquire.serial.frames import FrameParser
from acquire.serial.protocols import Conversion, Parser, ParseResult, make_parser
from pipeline.core.block import Event
from pipeline.core.site.devices import DeviceSpec
from pipeline.core.site.serial_formats import AsciiFormat, FrameFormat

try:
    import serial
except ImportError as exc:  # pragma: no cover - pyserial is a declared dependency
    raise ImportError("the serial adapter needs pyserial (pip install pyserial)",
                      name="serial") from exc

#: at most this many bytes are read per poll, so one poll stays short under a flood
MAX_BYTES_PER_POLL = 1 << 20
# Line rejects that say nothing about the head (a one-channel device loses one slot on them).
_HEADLESS = {"malformed", "overlong"}
# Frame rejects that stand for lost frames: one sample slot per frame length of raw bytes.
_LOST_FRAMES = {"sync", "checksum"}


def device_parser(spec: DeviceSpec, conversions: dict[int, Conversion]) -> Parser:
    """The parser of a serial device: a built-in protocol, an ascii or a frame description."""
    fmt = spec.serial_format
    if isinstance(fmt, AsciiFormat):
        return AsciiParser(fmt, conversions, spec.max_line)
    if isinstance(fmt, FrameFormat):
        return FrameParser(fmt, conversions, spec.max_line)
    return make_parser(spec.protocol, conversions, spec.max_line)


class SerialAdapter(Adapter):
    """Adapter for the serial protocols of ``acquire/serial/protocols.py``."""

    kind = "serial"

    def __init__(self, spec: DeviceSpec) -> None:
        convs = {}
        for ch in spec.channels:
            lo, hi = ch.range if ch.range is not None else (-np.inf, np.inf)
            convs[ch.head] = Conversion(ch.scale, ch.offset, lo, hi)
        self._parser = device_parser(spec, convs)  # before the base class asks _time_source
        super().__init__(spec)
        self._head_channel = {ch.head: ch.name for ch in spec.channels}
        self._ser: serial.Serial | None = None
        self._clock = DeviceClock()
        self._anchor = ArrivalAnchor(self._host_seconds_per_second())
        self._mapped = False  # clock_map emitted for this connection
        self._device_origin: int | None = None  # device clock of the first sample, ns
        # runs read before the anchor is fixed: (channel, values, device axis ns, arrival ns)
        self._held: list[tuple[str, np.ndarray, np.ndarray, int]] = []
        self._next_slot = {ch.name: 0 for ch in spec.channels}
        self.port_opened = ""  # device actually opened last (symlinks resolved)

    def _time_source(self) -> str:
        return "device" if self._parser.has_device_time else "host"

    # ---- hooks --------------------------------------------------------------------------

    def _open_device(self) -> None:
        path = self.spec.resolve_port()
        self._ser = serial.Serial(path, self.spec.baudrate, timeout=0, exclusive=True)
        self.port_opened = os.path.realpath(path)

    def _on_open(self) -> None:
        self._parser.reset()
        self._clock.reset()
        self._anchor.reset()
        self._mapped = False
        self._device_origin = None
        self._held = []
        self._next_slot = {name: 0 for name in self._next_slot}
        self._reset_timers()

    def _close_device(self) -> None:
        try:
            if self._ser is not None:
                self._drain()
            # Only now is a partial last line truncated: the device stopped in mid-line.
            self._process(self._parser.flush(), time.time_ns())
            # A run shorter than the anchor's span: its samples go out on the reads so far.
            self._anchor.fix()
            self._release_held(time.time_ns())
        finally:
            ser, self._ser = self._ser, None
            if ser is not None:
                ser.close()

    def _drain(self) -> None:
        """Read what the port already holds before it is closed, so a clean stop loses none of
        the bytes that arrived (they would be cut as a 'truncated' line). Bounded: a device that
        keeps streaming does not hold the stop (at most 4 polls of MAX_BYTES_PER_POLL)."""
        try:
            for _ in range(4):
                self._read(0.0)
        except (OSError, ValueError, serial.SerialException):
            return  # the port is gone (unplugged): nothing more to read

    def _read(self, timeout: float) -> None:
        ser = self._ser
        assert ser is not None
        ready, _, _ = select.select([ser.fileno()], [], [], timeout)
        if not ready:
            self._release_held(time.time_ns())  # the anchor's span may have passed meanwhile
            return
        chunks: list[bytes] = []
        total = 0
        while total < MAX_BYTES_PER_POLL:
            data = ser.read(max(1, ser.in_waiting))
            if not data:
                break
            chunks.append(data)
            total += len(data)
        if not chunks:
            # readable but nothing came: pyserial raises on a hung-up port; be sure anyway
            raise serial.SerialException("port readable but returned no data (disconnected?)")
        arrival = time.time_ns()
        self._process(self._parser.feed(b"".join(chunks)), arrival)

    # ---- decoding -----------------------------------------------------------------------

    def _process(self, res: ParseResult, arrival_ns: int) -> None:
        channels = self.spec.channels
        one_channel = channels[0].name if len(channels) == 1 else None
        for rej in res.rejects:
            name = self._head_channel.get(rej.head, "") if rej.head is not None else ""
            if not name and one_channel and rej.reason != "truncated":
                name = one_channel
            self._emit_reject(rej.reason, rej.raw, name, arrival_ns)
        if self._time_source() == "device":
            self._process_device_time(res, arrival_ns)
        else:
            self._process_host_time(res, arrival_ns, one_channel)

    def _process_device_time(self, res: ParseResult, arrival_ns: int) -> None:
        assert res.device_times is not None
        if res.values.size == 0:
            return
        dev_ns = self._clock.unwrap(res.device_times) * 1000
        if self._device_origin is None:
            self._device_origin = int(dev_ns[0])
        d_ns = dev_ns - self._device_origin
        runs = [(name, res.values[m], d_ns[m]) for head, name in self._head_channel.items()
                if (m := res.heads == head).any()]
        self._deliver(runs, int(d_ns[-1]), arrival_ns)

    def _process_host_time(self, res: ParseResult, arrival_ns: int,
                           one_channel: str | None) -> None:
        # rejects that occupy a sample slot, per channel, as "accepted values before it"
        slot_rejects: dict[str, list[int]] = {}
        for rej in res.rejects:
            if rej.head is not None and rej.head in self._head_channel:
                name = self._head_channel[rej.head]
            elif rej.head is None and one_channel and rej.reason in _HEADLESS:
                name = one_channel
            elif rej.head is None and one_channel and rej.reason in _LOST_FRAMES and isinstance(
                    self._parser, FrameParser):
                # junk or a bad frame stands for the frames it replaced (a lost byte: one)
                lost = -(-len(rej.raw) // self._parser.fmt.length)
                slot_rejects.setdefault(one_channel, []).extend([rej.index] * lost)
                continue
            else:
                continue
            slot_rejects.setdefault(name, []).append(rej.index)
        if res.values.size == 0 and not slot_rejects:
            return
        period = 1e9 / self.spec.rate_hz
        timed = []
        for head, name in self._head_channel.items():
            pos = np.flatnonzero(res.heads == head)
            rej_idx = np.asarray(slot_rejects.get(name, []), dtype=np.int64)
            base = self._next_slot[name]
            slots = base + np.arange(pos.size) + np.searchsorted(rej_idx, pos, side="right")
            self._next_slot[name] = base + pos.size + rej_idx.size
            timed.append((name, pos, slots))
        last_slot = max(self._next_slot.values()) - 1
        runs = [(name, res.values[pos], np.round(slots * period).astype(np.int64))
                for name, pos, slots in timed if pos.size]
        self._deliver(runs, round(last_slot * period), arrival_ns)

    def _deliver(self, runs: list[tuple[str, np.ndarray, np.ndarray]], last_ns: int,
                 arrival_ns: int) -> None:
        """One read's runs (channel, values, device axis ns), its last sample at ``last_ns``
        on the device's axis: offered to the anchor, then stamped (held until it is fixed)."""
        self._anchor.offer(last_ns, arrival_ns)
        self._held.extend((name, v, d, arrival_ns) for name, v, d in runs)
        self._release_held(arrival_ns)

    def _release_held(self, now_ns: int) -> None:
        """Once the anchor is fixed, emit its clock_map (once) and the held runs at ``T + d``."""
        anchor = self._anchor
        if not anchor.settle(now_ns):  # fixed only once a read was offered: T is known
            return
        T = anchor.host_ns
        if not self._mapped:
            self._mapped = True
            data = ({"device_ns": self._device_origin, "host_ns": T, "time_source": "device"}
                    if self._time_source() == "device" else
                    {"sample_index": 0, "host_ns": T, "rate_hz": self.spec.rate_hz,
                     "time_source": "host"})
            data["anchor"] = anchor.describe()
            self._emit(Event(kind="clock_map", time_ns=T, source=self.id, data=data))
        held, self._held = self._held, []
        for name, values, d_ns, arrival in held:
            t_ns = T + d_ns
            self._emit_timed(name, values, t_ns)
            self.stats.host_lag_ns = arrival - int(t_ns[-1])

    def _host_seconds_per_second(self) -> float:
        """Host time per second of the device's own time base: 1 for a real device, which
        streams in real time (a simulated one overrides it with its pace)."""
        return 1.0
