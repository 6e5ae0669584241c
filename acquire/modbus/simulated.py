"""A simulated Modbus slave: pymodbus's own server (TCP on 127.0.0.1, or RTU on a pty).

The slave holds a device's channels in its registers, encoded as the DeviceSpec says
(:func:`pipeline.core.site.modbus.encode` of ``(si - offset) / scale``, the inverse of the
adapter), and changes them as the signal goes on:

* ``advance="read"`` (tests): the registers of sample ``k`` answer the ``k``-th poll, so a
  run is exact whatever the host's timing. A poll is the requests of
  :func:`~pipeline.core.site.modbus.read_plan`; its first request moves to the next sample.
  After the last sample every read is answered with exception 4 (device failure).
* ``advance="time"`` (``bridgeid simulate``): sample ``floor(t · rate_hz · pace + 1/2)`` with
  ``t`` the time since the first request, as a sensor sampling on its own clock (the half
  keeps a poll that comes a little early or late on its own sample); after the last sample
  the registers hold it.

``faults={k: "exception"}``: poll ``k`` is answered with exception 6 (device busy) and its
sample is lost. RTU: the server opens one end of a null-modem pair of ptys (two ptys whose
masters a thread joins), the adapter the other, :attr:`port_path`. TCP: the server listens
on 127.0.0.1 at a free port, :attr:`tcp_port`.
"""

from __future__ import annotations

import asyncio
import logging
import os
import select
import threading
import time
from collections.abc import Mapping
from typing import Self

import numpy as np
from pymodbus import FramerType
from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from acquire.sim_device import close_fds, open_raw_pty, require_signals
from pipeline.core.site.devices import DeviceSpec
from pipeline.core.site.modbus import DATA_TYPES, FUNCTION_CODES, encode, read_plan

logging.getLogger("pymodbus").addHandler(logging.NullHandler())  # see acquire/modbus/adapter

_INT_LIMITS = {"int16": (-2**15, 2**15 - 1), "uint16": (0, 2**16 - 1),
               "int32": (-2**31, 2**31 - 1), "uint32": (0, 2**32 - 1)}


def register_words(spec: DeviceSpec, signals: Mapping[str, np.ndarray]) -> list[dict]:
    """Per sample, the registers ``{(table, address): word}`` holding every channel (pure)."""
    assert spec.modbus is not None
    n = {len(np.asarray(signals[ch.name])) for ch in spec.channels}
    if len(n) != 1:
        raise ValueError(f"device {spec.id!r}: signals must all have one length, got {sorted(n)}")
    cols = []
    for ch, reg in zip(spec.channels, spec.modbus.registers, strict=True):
        raw = (np.asarray(signals[ch.name], dtype=np.float64) - ch.offset) / ch.scale
        if reg.data_type in _INT_LIMITS:
            raw = np.clip(np.round(raw), *_INT_LIMITS[reg.data_type])
        cols.append((reg, raw))
    out = []
    for k in range(n.pop()):
        row = {}
        for reg, raw in cols:
            for i, w in enumerate(encode(float(raw[k]), reg)):
                row[(reg.register, reg.address + i)] = w
        out.append(row)
    return out


class NullModem:
    """Two raw ptys whose masters a thread joins: what one slave end writes the other reads
    (a null-modem cable between two serial ports). ``paths``: the two slave ends."""

    def __init__(self) -> None:
        self._a = open_raw_pty()
        self._b = open_raw_pty()
        self.paths = (self._a[2], self._b[2])
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="null-modem", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        ma, mb = self._a[0], self._b[0]
        peer = {ma: mb, mb: ma}
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([ma, mb], [], [], 0.05)
                for fd in ready:
                    try:
                        data = os.read(fd, 4096)
                    except (BlockingIOError, OSError):
                        continue  # EIO while the far end is closed: nothing to carry
                    if data:
                        os.write(peer[fd], data)
            except (OSError, ValueError):
                return

    def close(self) -> None:
        """Stop carrying bytes and close both ptys (idempotent)."""
        self._stop.set()
        self._thread.join(5.0)
        close_fds(*self._a[:2], *self._b[:2])


