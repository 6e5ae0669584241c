"""Modbus RTU/TCP adapter: a slave's registers polled with pymodbus's synchronous client.

A Modbus slave answers requests; it does not stream. The host polls it at ``poll_hz`` (the
DeviceSpec's ``rate_hz``): poll ``k`` is due at ``s0 + k / poll_hz`` on the host's monotonic
clock (``s0``: the first poll after ``open()``), and asks every register table once
(:func:`pipeline.core.site.modbus.read_plan`: one ``read_holding_registers`` /
``read_input_registers`` per table when the channels' span fits one request). A host that comes
round late skips the polls it missed, never bunches them: their slots stay empty and the block
is cut with a ``gap`` event (``acquire/adapter.py``).

Time base (``time_source="host"``): poll ``k`` lies at ``d = k / poll_hz`` on the device's axis;
its answer arrived at ``a``. The host time ``T`` of poll 0 is the least ``a - d`` over the polls
of the first quarter second (``acquire/arrival_anchor.py``, as the serial adapter): the poll
answered soonest after it was due. Its samples are held until ``T`` is fixed, then stamped
``T + d``.

Rejects (counted in ``stats``, emitted as ``rejected`` events; the poll's slot stays empty):
``timeout`` (no answer within ``timeout_s``; ``raw`` is the request as ``<fc> <address>
<count>``), ``exception`` (the slave answered with a Modbus exception; ``raw`` is its function
and exception code), ``nonfinite`` (a float register holding NaN/inf), ``saturated`` (outside
the channel's ``range``). A TCP connection that is refused or lost is a device fault: the
acquisition loop reopens it. RTU over a serial port that has gone (unplugged) is a fault too;
a silent slave on a present port is a run of timeouts.

``poll(timeout)`` may block for up to ``timeout_s`` per request beyond ``timeout`` while a
slave is silent (pymodbus's client is synchronous).
"""

from __future__ import annotations

import logging
import struct
import time

import numpy as np

from acquire.adapter import Adapter
from acquire.arrival_anchor import ArrivalAnchor
from pipeline.core.block import Event
from pipeline.core.site.devices import DeviceSpec
from pipeline.core.site.modbus import FUNCTION_CODES, decode, read_plan

try:
    from pymodbus import FramerType
    from pymodbus.client import ModbusSerialClient, ModbusTcpClient
    from pymodbus.exceptions import ConnectionException, ModbusIOException
except ImportError as exc:  # pragma: no cover - pymodbus is a declared dependency
    raise ImportError("the modbus adapter needs pymodbus (pip install pymodbus)",
                      name="pymodbus") from exc

# pymodbus logs every unanswered request at ERROR with no handler of its own, which Python
# prints on stderr: the adapter counts them instead (a NullHandler keeps them off the terminal).
logging.getLogger("pymodbus").addHandler(logging.NullHandler())


def make_client(spec: DeviceSpec) -> ModbusTcpClient | ModbusSerialClient:
    """The pymodbus client of a modbus DeviceSpec (not connected; one try per request)."""
    mb = spec.modbus
    assert mb is not None
    if mb.transport == "tcp":
        return ModbusTcpClient(mb.host, port=mb.tcp_port, timeout=mb.timeout_s, retries=0,
                               reconnect_delay=0)
    return ModbusSerialClient(spec.resolve_port(), framer=FramerType.RTU,
                              baudrate=spec.baudrate, parity=mb.parity, stopbits=mb.stopbits,
                              timeout=mb.timeout_s, retries=0, reconnect_delay=0)


