"""CAN adapter: frames from a python-can bus decoded with a DBC database (cantools).

The bus is ``can.Bus(interface=spec.interface, channel=spec.can_channel, [bitrate=...],
**spec.bus_options)`` -- ``socketcan`` in the field, ``virtual`` in tests, ``slcan`` with a pty path
across processes. ``poll(timeout)`` waits for the first frame with ``bus.recv(timeout)`` and then
takes what is queued with ``recv(0)`` (at most ``MAX_FRAMES_PER_POLL``).

Decoding: the configuration maps (message, signal) -> channel; ``si = physical * scale + offset``
with ``physical`` the DBC-scaled value (e.g. mm, kN).

Frame numbering (``pipeline.core.dbc.message_timing``). Each frame of a sample message is one
sample; its index ``k`` times it: sample ``k`` is at ``t0 + (k - k0) / rate_hz`` with ``(k0, t0)``
the index and receive time of the message's first frame after ``open()`` (``time_source="host"``;
the mapping is emitted as a ``clock_map`` event with ``message``). The index comes from

* the message's counter signal (the channel key ``counter``, default a signal named ``Counter``;
  wraps at 2**bits): ``k`` is the unwrapped counter;
* else its period ``P`` (the channel key ``period_ms``, default the DBC's ``GenMsgCycleTime``):
  the frame's receive timestamp ``t_i`` (``msg.timestamp``: the kernel's for socketcan) against
  the previous frame's, ``k_i = k_{i-1} + 1`` while ``t_i - t_{i-1} <= 1.5 P``, else
  ``k_{i-1} + round((t_i - t_{i-1}) / P)``. One lost frame makes the spacing 2 P, normal frames
  P: the threshold halfway between leaves half a period for the jitter of either timestamp, and
  because it compares neighbours only, a device clock that drifts from the declared rate never
  accumulates into a false gap. A late frame followed by frames that catch up (a host that
  stamps frames when it reads them, after a stall) is not a gap either: the loss must also be
  confirmed by the time elapsed up to every later frame of the poll; a late frame that is the
  last of its poll waits for the next poll (at most one, ~``poll_timeout`` later) to be judged.
  Stalls that straddle more than that (a host-stamped transport on a loaded host) can still
  make a false gap: use a counter there.

Where index ``k0`` lies (``t0``): socketcan's kernel stamps a frame on arrival, so the first
frame's stamp is its time. A transport that python-can stamps when the host reads it from a
serial line (:data:`HOST_STAMPED`: slcan, serial, ...) puts the host's read delay into that
stamp -- a host busy at the start reads the first frames in one late burst. There ``t0`` is the
least ``t_i - (k_i - k0) / rate_hz`` over the frames of the first quarter second
(``acquire/arrival_anchor.py``, as the serial adapter), whose samples are held until it is
fixed; the clock_map then carries the ``anchor``.

Either way lost frames leave their indices unused: the samples after them keep their times,
the block is cut and a ``gap`` event (``missing`` = frames lost) is emitted and counted
(``stats.gaps``); nothing is bridged.

Event channels (``axle:<x>``): every frame of the message becomes ``Event(kind="axle",
time_ns=..., channel=<name>, data={"detector": int(value)})``, timed on the samples' timeline:
the time of the sample frame received just before it (its host receive time when the adapter has
no sample message). Events and samples then share one clock even when a simulated node runs
faster than real time, and a field bus gives the same within one sample period.

J1939 (a message of a J1939 DBC, ``VFrameFormat`` J1939PG, or every extended message of a
device with ``j1939 = true``): frames are matched on the 18-bit parameter group number of the
29-bit id, ``(id >> 8) & 0x3FFFF`` with the destination byte cleared for PDU1 formats (PF <
240), so the same PGN from any source address, at any priority, decodes as the message.
An exact id match goes first.

Rejected frames (counted and emitted as ``rejected`` events; ``raw`` is the frame as a Linux
``struct can_frame``: u32 can_id little-endian with the EFF/RTR/ERR flag bits, u8 dlc, 3 pad
bytes, 8 data bytes): ``unknown_id`` (not a mapped DBC message), ``error_frame``,
``remote_frame``, ``truncated`` (fewer data bytes than the message), ``malformed`` (cantools
cannot decode it), and per sample ``nonfinite`` / ``saturated`` (outside the channel's range).
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass, field

import numpy as np
from cantools.database.errors import DecodeError

from acquire.adapter import Adapter, DeviceClock
from acquire.arrival_anchor import ArrivalAnchor
from pipeline.core.block import Event
from pipeline.core.dbc import MessageTiming, TimingError, load_dbc, message_timing
from pipeline.core.errors import ConfigError
from pipeline.core.site.devices import ChannelSpec, DeviceSpec

try:
    import can
except ImportError as exc:  # pragma: no cover - python-can is a declared dependency
    raise ImportError("the CAN adapter needs python-can (pip install python-can)",
                      name="can") from exc

MAX_FRAMES_PER_POLL = 50_000
#: a spacing of more than this many periods between two frames of a message without a counter
#: is a gap (see the module docstring)
GAP_PERIODS = 1.5
_EFF, _RTR, _ERR = 0x80000000, 0x40000000, 0x20000000
#: python-can interfaces that stamp a frame when the host reads it from a serial line (not
#: the kernel or the adapter on arrival): their time base is the least-latency anchor
HOST_STAMPED = frozenset({"slcan", "serial", "robotell", "seeedstudio"})


def j1939_pgn(can_id: int) -> int:
    """The parameter group number of a 29-bit J1939 id: without priority and source address,
    and for PDU1 formats (PF < 240) without the destination address (SAE J1939-21)."""
    pgn = (can_id >> 8) & 0x3FFFF
    return pgn & 0x3FF00 if (pgn >> 8) & 0xFF < 240 else pgn


def can_frame_bytes(msg: can.Message) -> bytes:
    """``msg`` as a Linux ``struct can_frame`` (16 bytes; flags in the id as SocketCAN does)."""
    can_id = msg.arbitration_id
    if msg.is_extended_id:
        can_id |= _EFF
    if msg.is_remote_frame:
        can_id |= _RTR
    if msg.is_error_frame:
        can_id |= _ERR
    data = bytes(msg.data or b"")[:8]
    return struct.pack("<IB3x8s", can_id, msg.dlc, data.ljust(8, b"\0"))


@dataclass
class _MessageMap:
    message: object  # cantools Message
    samples: list[ChannelSpec]
    events: list[ChannelSpec]
    timing: MessageTiming | None  # None: an event-only message
    counter: DeviceClock | None
    frames: list[tuple[int, dict, bytes]] = field(default_factory=list)  # per poll
    t0: int | None = None
    k0: int = 0
    last_k: int = -1  # without counter: index and receive time of the last frame
    last_ns: int | None = None
    held: list[tuple[int, dict, bytes]] = field(default_factory=list)  # for the next poll
    anchor: ArrivalAnchor | None = None  # host-stamped transports: where index k0 lies
    pending: list = field(default_factory=list)  # (frames, arrival, k) until it is fixed

    def hold_late_tail(self, restored: int) -> None:
        """Without counter: keep a poll's last frame for the next poll when it came late (a gap
        or a delay: only the frames after it can tell, see ``frame_index``). Not twice."""
        if self.timing is None or self.timing.period_s is None or len(self.frames) <= restored:
            return
        prev = self.frames[-2][0] if len(self.frames) > 1 else self.last_ns
        if prev is not None and self.frames[-1][0] - prev > GAP_PERIODS * self.timing.period_s * 1e9:
            self.held = [self.frames.pop()]

    def frame_index(self, arrival: np.ndarray) -> np.ndarray:
        """Indices of one poll's frames without counter from their receive times (int64 ns;
        the rule of the module docstring, with the catch-up of late frames)."""
        assert self.timing is not None and self.timing.period_s is not None
        if self.last_ns is None:  # the first frame after open() is index 0, the reference
            self.last_k, self.last_ns = 0, int(arrival[0])
            return np.concatenate([[0], self.frame_index(arrival[1:])]).astype(np.int64)
        if arrival.size == 0:
            return np.zeros(0, dtype=np.int64)
        p = self.timing.period_s * 1e9
        j = np.arange(1, arrival.size + 1)
        dt = np.diff(arrival, prepend=self.last_ns)
        step = np.where(dt > GAP_PERIODS * p, np.floor(dt / p + 0.5), 1)
        by_spacing = np.cumsum(step) - j  # frames lost so far by the spacing rule
        # Frames lost so far by the time elapsed, as the frames after each one confirm it:
        # a late frame followed by a burst catching up is not a loss.
        by_time = np.floor((arrival - self.last_ns) / p + 0.5) - j
        confirmed = np.minimum.accumulate(by_time[::-1])[::-1]
        k = self.last_k + j + np.maximum(0, np.minimum(by_spacing, confirmed)).astype(np.int64)
        self.last_k, self.last_ns = int(k[-1]), int(arrival[-1])
        return k


class CanAdapter(Adapter):
    """DBC-decoding adapter on a python-can bus."""

    kind = "can"

    def __init__(self, spec: DeviceSpec) -> None:
        super().__init__(spec)
        self.db = self._database()
        self._maps: dict[tuple[int, bool], _MessageMap] = {}
        self._pgn_maps: dict[int, _MessageMap] = {}  # J1939: by PGN, any source address
        for name in dict.fromkeys(ch.message for ch in spec.channels):
            msg = self.db.get_message_by_name(name)
            own = [ch for ch in spec.channels if ch.message == name]
            samples = [ch for ch in own if not ch.is_event]
            timing = self._timing(msg, samples) if samples else None
            clock = DeviceClock(timing.counter_bits) if timing and timing.counter else None
            mm = self._maps[(msg.frame_id, bool(msg.is_extended_frame))] = _MessageMap(
                msg, samples, [ch for ch in own if ch.is_event], timing, clock)
            if samples and spec.interface in HOST_STAMPED:
                mm.anchor = ArrivalAnchor(1.0)
            if msg.is_extended_frame and (spec.j1939 or msg.protocol == "j1939"):
                self._pgn_maps[j1939_pgn(msg.frame_id)] = mm
        self._bus: can.BusABC | None = None
        # The first message with samples times the events (see _event_time).
        self._ref_map = next((m for m in self._maps.values() if m.samples), None)
        self._ref_t: np.ndarray | None = None
        self._ref_last_ns: int | None = None  # time of the last reference sample frame
        self._ref_prev_ns: int | None = None  # ... as it was before the current poll

    def _database(self):
        """The cantools database the frames are decoded with: the device's DBC."""
        return load_dbc(self.spec.dbc)

    def _timing(self, msg, samples: list[ChannelSpec]) -> MessageTiming:
        counter = next((ch.counter for ch in samples if ch.counter), "")
        period = next((ch.period_ms for ch in samples if ch.period_ms is not None), None)
        try:
            return message_timing(msg, self.spec.rate_hz, counter, period)
        except TimingError as exc:  # a site file read with check_files off
            source = self.spec.canopen.eds if self.spec.canopen is not None else self.spec.dbc
            raise ConfigError(f"device {self.id!r}: {source}: {exc}") from None

    def _open_device(self) -> None:
        kwargs = dict(self.spec.bus_options)
        if self.spec.bitrate is not None:
            kwargs["bitrate"] = self.spec.bitrate
        try:
            self._bus = can.Bus(interface=self.spec.interface, channel=self.spec.can_channel,
                                **kwargs)
        except (can.CanError, ValueError) as exc:
            raise can.CanInitializationError(
                f"{self.spec.interface}:{self.spec.can_channel}: {exc}") from exc

    def _on_open(self) -> None:
        for mm in self._maps.values():
            if mm.counter is not None:
                mm.counter.reset()
            mm.t0, mm.k0, mm.last_k, mm.last_ns, mm.held = None, 0, -1, None, []
            mm.pending = []
            if mm.anchor is not None:
                mm.anchor.reset()
        self._ref_last_ns = self._ref_prev_ns = None
        self._reset_timers()

    def _close_device(self) -> None:
        self._restore_held()
        self._flush_all()  # a frame held for the next poll is a sample that arrived
        self._flush_pending()
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.shutdown()

    def _read(self, timeout: float) -> None:
        bus = self._bus
        assert bus is not None
        msg = bus.recv(timeout)
        restored = self._restore_held()
        if msg is None and not restored:
            return
        n = 0
        maps = self._maps
        while msg is not None:
            self._take(msg, maps)
            n += 1
            if n >= MAX_FRAMES_PER_POLL:
                break
            msg = bus.recv(0)
        for mm in maps.values():
            mm.hold_late_tail(restored.get(id(mm), 0))
        self._flush_all()

    def _restore_held(self) -> dict[int, int]:
        """Frames held by the previous poll go first into this one; their count per map."""
        restored = {}
        for mm in self._maps.values():
            if mm.held:
                mm.frames[:0], restored[id(mm)], mm.held = mm.held, len(mm.held), []
        return restored

    def _flush_all(self) -> None:
        # Samples first: the events of this poll are timed on the sample frames before them;
        # the previous poll's last frame times an event that came before all of them.
        self._ref_t = None
        self._ref_prev_ns = self._ref_last_ns
        for mm in sorted(self._maps.values(), key=lambda m: not m.samples):
            if mm.frames:
                self._flush_message(mm)

    def _take(self, msg: can.Message, maps: dict[tuple[int, bool], _MessageMap]) -> None:
        t_ns = int(msg.timestamp * 1e9) if msg.timestamp else time.time_ns()
        if msg.is_error_frame:
            self._emit_reject("error_frame", can_frame_bytes(msg), "", t_ns)
            return
        mm = maps.get((msg.arbitration_id, bool(msg.is_extended_id)))
        if mm is None and msg.is_extended_id and self._pgn_maps:
            mm = self._pgn_maps.get(j1939_pgn(msg.arbitration_id))
        if mm is None:
            self._emit_reject("unknown_id", can_frame_bytes(msg), "", t_ns,
                              can_id=msg.arbitration_id)
            return
        if msg.is_remote_frame:
            self._emit_reject("remote_frame", can_frame_bytes(msg), "", t_ns)
            return
        data = bytes(msg.data)
        if len(data) < mm.message.length:
            self._emit_reject("truncated", can_frame_bytes(msg), "", t_ns,
                              message=mm.message.name)
            return
        try:
            decoded = mm.message.decode(data, decode_choices=False)
        except (DecodeError, ValueError, KeyError) as exc:
            self._emit_reject("malformed", can_frame_bytes(msg), "", t_ns,
                              message=mm.message.name, error=str(exc))
            return
        if mm.events and not mm.samples and self._ref_map is not None:
            # Position of this event among the reference sample frames of this poll (−1: the
            # event came before any of them, so it follows the last frame of the previous poll).
            t_ns = -1 - len(self._ref_map.frames)
        mm.frames.append((t_ns, decoded, data))

    def _event_time(self, t_ns: int) -> int:
        """Event time on the sample timeline (see the module docstring)."""
        if t_ns >= 0:
            return t_ns
        k = -t_ns - 2  # index of the reference sample frame received just before the event
        if k >= 0 and self._ref_t is not None:
            # (a frame held for the next poll shortens the reference; the one before it then)
            return int(self._ref_t[min(k, self._ref_t.size - 1)])
        if self._ref_prev_ns is not None:
            return self._ref_prev_ns
        return time.time_ns()  # no sample yet: host time

    def _flush_message(self, mm: _MessageMap) -> None:
        frames, mm.frames = mm.frames, []
        for ch in mm.events:
            for t_ns, dec, _ in frames:
                self._emit(Event(kind="axle", time_ns=self._event_time(t_ns), source=self.id,
                                 channel=ch.name, data={"detector": int(dec[ch.signal]),
                                                        "message": mm.message.name}))
        if not mm.samples:
            return
        arrival = np.array([f[0] for f in frames], dtype=np.int64)
        if mm.counter is not None:
            name = mm.timing.counter if mm.timing else None
            k = mm.counter.unwrap(np.array([f[1][name] for f in frames], dtype=np.int64))
        else:
            k = mm.frame_index(arrival)
        if mm.anchor is not None and mm.t0 is None:
            # host-stamped: the frames wait until the least-latency anchor is fixed
            mm.pending.append((frames, arrival, k))
            if not self._offer_anchor(mm, arrival, k):
                return
            pending, mm.pending = mm.pending, []
            frames = [f for fs, _, _ in pending for f in fs]
            arrival = np.concatenate([a for _, a, _ in pending])
            k = np.concatenate([kk for _, _, kk in pending])
        if mm.t0 is None:
            mm.t0, mm.k0 = int(arrival[0]), int(k[0])
            self._emit(Event(kind="clock_map", time_ns=mm.t0, source=self.id,
                             data={"sample_index": mm.k0, "host_ns": mm.t0,
                                   "rate_hz": self.spec.rate_hz, "time_source": "host",
                                   "message": mm.message.name}))
        self._emit_frames(mm, frames, arrival, k)

    def _offer_anchor(self, mm: _MessageMap, arrival: np.ndarray, k: np.ndarray) -> bool:
        """Offer a host-stamped message's frames to its anchor; once fixed, its ``(k0, t0)``
        is the first frame's index and the least-latency time of it. True once fixed."""
        anchor = mm.anchor
        assert anchor is not None
        period = 1e9 / self.spec.rate_hz
        if not anchor.reads:
            mm.k0 = int(k[0])
        for d, a in zip(np.round((k - mm.k0) * period).astype(np.int64).tolist(),
                        arrival.tolist(), strict=True):
            anchor.offer(d, a)
            if anchor.fixed:
                break
        if not anchor.fixed:
            return False
        self._anchor_fixed(mm)
        return True

    def _anchor_fixed(self, mm: _MessageMap) -> None:
        anchor = mm.anchor
        assert anchor is not None and anchor.host_ns is not None
        mm.t0 = anchor.host_ns
        self._emit(Event(kind="clock_map", time_ns=mm.t0, source=self.id,
                         data={"sample_index": mm.k0, "host_ns": mm.t0,
                               "rate_hz": self.spec.rate_hz, "time_source": "host",
                               "message": mm.message.name, "anchor": anchor.describe()}))

    def _flush_pending(self) -> None:
        """A host-stamped message's frames held for its anchor, out on the frames so far
        (the device is closing)."""
        for mm in self._maps.values():
            if mm.anchor is None or not mm.pending:
                continue
            pending, mm.pending = mm.pending, []
            frames = [f for fs, _, _ in pending for f in fs]
            arrival = np.concatenate([a for _, a, _ in pending])
            k = np.concatenate([kk for _, _, kk in pending])
            if mm.t0 is None:
                mm.anchor.fix()
                self._anchor_fixed(mm)
            self._emit_frames(mm, frames, arrival, k)

    def _emit_frames(self, mm: _MessageMap, frames: list, arrival: np.ndarray,
                     k: np.ndarray) -> None:
        """The samples of a message's frames, stamped ``t0 + (k - k0) / rate_hz``."""
        period = 1e9 / self.spec.rate_hz
        t = mm.t0 + np.round((k - mm.k0) * period).astype(np.int64)
        self.stats.host_lag_ns = int(arrival[-1] - t[-1])
        if mm is self._ref_map:
            self._ref_t = t
            self._ref_last_ns = int(t[-1])
        for ch in mm.samples:
            phys = np.array([f[1][ch.signal] for f in frames], dtype=np.float64)
            with np.errstate(over="ignore", invalid="ignore"):
                si = phys * ch.scale + ch.offset
            ok = np.isfinite(si)
            if ch.range is not None:
                ok &= (si >= ch.range[0]) & (si <= ch.range[1])
            if not ok.all():
                for i in np.flatnonzero(~ok).tolist():
                    reason = "nonfinite" if not np.isfinite(si[i]) else "saturated"
                    self._emit_reject(reason, _frame_raw(mm, frames[i][2]), ch.name,
                                      int(arrival[i]))
            self._emit_timed(ch.name, si[ok], t[ok])


def _frame_raw(mm: _MessageMap, data: bytes) -> bytes:
    msg = can.Message(arbitration_id=mm.message.frame_id,
                      is_extended_id=bool(mm.message.is_extended_frame), data=data)
    return can_frame_bytes(msg)