class SimulatedModbusSlave:
    """pymodbus's server as the slave of ``spec`` (a modbus DeviceSpec) serving ``signals``
    (channel -> SI array); see the module docstring. A context manager; ``close()`` is
    idempotent. ``transport``: "tcp" or "rtu" (default: the spec's)."""

    def __init__(self, spec: DeviceSpec, signals: Mapping[str, np.ndarray], *,
                 transport: str | None = None, advance: str = "read", pace: float = 1.0,
                 faults: Mapping[int, str] | None = None) -> None:
        if advance not in ("read", "time"):
            raise ValueError(f"advance must be 'read' or 'time', got {advance!r}")
        mb = spec.modbus
        assert mb is not None
        self.spec, self.advance, self.pace = spec, advance, float(pace)
        self.transport = transport or mb.transport
        self.faults = dict(faults or {})
        for k, what in self.faults.items():
            if what != "exception":
                raise ValueError(f"unknown fault {what!r} at poll {k} (known: 'exception')")
        self.rows = register_words(spec, require_signals(spec, signals))
        self.n = len(self.rows)
        self.polls = 0  # polls answered (their first request)
        self.done = threading.Event()  # every sample has been served
        self._first = read_plan(mb.registers)[0]
        self._k = -1  # sample of the current poll
        self._t0: float | None = None
        top = max(r.address + DATA_TYPES[r.data_type][0] for r in mb.registers)
        device = SimDevice(id=mb.unit, simdata=[SimData(0, count=top, values=0,
                                                        datatype=DataType.REGISTERS)],
                           action=self._action)
        self.port_path = ""
        self.tcp_port = 0
        self._modem: NullModem | None = None
        if self.transport == "rtu":
            self._modem = NullModem()
            self.port_path = self._modem.paths[1]
        self._device = device
        self._server: ModbusTcpServer | ModbusSerialServer | None = None
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._serve, name="sim-modbus", daemon=True)
        self._thread.start()
        if not self._ready.wait(10.0) or self._error is not None:
            self.close()
            raise RuntimeError(f"simulated modbus slave did not start: {self._error}")

    def _serve(self) -> None:
        asyncio.set_event_loop(self._loop)

        async def start() -> None:  # pymodbus builds its servers inside the running loop
            mb = self.spec.modbus
            if self.transport == "tcp":
                self._server = ModbusTcpServer(self._device, address=("127.0.0.1", 0))
            else:
                assert self._modem is not None
                self._server = ModbusSerialServer(
                    self._device, framer=FramerType.RTU, port=self._modem.paths[0],
                    baudrate=self.spec.baudrate, parity=mb.parity, stopbits=mb.stopbits)
            await self._server.serve_forever(background=True)
            if self.transport == "tcp":
                self.tcp_port = self._server.transport.sockets[0].getsockname()[1]

        try:
            self._loop.run_until_complete(start())
        except BaseException as exc:  # noqa: BLE001 - reported by __init__
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        self._loop.run_forever()
        self._loop.close()

    async def _action(self, fc: int, start: int, address: int, count: int,
                      registers: list[int], values) -> ExcCodes | None:
        """pymodbus's hook on every access: fill the requested registers with the sample."""
        if values is not None:
            return ExcCodes.ILLEGAL_FUNCTION  # a sensor's registers are read-only
        table = next((t for t, code in FUNCTION_CODES.items() if code == fc), None)
        if table is None:
            return ExcCodes.ILLEGAL_FUNCTION
        if (table, address, count) == self._first:
            self.polls += 1
            if self.advance == "read":
                self._k += 1
            else:
                now = time.monotonic()
                if self._t0 is None:  # half a period early: a poll's jitter keeps its sample
                    self._t0 = now - 0.5 / (self.spec.rate_hz * self.pace)
                self._k = min(self.n - 1, int((now - self._t0) * self.spec.rate_hz * self.pace))
            if self._k >= self.n - 1:
                self.done.set()
            if self.faults.get(self._k) == "exception":
                return ExcCodes.DEVICE_BUSY
        if self._k < 0 or self._k >= self.n:
            return ExcCodes.DEVICE_FAILURE  # nothing (more) to give
        row = self.rows[self._k]
        for i in range(count):
            registers[address - start + i] = row.get((table, address + i), 0)
        return None

    def close(self) -> None:
        """Stop the server (its connections close) and release the ptys. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._loop.is_running() and self._server is not None:
            fut = asyncio.run_coroutine_threadsafe(self._server.shutdown(), self._loop)
            try:
                fut.result(5.0)
            except Exception:  # noqa: BLE001, S110 - a server already gone is closed
                pass
            self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5.0)
        if self._modem is not None:
            self._modem.close()
        self.done.set()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
