"""Site-file keys of a ``kind = "modbus"`` device (a polled Modbus RTU or TCP slave) and the
register codec the adapter and the simulated slave share.

Example (a data logger on Modbus TCP; RTU: ``port = "/dev/ttyUSB0"``, ``baudrate`` instead of
``host``)::

    [[devices]]
    id = "logger"
    kind = "modbus"
    host = "192.168.0.20"      # TCP: host and port (default 502); RTU: port is a serial path
    port = 502
    unit = 1                   # slave (device) id, 0..247
    poll_hz = 50.0             # one request per register table per poll, timed on the host
    timeout_s = 0.5            # per request; no answer in time is a "timeout" reject
    block_size = 50
    [[devices.channels]]
    name = "w:s4"
    address = 100              # first register (0-based protocol address)
    register = "holding"       # holding | input
    data_type = "float32"      # int16 | uint16 | int32 | uint32 | float32 | float64
    word_order = "big"         # big: the most significant register first
    byte_order = "big"         # big: each register's high byte first (the standard)
    unit = "mm"                # converted to SI like any channel; scale, offset, range too

The decoded number is the channel's raw value: ``si = raw * scale + offset`` as for serial
and CAN channels (``pipeline/core/site/devices.py``).
"""

from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

KINDS = ("modbus",)
REGISTERS = ("holding", "input")
#: read function code of each register table (Modbus application protocol)
FUNCTION_CODES = {"holding": 0x03, "input": 0x04}
ORDERS = ("big", "little")
#: data type -> (registers it spans, struct code)
DATA_TYPES = {"int16": (1, "h"), "uint16": (1, "H"), "int32": (2, "i"), "uint32": (2, "I"),
              "float32": (2, "f"), "float64": (4, "d")}
PARITIES = ("N", "E", "O")
#: registers one read request may ask for (Modbus application protocol, 0x03/0x04)
MAX_READ = 125



@dataclass(frozen=True)
class Register:
    """Where one channel's number lies: ``address`` (0-based) of the first of its registers in
    the ``register`` table, and how its registers make the number."""

    address: int
    register: str = "holding"
    data_type: str = "uint16"
    word_order: str = "big"
    byte_order: str = "big"

    @property
    def count(self) -> int:
        """Registers (16 bit each) the number spans."""
        return DATA_TYPES[self.data_type][0]


@dataclass(frozen=True)
class ModbusSettings:
    """A Modbus device's link: TCP (``host``, ``tcp_port``) or RTU (the DeviceSpec's ``port``
    and ``baudrate``, with ``parity``, ``stopbits``); ``unit``: slave id; ``timeout_s``: per
    request, s; ``registers``: one per channel, in the channels' order."""

    transport: str
    unit: int
    timeout_s: float
    registers: tuple[Register, ...]
    host: str = ""
    tcp_port: int = 502
    parity: str = "N"
    stopbits: int = 1


def decode(words: Sequence[int], reg: Register) -> float:
    """The number of ``reg`` from its registers (16-bit unsigned words, in address order)."""
    ws = list(words)
    if reg.word_order == "little":
        ws.reverse()
    order = "big" if reg.byte_order == "big" else "little"
    raw = b"".join(int(w).to_bytes(2, order) for w in ws)
    return float(struct.unpack(">" + DATA_TYPES[reg.data_type][1], raw)[0])


def encode(value: float, reg: Register) -> list[int]:
    """The registers (address order) that hold ``value`` as ``reg`` says (inverse of
    :func:`decode`; integer types take ``round(value)``, which must fit the type)."""
    code = DATA_TYPES[reg.data_type][1]
    raw = struct.pack(">" + code, round(value) if code not in "fd" else float(value))
    order = "big" if reg.byte_order == "big" else "little"
    ws = [int.from_bytes(raw[i:i + 2], order) for i in range(0, len(raw), 2)]
    if reg.word_order == "little":
        ws.reverse()
    return ws