class ModbusAdapter(Adapter):
    """Registry kind ``modbus``: polls a slave's registers (see the module docstring)."""

    kind = "modbus"

    def __init__(self, spec: DeviceSpec) -> None:
        if spec.modbus is None:
            raise ValueError(f"device {spec.id!r}: kind 'modbus' needs its modbus settings")
        super().__init__(spec)
        self.settings = spec.modbus
        self._plan = read_plan(self.settings.registers)
        self._period_ns = 1e9 / spec.rate_hz
        self._client: ModbusTcpClient | ModbusSerialClient | None = None
        self._anchor = ArrivalAnchor(1.0)
        self._mapped = False
        self._s0: int | None = None  # monotonic ns at which poll 0 was due
        self._next = 0  # index of the next poll
        # polls read before the anchor is fixed: (poll index, {channel: value}, arrival ns)
        self._held: list[tuple[int, dict[str, float], int]] = []
        self.polls = 0  # polls sent (every table asked once)

    # ---- hooks --------------------------------------------------------------------------

    def _open_device(self) -> None:
        client = make_client(self.spec)
        try:
            if not client.connect():
                raise ConnectionRefusedError(f"cannot connect to {self._where()}")
        except Exception:
            client.close()
            raise
        self._client = client

    def _on_open(self) -> None:
        self._anchor.reset()
        self._mapped = False
        self._s0 = None
        self._next = 0
        self._held = []
        self._reset_timers()

    def _close_device(self) -> None:
        try:
            self._anchor.fix()  # a run shorter than the anchor's span: the polls so far
            self._release_held(time.time_ns())
        finally:
            client, self._client = self._client, None
            if client is not None:
                client.close()

    def _read(self, timeout: float) -> None:
        now = time.monotonic_ns()
        if self._s0 is None:
            self._s0 = now
        due = self._s0 + round(self._next * self._period_ns)
        if due > now:
            wait_ns = due - now
            if wait_ns > timeout * 1e9:
                time.sleep(timeout)  # pacing the polls, not waiting on anything
                self._release_held(time.time_ns())
                return
            time.sleep(wait_ns / 1e9)
        else:  # late: the polls whose time has passed are skipped, not sent in a burst
            self._next = max(self._next, int((now - self._s0) // self._period_ns))
        self._poll(self._next)
        self._next += 1

    # ---- one poll -----------------------------------------------------------------------

    def _where(self) -> str:
        mb = self.settings
        return (f"{mb.host}:{mb.tcp_port}" if mb.transport == "tcp"
                else f"{self.spec.resolve_port()} at {self.spec.baudrate} Bd")

    def _poll(self, k: int) -> None:
        client = self._client
        assert client is not None
        self.polls += 1
        unit = self.settings.unit
        words: dict[tuple[str, int], int] = {}
        for table, address, count in self._plan:
            read = (client.read_holding_registers if table == "holding"
                    else client.read_input_registers)
            request = struct.pack(">BHH", FUNCTION_CODES[table], address, count)
            try:
                rr = read(address, count=count, device_id=unit)
            except ConnectionException as exc:
                raise ConnectionError(f"{self._where()}: {exc}") from exc
            except ModbusIOException:
                self._emit_reject("timeout", request, "", time.time_ns(), table=table,
                                  address=address, count=count, poll=k)
                return
            if rr.isError():
                code = int(getattr(rr, "exception_code", 0))
                self._emit_reject("exception", bytes([rr.function_code & 0xFF, code]), "",
                                  time.time_ns(), table=table, address=address, count=count,
                                  exception_code=code, poll=k)
                return
            regs = list(rr.registers)
            if len(regs) < count:
                self._emit_reject("truncated", request, "", time.time_ns(), table=table,
                                  address=address, count=count, poll=k)
                return
            for i, w in enumerate(regs[:count]):
                words[(table, address + i)] = int(w)
        arrival = time.time_ns()
        values: dict[str, float] = {}
        for ch, reg in zip(self.spec.channels, self.settings.registers, strict=True):
            raw_words = [words[(reg.register, reg.address + i)] for i in range(reg.count)]
            si = decode(raw_words, reg) * ch.scale + ch.offset
            reason = ("nonfinite" if not np.isfinite(si) else "saturated"
                      if ch.range is not None and not ch.range[0] <= si <= ch.range[1] else "")
            if reason:
                raw = b"".join(w.to_bytes(2, "big") for w in raw_words)
                self._emit_reject(reason, raw, ch.name, arrival, poll=k)
                continue
            values[ch.name] = si
        self._anchor.offer(round(k * self._period_ns), arrival)
        self._held.append((k, values, arrival))
        self._release_held(arrival)

    def _release_held(self, now_ns: int) -> None:
        """Once the anchor is fixed, emit its clock_map (once) and the held polls at ``T + d``."""
        anchor = self._anchor
        if not anchor.settle(now_ns):
            return
        T = anchor.host_ns
        assert T is not None
        if not self._mapped:
            self._mapped = True
            data = {"sample_index": 0, "host_ns": T, "rate_hz": self.spec.rate_hz,
                    "time_source": "host", "anchor": anchor.describe()}
            self._emit(Event(kind="clock_map", time_ns=T, source=self.id, data=data))
        held, self._held = self._held, []
        for k, values, arrival in held:
            t = T + round(k * self._period_ns)
            for name, v in values.items():
                self._emit_timed(name, np.array([v]), np.array([t], dtype=np.int64))
            self.stats.host_lag_ns = arrival - t
