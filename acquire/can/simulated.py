"""Simulated CAN nodes: DBC-encoded frames on a python-can bus, or an slcan adapter on a pty.

``SimulatedCanNode`` sends, for every sample ``i``, one frame per mapped DBC message (in frame-id
order) on its own python-can bus (``interface="virtual"`` in-process). ``SlcanPtyNode`` presents
itself as an slcan USB adapter on a pty: it acks every command with ``\\r``, starts sending after
the host's ``O`` (open) command and sends frames as ``t<id:3><dlc><data hex>\\r``, so
``can.Bus(interface="slcan", channel=<pty path>, sleep_after_open=0)`` in another process reads
them. ``python -m tests.support.slcan_device --n N`` runs one in a process and prints its pty
path (the tests do).

Encoding: the physical value of a signal is ``(si - offset) / scale`` of the channel mapped to it
(inverse of the adapter), clipped to the DBC signal's [min, max] (cantools refuses out-of-range
values) and rounded to the signal's resolution (e.g. 0.0001 mm for ``Disp1``, 1 N for ``Axle1``).
The counter signal of a message (the channels' ``counter`` key, else a signal named ``Counter``
unless the channels state ``period_ms``) carries ``(start_counter + i) mod 2**bits``. With
``rate_hz`` given, every frame of sample ``i`` is stamped ``timestamp = i / rate_hz`` (s from the
stream's start); :class:`SimulatedCanNode` adds its wall-clock start and sends with
``preserve_timestamps`` (virtual bus), so the receiver sees the device's cadence, as a
kernel-timestamped socketcan bus gives it, whatever the pace; ``jitter_s`` adds a seeded uniform
jitter of ±``jitter_s`` to each stamp. Event channels (``axle:<x>``):
the message is sent at sample ``i`` only where ``signals[name][i] >= 0``, carrying that detector
number. Faults after sample ``i``, ``faults={i: kind}``: ``"unknown_id"`` (an extra frame with id
0x7FF), ``"error_frame"``, ``"truncated"`` (the first message of sample ``i`` with its last data
byte cut), ``"drop"`` (the frames of sample ``i`` are not sent).
"""

from __future__ import annotations

import os
import select
import threading
import time
from collections.abc import Mapping, Sequence

import can
import numpy as np

from acquire.can.adapter import CanAdapter
from acquire.sim_device import SimulatedDevice, close_fds, open_raw_pty, require_signals
from pipeline.core.dbc import BRIDGEID_DBC, load_dbc
from pipeline.core.site.devices import ChannelSpec, DeviceSpec

UNKNOWN_ID = 0x7FF


def encode_frames(signals: Mapping[str, np.ndarray], channels: Sequence[ChannelSpec],
                  dbc: str = BRIDGEID_DBC, start_counter: int = 0,
                  faults: Mapping[int, str] | None = None, rate_hz: float | None = None,
                  jitter_s: float = 0.0, seed: int = 0) -> list[can.Message]:
    """All frames of the simulated stream, in send order (pure; see the module docstring)."""
    db = load_dbc(dbc)
    faults = dict(faults or {})
    lengths = {len(np.asarray(signals[ch.name])) for ch in channels}
    if len(lengths) != 1:
        raise ValueError(f"signals must all have one length, got lengths {sorted(lengths)}")
    n = lengths.pop()
    per_msg: dict[str, list[ChannelSpec]] = {}
    for ch in channels:
        per_msg.setdefault(ch.message, []).append(ch)
    plans = []
    for name, chans in per_msg.items():
        msg = db.get_message_by_name(name)
        sigs = {s.name: s for s in msg.signals}
        cols = {}
        for ch in chans:
            s = sigs[ch.signal]
            x = np.asarray(signals[ch.name], dtype=np.float64)
            if ch.is_event:
                cols[ch.signal] = x
                continue
            phys = (x - ch.offset) / ch.scale
            lo = s.minimum if s.minimum is not None else -np.inf
            hi = s.maximum if s.maximum is not None else np.inf
            phys = np.clip(np.round(phys / s.scale) * s.scale, lo, hi)
            cols[ch.signal] = phys
        event = any(ch.is_event for ch in chans)
        named = next((ch.counter for ch in chans if ch.counter), "")
        by_period = any(ch.period_ms is not None for ch in chans)
        counter = sigs[named] if named else None if by_period else sigs.get("Counter")
        plans.append((msg, cols, counter, event))
    plans.sort(key=lambda p: p[0].frame_id)
    frames: list[can.Message] = []
    rng = np.random.default_rng(seed)
    for i in range(n):
        fault = faults.get(i)
        row: list[can.Message] = []
        for msg, cols, counter, event in plans:
            if event and all(col[i] < 0 for col in cols.values()):
                continue
            values = {s.name: 0 for s in msg.signals}
            for sig, col in cols.items():
                values[sig] = int(col[i]) if event else float(col[i])
            if counter is not None:
                values[counter.name] = (start_counter + i) % (1 << counter.length)
            data = msg.encode(values, scaling=True, strict=True)
            stamp = 0.0
            if rate_hz is not None:
                stamp = i / rate_hz + (rng.uniform(-jitter_s, jitter_s) if jitter_s else 0.0)
            row.append(can.Message(arbitration_id=msg.frame_id, timestamp=stamp,
                                   is_extended_id=bool(msg.is_extended_frame), data=data))
        if fault == "drop":
            continue
        if fault == "truncated" and row:
            row[0] = can.Message(arbitration_id=row[0].arbitration_id, timestamp=row[0].timestamp,
                                 is_extended_id=row[0].is_extended_id, data=row[0].data[:-1])
        frames.extend(row)
        if fault == "unknown_id":
            frames.append(can.Message(arbitration_id=UNKNOWN_ID, is_extended_id=False,
                                      timestamp=frames[-1].timestamp if frames else 0.0,
                                      data=b"\x01\x02"))
        elif fault == "error_frame":
            frames.append(can.Message(is_error_frame=True, is_extended_id=False, data=b"",
                                      timestamp=frames[-1].timestamp if frames else 0.0))
        elif fault not in (None, "truncated"):
            raise ValueError(f"unknown fault {fault!r}")
    return frames