def read_plan(registers: Sequence[Register]) -> list[tuple[str, int, int]]:
    """The read requests of one poll: (table, first address, count) covering every channel,
    one per table where the span fits one request (:data:`MAX_READ`), else one per run of
    channels that does."""
    plan = []
    for table in REGISTERS:
        regs = sorted((r for r in registers if r.register == table), key=lambda r: r.address)
        start = end = None
        for r in regs:
            if start is not None and r.address + r.count - start <= MAX_READ:
                end = max(end, r.address + r.count)
                continue
            if start is not None:
                plan.append((table, start, end - start))
            start, end = r.address, r.address + r.count
        if start is not None:
            plan.append((table, start, end - start))
    return plan


def device_keywords(ctx: Any, item: Mapping[str, Any], path: str,
                    channels: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The DeviceSpec keywords of a modbus device table whose common keys (and its channels'
    name, scale, unit, ...) the device validator has checked: ``port``, ``baudrate`` and
    ``modbus`` (:class:`ModbusSettings`). ``ctx``: that validator's checker, whose ``fail``
    names the file and the key."""
    kw: dict[str, Any] = {}
    unit = ctx.get(item, "unit", path, int, 1)
    if not 0 <= unit <= 247:
        raise ctx.fail(f"{path}.unit", f"slave id must be 0..247, got {unit}")
    timeout = ctx.number(item, "timeout_s", path, 0.5, positive=True)
    if "host" in item:
        host = ctx.get(item, "host", path, str)
        if not host.strip():
            raise ctx.fail(f"{path}.host", "must not be empty")
        port = ctx.get(item, "port", path, int, 502, what="TCP port number (with host)")
        if not 1 <= port <= 65535:
            raise ctx.fail(f"{path}.port", f"TCP port must be 1..65535, got {port}")
        for key in ("baudrate", "parity", "stopbits"):
            if key in item:
                raise ctx.fail(f"{path}.{key}", "only for Modbus RTU (a serial port); this "
                                                "device has a host: Modbus TCP")
        link: dict[str, Any] = {"transport": "tcp", "host": host, "tcp_port": port}
    else:
        kw["port"] = ctx.get(item, "port", path, str, what="serial port path (Modbus RTU; "
                             "Modbus TCP needs host)")
        kw["baudrate"] = ctx.get(item, "baudrate", path, int, 19200)
        if kw["baudrate"] < 1:
            raise ctx.fail(f"{path}.baudrate", f"must be >= 1, got {kw['baudrate']}")
        # allowed values: the schema's (pipeline/core/site/devices.py)
        parity = ctx.get(item, "parity", path, str, "N")
        stopbits = ctx.get(item, "stopbits", path, int, 1)
        link = {"transport": "rtu", "parity": parity, "stopbits": stopbits}
    registers = []
    for j, ch in enumerate(channels):
        where = f"{path}.channels[{j}]"
        if str(ch.get("name", "")).startswith("axle:"):
            raise ctx.fail(f"{where}.name", "modbus devices feed sample channels only")
        registers.append(parse_register(ctx, ch, where))
    check_overlap(ctx, registers, path)
    kw["modbus"] = ModbusSettings(unit=unit, timeout_s=timeout, registers=tuple(registers),
                                  **link)
    return kw


def parse_register(ctx: Any, item: Mapping[str, Any], path: str) -> Register:
    """The register of one channel table (its keys ``address``, ``register``, ``data_type``,
    ``word_order``, ``byte_order``; their allowed values checked by the schema)."""
    address = ctx.get(item, "address", path, int)
    if not 0 <= address <= 0xFFFF:
        raise ctx.fail(f"{path}.address", f"must be 0..65535, got {address}")
    defaults = {"register": "holding", "data_type": "uint16", "word_order": "big",
                "byte_order": "big"}
    kw = {key: ctx.get(item, key, path, str, default) for key, default in defaults.items()}
    reg = Register(address=address, **kw)
    if address + reg.count > 0x10000:
        raise ctx.fail(f"{path}.address", f"{reg.data_type} at {address} runs past register "
                                           "65535")
    return reg


def check_overlap(ctx: Any, registers: Sequence[Register], path: str) -> None:
    """No two channels read the same register of one table."""
    owner: dict[tuple[str, int], int] = {}
    for j, r in enumerate(registers):
        for a in range(r.address, r.address + r.count):
            if (r.register, a) in owner:
                raise ctx.fail(f"{path}.channels[{j}].address",
                               f"{r.register} register {a} is also read by "
                               f"channels[{owner[(r.register, a)]}]")
            owner[(r.register, a)] = j
