"""Device configuration: validate the TOML ``[[devices]]`` array of tables into :class:`DeviceSpec`.

Example (serial laser, Keyence-style ASCII)::

    [[devices]]
    id = "laser4"
    kind = "serial"            # serial | can | sim_serial | sim_can | modbus | canopen
                               # (modbus, canopen, j1939: docs/instruments.md)
    port = "/dev/serial/by-id/usb-KEYENCE-if00"   # opened by path at every (re)open
    baudrate = 115200
    protocol = "keyence"       # keyence | plain | plain_ts | binary  (acquire/serial/protocols.py)
                               # | ascii | frame | optoncdt  (pipeline/core/site/serial_formats.py)
    rate_hz = 1000.0           # declared stream rate, Hz
    block_size = 100           # samples per block
    frames = false             # true: the channels' blocks of one time as one bridgeid.FrameBlock
    [[devices.channels]]
    name = "w:s4"              # channel this device feeds
    unit = "mm"                # the device's unit: converted to SI (m) by pipeline.core.units
    offset = 0.0               # SI, added after the conversion
    range = [-0.5, 0.5]        # SI; outside = saturated -> rejected
    head = 0                   # keyence head / binary channel byte (default 0)

CAN (DBC-decoded; ``dbc`` defaults to the shipped ``pipeline/core/dbc/bridgeid.dbc``; a relative path
is resolved against the directory of the configuration file)::

    [[devices]]
    id = "can0"
    kind = "can"
    interface = "socketcan"    # python-can interface: socketcan | virtual | slcan | ...
    channel = "can0"
    bitrate = 500000
    rate_hz = 1000.0
    bus_options = { sleep_after_open = 0.0 }   # passed as-is to can.Bus
    [[devices.channels]]
    message = "DISP_A"
    signal = "Disp1"           # DBC physical unit (mm) ...
    name = "w:s4"
    scale = 0.001              # ... times scale -> SI (m)
    counter = "seq"            # the signal counting DISP_A's frames (default: one named Counter)
    # period_ms = 1.0          # ... or, without a counter: the frame period (default: the DBC's
                               # GenMsgCycleTime); must agree with rate_hz (acquire/can_adapter)

Channel units: ``unit`` (e.g. ``"mm"``, ``"µm/m"``, ``"kN"``) is the unit the device sends; it is
converted to the family's SI unit (``pipeline.core.units.convert``, family from the name's
prefix) and a ``scale`` given beside it must agree (else an error); a unit of another dimension
(``"V"``) takes ``scale`` as its calibration. Without ``unit``, ``scale`` is raw -> SI as before.
The older key ``units`` is either the family's SI unit (a label: ``scale`` stays raw -> SI) or
read as ``unit``; never both keys. Defaults: a preset's output unit (``optoncdt``: mm), a CAN
signal's DBC unit (when the DBC is read: ``check_files``).

A channel whose name starts with ``axle:`` is an event channel: each frame of its message
becomes ``Event(kind="axle", data={"detector": <signal value>})`` (see ``acquire/axle_detector``).

Port re-resolution: ``port`` is opened by path on every (re)open, so a udev-style symlink that is
repointed when the device comes back is followed. From Python, ``DeviceSpec.port`` may also be a
callable returning the path.

Every error is a :class:`~pipeline.core.errors.ConfigError` naming the file (``where``), the key path
(e.g. ``devices[1].channels[0].scale``) and the reason.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# Imported by module name, not from the package: the package's face imports this module.
import pipeline.core.site.can_timing as can_timing  # noqa: PLR0402
import pipeline.core.site.canopen as canopen_keys
import pipeline.core.site.modbus as modbus  # noqa: PLR0402
import pipeline.core.site.serial_formats as serial_formats  # noqa: PLR0402
from pipeline.core.dbc import BRIDGEID_DBC
from pipeline.core.errors import ConfigError
from pipeline.core.site.channel_units import DeviceUnit, channel_unit, dbc_units, no_device_unit
from pipeline.core.site.paths import site_relative
from pipeline.core.site.schema import NUM, Key, declare
from pipeline.core.site.table import Table, read_text, read_toml
from pipeline.core.text import id_error

#: Fastest device, Hz, and the longest block, s (samples are held until a block is full).
MAX_RATE_HZ = 1.0e6
MAX_BLOCK_S = 60.0

KINDS = ("serial", "can", "sim_serial", "sim_can", *modbus.KINDS, *canopen_keys.KINDS)
PROTOCOLS = ("keyence", "plain", "plain_ts", "binary", "ascii", "frame", "optoncdt")
DEFAULT_DBC = BRIDGEID_DBC

#: SI unit by channel quantity prefix (the part before ":").
UNITS_BY_PREFIX = {"w": "m", "x": "m", "u": "m", "F": "N", "e": "1", "a": "m/s^2", "v": "m/s",
                   "T": "K", "axle": ""}

_CHANNEL_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*:[A-Za-z0-9_.\-]+$")


@dataclass(frozen=True)
class ChannelSpec:
    """One channel a device feeds.

    name: channel name, e.g. ``"w:s4"``; ``"axle:<x>"`` makes it an event channel.
    scale, offset: raw (or DBC physical) -> SI: ``si = raw * scale + offset``.
    range: SI (lo, hi) limits; a value outside is rejected as ``"saturated"``. None = no limit.
    units: SI unit string (default from the name's prefix, see ``UNITS_BY_PREFIX``).
    unit: the unit the device sends, already folded into scale/offset ("" = none declared).
    head: serial head index / binary channel byte / ascii value group / frame field.
    message, signal: CAN DBC message and signal names.
    counter, period_ms: CAN: how lost frames of the message are seen -- the signal counting its
    frames (default: a signal named ``Counter``), else its period, ms (default: the DBC's
    ``GenMsgCycleTime``); stated on any channel of the message (see ``acquire/can_adapter``).
    """

    name: str
    scale: float = 1.0
    offset: float = 0.0
    range: tuple[float, float] | None = None
    units: str = ""
    head: int = 0
    message: str = ""
    signal: str = ""
    unit: str = ""
    counter: str = ""
    period_ms: float | None = None

    def __post_init__(self) -> None:
        if not self.units:
            prefix = self.name.split(":", 1)[0]
            object.__setattr__(self, "units", UNITS_BY_PREFIX.get(prefix, ""))

    @property
    def is_event(self) -> bool:
        """True for event channels (axle detectors) that produce Events instead of samples."""
        return self.name.startswith("axle:")


@dataclass(frozen=True)
class DeviceSpec:
    """A validated device.

    id: device id; kind: registry kind; rate_hz: declared sample rate, Hz; block_size: samples
    per block; frames: publish the blocks of all channels that share a start as one frame
    (:class:`~pipeline.core.block.FrameBlock`) instead of one message per channel. Serial: port (path or callable returning one), baudrate, protocol, max_line
    (bytes). CAN: interface, can_channel, bitrate (bit/s or None), dbc (path), bus_options.
    Simulated devices: pace (None = as fast as the transport accepts, else × real time).
    """

    id: str
    kind: str
    rate_hz: float
    channels: tuple[ChannelSpec, ...]
    block_size: int = 100
    frames: bool = False
    port: str | Callable[[], str] | None = None
    baudrate: int = 115200
    protocol: str = ""
    max_line: int = 256
    interface: str = ""
    can_channel: str = ""
    bitrate: int | None = None
    dbc: str = DEFAULT_DBC
    bus_options: Mapping[str, Any] = field(default_factory=dict)
    pace: float | None = None
    serial_format: serial_formats.AsciiFormat | serial_formats.FrameFormat | None = None
    modbus: modbus.ModbusSettings | None = None  # kind "modbus" (pipeline/core/site/modbus.py)
    canopen: canopen_keys.CanopenSettings | None = None  # kind "canopen" (.../site/canopen.py)
    j1939: bool = False  # CAN: extended messages matched on their PGN, any source address

    def resolve_port(self) -> str:
        """The port path to open now (calls ``port`` if it is a callable)."""
        port = self.port() if callable(self.port) else self.port
        if not port:
            raise ConfigError(f"device {self.id!r}: no port")
        return str(port)

    def channel(self, name: str) -> ChannelSpec:
        for ch in self.channels:
            if ch.name == name:
                return ch
        raise KeyError(name)


# ---- schema ---------------------------------------------------------------------------------

_SERIAL, _CAN, _SIM = ("serial", "sim_serial"), ("can", "sim_can"), ("sim_serial", "sim_can")
_MODBUS, _CANOPEN = tuple(modbus.KINDS), tuple(canopen_keys.KINDS)
#: kinds with a declared sample rate (a Modbus device is polled at poll_hz)
_RATED = (*_SERIAL, *_CAN, *_CANOPEN)

DEVICE = declare(
    "devices", "An acquisition device: its `kind` says which keys it takes (serial: a "
    "sensor on a serial port; can: DBC-decoded CAN frames; sim_serial / sim_can: simulated "
    "devices speaking the same protocols on a pty / python-can's virtual bus).",
    Key("id", str, doc="unique device id"),
    Key("kind", str, choices=KINDS, doc="the adapter kind"),
    Key("rate_hz", NUM, unit="Hz", positive=True, when=_RATED,
        doc="declared sample rate, ≤ 1 MHz"),
    Key("poll_hz", NUM, unit="Hz", positive=True, when=_MODBUS,
        doc="polls per second: one sample of every channel per poll, ≤ 1 MHz"),
    Key("block_size", int, 100, doc="samples per block, ≥ 1, at most 60 s of them"),
    Key("frames", bool, False, doc="publish the channels' blocks of one time as one frame"),
    Key("channels", list, doc="the channels it feeds ([[devices.channels]]), at least one"),
    Key("port", (str, int), when=("serial", *_MODBUS),
        default_doc="required (serial, Modbus RTU); 502 (Modbus TCP)",
        doc="serial port path, opened at every (re)open; a Modbus TCP device: the TCP port"),
    Key("host", str, None, when=_MODBUS, default_doc="none: Modbus RTU on `port`",
        doc="Modbus TCP host (an address on the slave's network)"),
    Key("unit", int, 1, when=_MODBUS, doc="the Modbus slave (unit) id, 0..247"),
    Key("timeout_s", NUM, 0.5, "s", positive=True, when=_MODBUS,
        doc="a request not answered within it is a rejected poll (timeout)"),
    Key("parity", str, "N", choices=modbus.PARITIES, when=_MODBUS, doc="Modbus RTU parity"),
    Key("stopbits", int, 1, choices=(1, 2), when=_MODBUS, doc="Modbus RTU stop bits"),
    Key("baudrate", int, 115200, "bit/s", when=(*_SERIAL, *_MODBUS),
        default_doc="115200 (serial); 19200 (Modbus RTU)", doc="serial speed, ≥ 1"),
    Key("protocol", str, choices=PROTOCOLS, when=_SERIAL, doc="keyence | plain | plain_ts | "
        "binary (built in), ascii | frame (described here), optoncdt (preset)"),
    Key("max_line", int, 256, "byte", when=_SERIAL,
        doc="longest line read, ≥ 8 (≤ 1024 for ascii)"),
    Key("pattern", str, when=_SERIAL, requires=("protocol", "ascii"),
        doc="regular expression of one record; value group k feeds head k; no nested "
        "quantifiers such as (\\d+)+"),
    Key("decimal", str, ".", when=_SERIAL, requires=("protocol", "ascii"),
        doc="decimal separator, '.' or ','"),
    Key("timestamp_group", int, None, when=_SERIAL, requires=("protocol", "ascii"),
        doc="group of a device time field, in s"),
    Key("terminator", str, "", when=_SERIAL, requires=("protocol", "ascii"),
        doc="one punctuation byte ending a record besides CR / LF"),
    Key("sim_format", str, "", when=_SERIAL, requires=("protocol", "ascii"),
        doc="what a simulated device prints, e.g. '{0} mm\\r\\n' (sim_serial: required)"),
    Key("frame", dict, when=_SERIAL, requires=("protocol", "frame"),
        doc="the binary frame ([devices.frame])"),
    Key("measuring_range_mm", NUM, unit="mm", positive=True, when=_SERIAL,
        requires=("protocol", "optoncdt"), doc="the optoNCDT's measuring range"),
    Key("interface", str, when=(*_CAN, *_CANOPEN), default_doc="required (can); 'virtual' (sim_can)",
        doc="python-can interface: socketcan | virtual | slcan | …"),
    Key("channel", str, when=(*_CAN, *_CANOPEN), default_doc="required (can); 'bridgeid-<id>' (sim_can)",
        doc="python-can channel"),
    Key("bitrate", int, None, "bit/s", when=(*_CAN, *_CANOPEN), doc="CAN bit rate"),
    Key("j1939", bool, False, when=_CAN, doc="match every extended message on its J1939 "
        "parameter group (PGN), from any source address"),
    Key("eds", str, when=_CANOPEN, doc="the node's EDS or DCF file (relative: to the site "
        "file); its TPDO mapping says which frames carry which objects"),
    Key("node_id", int, when=_CANOPEN, doc="the CANopen node id, 1..127"),
    Key("dbc", str, DEFAULT_DBC, when=_CAN, default_doc="the shipped bridgeid.dbc",
        doc="DBC file (relative: to the site file)"),
    Key("bus_options", dict, {}, when=(*_CAN, *_CANOPEN), doc="passed as-is to can.Bus (strings, numbers, "
        "booleans)"),
    Key("pace", NUM, None, positive=True, when=_SIM, default_doc="as fast as possible",
        doc="× real time"),
    array=True, variant="kind",
)
BUS_OPTIONS = declare("devices.bus_options", "Keyword arguments of `can.Bus`.",
                      open="a can.Bus keyword argument")
CHANNEL = declare(
    "devices.channels", "A channel a device feeds: `si = raw · scale + offset` (raw in "
    "`unit`, converted to the channel family's SI unit). `axle:<x>` channels are events.",
    Key("name", str, doc="channel name '<quantity>:<id>' (e.g. 'w:s4')"),
    Key("scale", NUM, 1.0, doc="raw → SI factor; non-zero (with a unit of the family: must "
        "agree with it)"),
    Key("offset", NUM, 0.0, doc="added after the conversion, in the channel's SI unit"),
    Key("range", list, None, doc="[lo, hi] in SI; a value outside is rejected as saturated"),
    Key("unit", str, "", default_doc="the preset's or DBC signal's unit",
        doc="the unit the device sends (any unit pint reads)"),
    Key("units", str, "", doc="older spelling: the family's SI label, or read as unit"),
    Key("head", int, 0, when=("serial",), doc="head / value group / frame field, 0..255"),
    Key("message", str, when=("can",), doc="DBC message name"),
    Key("object", str, when=("canopen",), doc="the object sent in a TPDO: its EDS name or "
        "'0xINDEX:SUB'"),
    Key("address", int, when=("modbus",), doc="the first register (0-based), 0..65535"),
    Key("register", str, "holding", choices=modbus.REGISTERS, when=("modbus",),
        doc="the register table read (function 0x03 / 0x04)"),
    Key("data_type", str, "uint16", choices=tuple(modbus.DATA_TYPES), when=("modbus",),
        doc="how its registers make the number"),
    Key("word_order", str, "big", choices=modbus.ORDERS, when=("modbus",),
        doc="register order of a 32/64-bit number (big: most significant first)"),
    Key("byte_order", str, "big", choices=modbus.ORDERS, when=("modbus",),
        doc="byte order within a register"),
    Key("signal", str, when=("can",), doc="DBC signal name"),
    Key("counter", str, "", when=("can", "canopen"), default_doc="a signal named Counter",
        doc="the signal counting the message's frames"),
    Key("period_ms", NUM, None, "ms", positive=True, when=("can", "canopen"),
        default_doc="the DBC's GenMsgCycleTime", doc="the message's period, without a counter"),
    array=True, variant="family",
)

#: device keys of one serial protocol only
_PROTOCOL_KEYS = {k.name: k.requires[1] for k in DEVICE.keys if k.requires}


class _Keys:
    """The key reader the Modbus and CANopen modules take (:mod:`.modbus`, :mod:`.canopen`):
    ``get``/``number`` of any table of a device by its key path, through that table's schema
    (the keys are declared above), and ``fail``/``error`` that name the file and the key."""

    def __init__(self, t: Table) -> None:
        self._t = t
        self.where = t.where

    def get(self, item: Mapping[str, Any], key: str, path: str, kind=None, default=...,
            what: str = "") -> Any:
        return Table(item, self.where, path).get(key, kind, default)

    def number(self, item: Mapping[str, Any], key: str, path: str, default=...,
               positive: bool = False) -> float | None:
        value = Table(item, self.where, path).get(key, NUM, default, positive=positive)
        return None if value is None else float(value)

    def error(self, key: str, why: str) -> ConfigError:
        return self._t.error(key, why)

    fail = error


def parse_devices(items: Sequence[Mapping[str, Any]], where: str, *,
                  check_files: bool = True) -> list[DeviceSpec]:
    """Validate a parsed TOML ``[[devices]]`` list; ``where`` (the file) prefixes every error.
    check_files: a CAN device's DBC must exist and hold its messages and signals (off for a
    site file stored in a log, read on another machine)."""
    if not isinstance(items, Sequence) or isinstance(items, (str, bytes)):
        raise ConfigError(f"{where}: devices: expected an array of tables, got "
                          f"{type(items).__name__}")
    specs: list[DeviceSpec] = []
    seen_ids: dict[str, int] = {}
    seen_channels: dict[str, str] = {}
    for i, item in enumerate(items):
        path = f"devices[{i}]"
        t = Table(item, where, path)
        spec = _parse_device(t, item, path, where, check_files)
        if spec.id in seen_ids:
            t.fail(f"{path}.id", f"duplicate device id {spec.id!r} "
                                 f"(also devices[{seen_ids[spec.id]}])")
        seen_ids[spec.id] = i
        for ch in spec.channels:
            if ch.name in seen_channels:
                t.fail(f"{path}.channels", f"channel {ch.name!r} is also fed by device "
                                           f"{seen_channels[ch.name]!r}")
            seen_channels[ch.name] = spec.id
        specs.append(spec)
    return specs


def _parse_device(t: Table, item: Mapping[str, Any], path: str, where: str,
                  check_files: bool = True) -> DeviceSpec:
    kind = t.get("kind")
    t.done(variant=kind)
    dev_id = t.get("id")
    if not dev_id.strip():
        t.fail(f"{path}.id", "must not be empty")
    if why := id_error(dev_id):
        t.fail(f"{path}.id", why)
    rate = t.get("poll_hz" if kind in _MODBUS else "rate_hz")
    block_size = t.get("block_size")
    if block_size < 1:
        t.fail(f"{path}.block_size", f"must be >= 1, got {block_size}")
    rate_key = "poll_hz" if kind in _MODBUS else "rate_hz"
    if rate > MAX_RATE_HZ:
        t.fail(f"{path}.{rate_key}", f"{rate:g} Hz; at most {MAX_RATE_HZ:g} Hz")
    if block_size > MAX_BLOCK_S * rate:
        # samples are held until a block is full: a block of 10^12 never came, memory grew
        t.fail(f"{path}.block_size", f"{block_size} samples = {block_size / rate:.3g} s at "
                                     f"{rate:g} Hz; a block spans at most {MAX_BLOCK_S:g} s")
    family = ("serial" if kind in _SERIAL else "modbus" if kind in _MODBUS else
              "canopen" if kind in _CANOPEN else "can")
    kw: dict[str, Any] = {"frames": t.get("frames")}
    if kind in _SIM:
        kw["pace"] = t.get("pace")
    if family == "serial":
        if kind == "serial":
            kw["port"] = t.get("port", str)
        kw["baudrate"] = t.get("baudrate")
        if kw["baudrate"] < 1:
            t.fail(f"{path}.baudrate", f"must be >= 1, got {kw['baudrate']}")
        protocol = t.get("protocol")
        kw["protocol"] = protocol
        for key, proto in _PROTOCOL_KEYS.items():
            if key in item and proto != protocol:
                t.fail(f"{path}.{key}", f"only for protocol {proto!r} (this device: "
                                        f"{protocol!r})")
        kw["max_line"] = t.get("max_line")
        if kw["max_line"] < 8:
            t.fail(f"{path}.max_line", f"must be >= 8, got {kw['max_line']}")
        if protocol == "ascii" and kw["max_line"] > serial_formats.MAX_ASCII_LINE:
            # the longest record the pattern is run on: see serial_formats.MAX_ASCII_LINE
            t.fail(f"{path}.max_line", f"at most {serial_formats.MAX_ASCII_LINE} bytes for "
                                       f"protocol 'ascii', got {kw['max_line']}")
    elif family in ("can", "canopen"):  # modbus: its keys are read with its registers
        sim = kind == "sim_can"
        kw["interface"] = t.get("interface", default="virtual" if sim else ...)
        kw["can_channel"] = t.get("channel", default=f"bridgeid-{dev_id}" if sim else ...)
        kw["bitrate"] = t.get("bitrate")
        if family == "canopen":
            kw.update(canopen_keys.device_keywords(_Keys(t), item, path, where, check_files))
        else:
            kw["j1939"] = t.get("j1939")
        dbc_path = Path(site_relative(t.get("dbc"), where))
        if check_files and not dbc_path.exists():
            t.fail(f"{path}.dbc", f"DBC file {str(dbc_path)!r} not found")
        kw["dbc"] = str(dbc_path)
        opts = t.get("bus_options")
        for key, value in opts.items():
            if not isinstance(value, (str, int, float, bool)):
                t.fail(f"{path}.bus_options.{key}", "expected a string, number or bool, "
                                                    f"got {type(value).__name__}")
        kw["bus_options"] = dict(opts)
    raw_channels = t.get("channels")
    if not raw_channels:
        t.fail(f"{path}.channels", "needs at least one channel")
    default_unit = _default_unit(family, kw, check_files)
    channels = tuple(_parse_channel(Table(c, where, f"{path}.channels[{j}]"), c, family,
                                    default_unit)
                     for j, c in enumerate(raw_channels))
    if family == "modbus":
        kw.update(modbus.device_keywords(_Keys(t), item, path, raw_channels))
    if family == "canopen":
        channels = canopen_keys.resolve(_Keys(t), channels, kw["canopen"], path, rate,
                                        check_files)
    if family == "serial":
        kw["serial_format"] = serial_formats.device_format(
            item, where, path, kw["protocol"], [ch.head for ch in channels], kind == "sim_serial")
    _check_channels(t, channels, path, family, kw.get("protocol", ""),
                    kw.get("dbc", "") if check_files else "", rate)
    return DeviceSpec(id=dev_id, kind=kind, rate_hz=rate, block_size=block_size,
                      channels=channels, **kw)


def _default_unit(family: str, kw: Mapping[str, Any], check_files: bool) -> DeviceUnit:
    """The unit a device sends when a channel declares none: a preset's, a DBC signal's."""
    if family == "serial":
        return serial_formats.preset_unit(kw["protocol"])
    if family in ("modbus", "canopen"):
        return no_device_unit
    return dbc_units(kw["dbc"]) if check_files else no_device_unit


def _parse_channel(t: Table, item: Mapping[str, Any], family: str,
                   default_unit: DeviceUnit) -> ChannelSpec:
    t.done(variant=family)
    path = t.path
    name = t.get("name")
    if not _CHANNEL_RE.match(name):
        t.fail(f"{path}.name", f"channel name {name!r} is not '<quantity>:<id>' (e.g. 'w:s4')")
    scale = t.get("scale")
    if scale == 0.0:
        t.fail(f"{path}.scale", "must not be 0")
    offset = t.get("offset")
    rng = None
    if "range" in item:
        r = item["range"]
        if (not isinstance(r, list) or len(r) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in r)):
            t.fail(f"{path}.range", f"expected [lo, hi] numbers, got {r!r}")
        lo, hi = float(r[0]), float(r[1])
        if not lo < hi:
            t.fail(f"{path}.range", f"needs lo < hi, got {r!r}")
        rng = (lo, hi)
    if not name.startswith("axle:"):
        cu = channel_unit(item, t.where, path, name, UNITS_BY_PREFIX.get(name.split(":")[0], ""),
                          scale if "scale" in item else None, offset, default_unit)
        scale, offset, label, unit = cu.scale, cu.offset, cu.label, cu.unit
    else:
        label, unit = t.get("units"), ""
    kw: dict[str, Any] = {}
    if family == "serial":
        head = t.get("head")
        if not 0 <= head <= 255:
            t.fail(f"{path}.head", f"must be 0..255, got {head}")
        kw["head"] = head
    elif family == "canopen":
        kw.update(canopen_keys.channel_keywords(_Keys(t), item, t.path))
    elif family == "can":
        kw["message"] = t.get("message")
        kw["signal"] = t.get("signal")
        kw["counter"] = t.get("counter")
        kw["period_ms"] = t.get("period_ms")
    return ChannelSpec(name=name, scale=scale, offset=offset, range=rng, units=label, unit=unit,
                       **kw)


def _check_channels(ctx: Table, channels: tuple[ChannelSpec, ...], path: str, family: str,
                    protocol: str, dbc: str, rate_hz: float) -> None:
    names: dict[str, int] = {}
    for j, ch in enumerate(channels):
        if ch.name in names:
            raise ctx.error(f"{path}.channels[{j}].name", f"duplicate channel {ch.name!r}")
        names[ch.name] = j
    if family == "serial":
        heads: dict[int, int] = {}
        for j, ch in enumerate(channels):
            if ch.is_event:
                raise ctx.error(f"{path}.channels[{j}].name", "serial devices feed sample "
                                                             "channels only")
            if ch.head in heads:
                raise ctx.error(f"{path}.channels[{j}].head", f"head {ch.head} already used by "
                                                             f"channels[{heads[ch.head]}]")
            heads[ch.head] = j
        if protocol in ("plain", "plain_ts") and len(channels) != 1:
            raise ctx.error(f"{path}.channels", f"protocol {protocol!r} carries one channel, "
                                               f"got {len(channels)}")
        return
    if family in ("modbus", "canopen"):
        return  # checked with their keys (pipeline/core/site/modbus.py, canopen.py)
    can_timing.check_timing_keys(ctx, channels, path)
    if not dbc:
        return  # DBC not checked (check_files off)
    from pipeline.core.dbc import load_dbc  # cantools is imported only for CAN devices

    try:
        db = load_dbc(dbc)
    except Exception as exc:  # cantools raises its own parse errors
        raise ctx.error(f"{path}.dbc", f"cannot load DBC {dbc!r}: {exc}") from exc
    for j, ch in enumerate(channels):
        try:
            msg = db.get_message_by_name(ch.message)
        except KeyError:
            raise ctx.error(f"{path}.channels[{j}].message",
                           f"no message {ch.message!r} in {dbc}") from None
        if ch.signal not in {s.name for s in msg.signals}:
            raise ctx.error(f"{path}.channels[{j}].signal",
                           f"no signal {ch.signal!r} in message {ch.message!r} of {dbc}")
    can_timing.check_timing(ctx, db, channels, path, rate_hz)


def load_devices_toml(path: str | Path) -> list[DeviceSpec]:
    """Read ``[[devices]]`` from a TOML file (convenience for tools and tests), by the site
    file's reader (:func:`~pipeline.core.site.table.read_toml`)."""
    raw = read_toml(read_text(path), str(path))
    return parse_devices(raw.get("devices", []), str(path))