def readdressed(frames: Sequence[can.Message], source_address: int,
                priority: int | None = None) -> list[can.Message]:
    """The extended frames of ``frames`` as a J1939 node at ``source_address`` (0..253) sends
    them: the low byte of each 29-bit id replaced, and the priority (bits 26..28) when given."""
    if not 0 <= source_address <= 253:
        raise ValueError(f"J1939 source addresses are 0..253, got {source_address}")
    out = []
    for m in frames:
        can_id = m.arbitration_id
        if m.is_extended_id and not m.is_error_frame:
            can_id = (can_id & ~0xFF) | source_address
            if priority is not None:
                can_id = (can_id & ~(0x7 << 26)) | (priority & 0x7) << 26
        out.append(can.Message(arbitration_id=can_id, is_extended_id=m.is_extended_id,
                               is_error_frame=m.is_error_frame, timestamp=m.timestamp,
                               data=m.data))
    return out


class SimulatedCanNode(SimulatedDevice):
    """Sends DBC-encoded frames of ``signals`` (channel -> SI array) on a python-can bus.

    rate_hz: sample rate, Hz (used for pacing); channels: the channel mapping (the same
    ChannelSpecs the adapter uses); dbc: DBC path; bus_kwargs: for ``can.Bus`` (default an
    in-process virtual bus ``channel="bridgeid"``); pace: None = as fast as possible, else ×
    real time; faults, jitter_s (s), seed: see the module docstring.
    """

    thread_name = "sim-can"

    def __init__(self, signals: Mapping[str, np.ndarray], rate_hz: float,
                 channels: Sequence[ChannelSpec], dbc: str = BRIDGEID_DBC,
                 bus_kwargs: Mapping[str, object] | None = None, pace: float | None = None, *,
                 start_counter: int = 0, faults: Mapping[int, str] | None = None,
                 jitter_s: float = 0.0, seed: int = 0) -> None:
        self.rate_hz = float(rate_hz)
        self.pace = pace
        self.frames = encode_frames(signals, channels, dbc, start_counter, faults, self.rate_hz,
                                    jitter_s, seed)
        kwargs = dict(bus_kwargs or {"interface": "virtual", "channel": "bridgeid"})
        if kwargs.get("interface") == "virtual":
            kwargs.setdefault("preserve_timestamps", True)
        self.bus = can.Bus(**kwargs)
        self.sent = 0
        self._init_device()

    def _release(self) -> None:
        self.bus.shutdown()

    def _run(self) -> None:
        try:
            t_start = self._wait_for_start()
            if t_start is None:
                return
            wall = time.time() - (time.monotonic() - t_start)  # wall-clock time of t_start
            for msg in self.frames:
                if self._stop.is_set():
                    break
                rel, msg.timestamp = msg.timestamp, wall + msg.timestamp
                if self.pace is not None:
                    delay = t_start + rel / self.pace - time.monotonic()
                    if delay > 0 and self._stop.wait(delay):  # pacing, not synchronisation
                        break
                self.bus.send(msg)
                self.sent += 1
        except can.CanError as exc:
            self.error = exc
        finally:
            self.done.set()


def slcan_line(msg: can.Message) -> bytes:
    """A frame in slcan ASCII: ``t<id:3><dlc><hex>\\r`` (``T<id:8>...`` for extended ids)."""
    data = bytes(msg.data or b"")
    if msg.is_extended_id:
        head = f"T{msg.arbitration_id:08X}{len(data)}"
    else:
        head = f"t{msg.arbitration_id:03X}{len(data)}"
    return (head + data.hex().upper() + "\r").encode("ascii")


class SlcanPtyNode(SimulatedDevice):
    """An slcan adapter on a pty sending ``frames`` once the host opened the channel.

    Error frames cannot be expressed in slcan and are skipped. ``port_path`` is the path for
    ``can.Bus(interface="slcan", channel=port_path, sleep_after_open=0)``.
    """

    thread_name = "slcan-pty"

    def __init__(self, frames: Sequence[can.Message], rate_hz: float = 1000.0,
                 pace: float | None = None, per_sample: int = 1) -> None:
        self.lines = [slcan_line(m) for m in frames if not m.is_error_frame]
        self.rate_hz, self.pace, self.per_sample = float(rate_hz), pace, per_sample
        self._master, self._slave, self.port_path = open_raw_pty()
        self.opened = threading.Event()  # the host sent "O"
        self.commands: list[bytes] = []
        self.sent = 0
        self._init_device()
        self.start()  # it answers the host's commands from the start

    def _release(self) -> None:
        close_fds(self._master, self._slave)

    def _run(self) -> None:
        cmd = bytearray()
        out = bytearray()
        t_open = 0.0
        try:
            while not self._stop.is_set():
                want_write = bool(out) or (self.opened.is_set() and self.sent < len(self.lines))
                r, w, _ = select.select([self._master], [self._master] if want_write else [],
                                        [], 0.05)
                if r:
                    try:
                        data = os.read(self._master, 4096)
                    except BlockingIOError:
                        data = b""
                    for b in data:
                        if b == 0x0D:
                            self.commands.append(bytes(cmd))
                            out += b"\r"  # ack
                            if cmd[:1] in (b"O", b"L"):
                                self.opened.set()
                                t_open = time.monotonic()
                            cmd.clear()
                        else:
                            cmd.append(b)
                if self.opened.is_set() and not out and self.sent < len(self.lines):
                    limit = len(self.lines)
                    if self.pace is not None:
                        elapsed = time.monotonic() - t_open
                        limit = min(limit, int(elapsed * self.rate_hz * self.pace *
                                               self.per_sample) + 1)
                    batch = self.lines[self.sent:min(limit, self.sent + 256)]
                    out += b"".join(batch)
                    self.sent += len(batch)
                if w and out:
                    try:
                        k = os.write(self._master, out)
                        del out[:k]
                    except BlockingIOError:
                        pass
                if self.sent == len(self.lines) and not out:
                    self.done.set()
        except OSError:
            pass
        finally:
            self.done.set()


class SimCanAdapter(CanAdapter):
    """Registry kind ``sim_can``: a :class:`SimulatedCanNode` on a virtual bus fed with
    ``signals``, read through the real :class:`CanAdapter`. Each ``open()`` starts the node afresh.
    ``faults`` (``{sample index: kind}``, see the module docstring) are sent by every node run.
    """

    kind = "sim_can"

    def __init__(self, spec: DeviceSpec, signals: Mapping[str, np.ndarray],
                 faults: Mapping[int, str] | None = None) -> None:
        super().__init__(spec)
        self.faults = dict(faults or {})
        self._signals = require_signals(spec, signals)
        self.node: SimulatedCanNode | None = None

    def _open_device(self) -> None:
        super()._open_device()  # the receiving bus first: a virtual bus keeps no history
        self.node = SimulatedCanNode(
            self._signals, self.spec.rate_hz, self.spec.channels, self.spec.dbc,
            {"interface": self.spec.interface, "channel": self.spec.can_channel}, self.spec.pace,
            faults=self.faults,
        ).start()

    def _close_device(self) -> None:
        try:
            if self.node is not None:
                self.node.close()
        finally:
            super()._close_device()


# ---- a node in its own process ------------------------------------------------------------

DEMO_CHANNELS = (
    ChannelSpec("w:s1", scale=1e-3, message="DISP_A", signal="Disp1"),
    ChannelSpec("w:s2", scale=1e-3, message="DISP_A", signal="Disp2"),
)


__all__ = [
    "DEMO_CHANNELS",
    "SimCanAdapter",
    "SimulatedCanNode",
    "SlcanPtyNode",
    "encode_frames",
    "readdressed",
    "slcan_line",
]
