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

import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# Imported by module name, not from the package: the package's face imports this module.
import pipeline.core.site.can_timing as can_timing  # noqa: PLR0402
import pipeline.core.site.canopen as canopen_keys  # noqa: PLR0402
import pipeline.core.site.modbus as modbus  # noqa: PLR0402
import pipeline.core.site.serial_formats as serial_formats  # noqa: PLR0402
from pipeline.core.dbc import BRIDGEID_DBC
from pipeline.core.errors import ConfigError
from pipeline.core.site.channel_units import DeviceUnit, channel_unit, dbc_units, no_device_unit
from pipeline.core.site.paths import site_relative

KINDS = ("serial", "can", "sim_serial", "sim_can", *modbus.KINDS, *canopen_keys.KINDS)
PROTOCOLS = ("keyence", "plain", "plain_ts", "binary", "ascii", "frame", "optoncdt")
#: device keys of one serial protocol only
_PROTOCOL_KEYS = {"pattern": "ascii", "decimal": "ascii", "timestamp_group": "ascii",
                  "terminator": "ascii", "sim_format": "ascii", "frame": "frame",
                  "measuring_range_mm": "optoncdt"}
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


# ---- validation -----------------------------------------------------------------------------

_COMMON = {"id", "kind", "rate_hz", "block_size", "frames", "channels"}
_DEVICE_KEYS = {
    "serial": _COMMON | {"port", "baudrate", "protocol", "max_line"} | set(_PROTOCOL_KEYS),
    "sim_serial": _COMMON | {"baudrate", "protocol", "max_line", "pace"} | set(_PROTOCOL_KEYS),
    "can": _COMMON | {"interface", "channel", "bitrate", "dbc", "bus_options", "j1939"},
    "sim_can": _COMMON | {"interface", "channel", "bitrate", "dbc", "bus_options", "pace",
                          "j1939"},
    "modbus": modbus.DEVICE_KEYS,
    "canopen": canopen_keys.DEVICE_KEYS,
}
_CHANNEL_KEYS = {
    "serial": {"name", "scale", "offset", "range", "units", "unit", "head"},
    "can": {"name", "scale", "offset", "range", "units", "unit", "message", "signal",
            "counter", "period_ms"},
    "modbus": {"name", "scale", "offset", "range", "units", "unit"} | modbus.CHANNEL_KEYS,
    "canopen": canopen_keys.CHANNEL_KEYS,
}


class _Ctx:
    """Builds error messages naming the file and the key path."""

    def __init__(self, where: str) -> None:
        self.where = where

    def fail(self, path: str, reason: str) -> ConfigError:
        return ConfigError(f"{self.where}: {path}: {reason}")

    def get(self, table: Mapping[str, Any], key: str, path: str, kind: type | tuple[type, ...],
            default: Any = ..., what: str = "") -> Any:
        if key not in table:
            if default is ...:
                raise self.fail(f"{path}.{key}", "missing required key")
            return default
        value = table[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        # bool is an int subclass; a flag where a number belongs is an error, not 1/0.
        if isinstance(value, bool) and bool not in kinds or not isinstance(value, kinds):
            name = what or " or ".join(k.__name__ for k in kinds)
            raise self.fail(f"{path}.{key}", f"expected {name}, got {type(value).__name__} "
                                             f"{value!r}")
        return value

    def number(self, table: Mapping[str, Any], key: str, path: str, default: Any = ...,
               positive: bool = False) -> float:
        value = self.get(table, key, path, (int, float), default, what="number")
        if value is None:
            return value
        value = float(value)
        if not math.isfinite(value):
            raise self.fail(f"{path}.{key}", f"must be finite, got {value!r}")
        if positive and not value > 0:
            raise self.fail(f"{path}.{key}", f"must be > 0, got {value!r}")
        return value

    def unknown(self, table: Mapping[str, Any], allowed: set[str], path: str) -> None:
        extra = sorted(set(table) - allowed)
        if extra:
            raise self.fail(f"{path}.{extra[0]}", f"unknown key (allowed: {', '.join(sorted(allowed))})")


def parse_devices(items: Sequence[Mapping[str, Any]], where: str, *,
                  check_files: bool = True) -> list[DeviceSpec]:
    """Validate a parsed TOML ``[[devices]]`` list; ``where`` (the file) prefixes every error.
    check_files: a CAN device's DBC must exist and hold its messages and signals (off for a
    site file stored in a log, read on another machine)."""
    ctx = _Ctx(where)
    if not isinstance(items, Sequence) or isinstance(items, (str, bytes)):
        raise ctx.fail("devices", f"expected an array of tables, got {type(items).__name__}")
    specs: list[DeviceSpec] = []
    seen_ids: dict[str, int] = {}
    seen_channels: dict[str, str] = {}
    for i, item in enumerate(items):
        path = f"devices[{i}]"
        if not isinstance(item, Mapping):
            raise ctx.fail(path, f"expected a table, got {type(item).__name__}")
        spec = _parse_device(ctx, item, path, where, check_files)
        if spec.id in seen_ids:
            raise ctx.fail(f"{path}.id", f"duplicate device id {spec.id!r} "
                                         f"(also devices[{seen_ids[spec.id]}])")
        seen_ids[spec.id] = i
        for ch in spec.channels:
            if ch.name in seen_channels:
                raise ctx.fail(f"{path}.channels", f"channel {ch.name!r} is also fed by device "
                                                   f"{seen_channels[ch.name]!r}")
            seen_channels[ch.name] = spec.id
        specs.append(spec)
    return specs


def _parse_device(ctx: _Ctx, item: Mapping[str, Any], path: str, where: str,
                  check_files: bool = True) -> DeviceSpec:
    kind = ctx.get(item, "kind", path, str)
    if kind not in KINDS:
        raise ctx.fail(f"{path}.kind", f"unknown kind {kind!r} (expected one of {', '.join(KINDS)})")
    ctx.unknown(item, _DEVICE_KEYS[kind], path)
    dev_id = ctx.get(item, "id", path, str)
    if not dev_id.strip():
        raise ctx.fail(f"{path}.id", "must not be empty")
    rate = ctx.number(item, "poll_hz" if kind in modbus.KINDS else "rate_hz", path, positive=True)
    block_size = ctx.get(item, "block_size", path, int, 100)
    if block_size < 1:
        raise ctx.fail(f"{path}.block_size", f"must be >= 1, got {block_size}")
    family = ("serial" if kind in ("serial", "sim_serial") else
              "modbus" if kind in modbus.KINDS else
              "canopen" if kind in canopen_keys.KINDS else "can")
    kw: dict[str, Any] = {"frames": ctx.get(item, "frames", path, bool, False)}
    if kind in ("sim_serial", "sim_can"):
        pace = ctx.number(item, "pace", path, None, positive=True)
        kw["pace"] = pace
    if family == "serial":
        if kind == "serial":
            kw["port"] = ctx.get(item, "port", path, str)
        kw["baudrate"] = ctx.get(item, "baudrate", path, int, 115200)
        if kw["baudrate"] < 1:
            raise ctx.fail(f"{path}.baudrate", f"must be >= 1, got {kw['baudrate']}")
        protocol = ctx.get(item, "protocol", path, str)
        if protocol not in PROTOCOLS:
            raise ctx.fail(f"{path}.protocol", f"unknown protocol {protocol!r} "
                                               f"(expected one of {', '.join(PROTOCOLS)})")
        kw["protocol"] = protocol
        for key, proto in _PROTOCOL_KEYS.items():
            if key in item and proto != protocol:
                raise ctx.fail(f"{path}.{key}", f"only for protocol {proto!r} (this device: "
                                                f"{protocol!r})")
        kw["max_line"] = ctx.get(item, "max_line", path, int, 256)
        if kw["max_line"] < 8:
            raise ctx.fail(f"{path}.max_line", f"must be >= 8, got {kw['max_line']}")
    elif family in ("can", "canopen"):  # modbus: its keys are read with its registers
        default_if = "virtual" if kind == "sim_can" else ...
        default_ch = f"bridgeid-{dev_id}" if kind == "sim_can" else ...
        kw["interface"] = ctx.get(item, "interface", path, str, default_if)
        kw["can_channel"] = ctx.get(item, "channel", path, str, default_ch)
        kw["bitrate"] = ctx.get(item, "bitrate", path, int, None)
        if family == "canopen":
            kw.update(canopen_keys.device_keywords(ctx, item, path, where, check_files))
        else:
            kw["j1939"] = ctx.get(item, "j1939", path, bool, False)
        dbc = ctx.get(item, "dbc", path, str, DEFAULT_DBC)
        dbc_path = Path(site_relative(dbc, where))
        if check_files and not dbc_path.is_file():
            raise ctx.fail(f"{path}.dbc", f"DBC file {str(dbc_path)!r} not found")
        kw["dbc"] = str(dbc_path)
        opts = ctx.get(item, "bus_options", path, dict, {})
        for key, value in opts.items():
            if not isinstance(value, (str, int, float, bool)):
                raise ctx.fail(f"{path}.bus_options.{key}", "expected a string, number or bool, "
                                                            f"got {type(value).__name__}")
        kw["bus_options"] = dict(opts)
    raw_channels = ctx.get(item, "channels", path, list, what="array of tables")
    if not raw_channels:
        raise ctx.fail(f"{path}.channels", "needs at least one channel")
    default_unit = _default_unit(family, kw, check_files)
    channels = tuple(_parse_channel(ctx, c, f"{path}.channels[{j}]", family, default_unit)
                     for j, c in enumerate(raw_channels))
    if family == "modbus":
        kw.update(modbus.device_keywords(ctx, item, path, raw_channels))
    if family == "canopen":
        channels = canopen_keys.resolve(ctx, channels, kw["canopen"], path, rate, check_files)
    if family == "serial":
        kw["serial_format"] = serial_formats.device_format(
            item, where, path, kw["protocol"], [ch.head for ch in channels], kind == "sim_serial")
    _check_channels(ctx, channels, path, family, kw.get("protocol", ""),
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


def _parse_channel(ctx: _Ctx, item: Any, path: str, family: str,
                   default_unit: DeviceUnit) -> ChannelSpec:
    if not isinstance(item, Mapping):
        raise ctx.fail(path, f"expected a table, got {type(item).__name__}")
    ctx.unknown(item, _CHANNEL_KEYS[family], path)
    name = ctx.get(item, "name", path, str)
    if not _CHANNEL_RE.match(name):
        raise ctx.fail(f"{path}.name", f"channel name {name!r} is not '<quantity>:<id>' "
                                       "(e.g. 'w:s4')")
    scale = ctx.number(item, "scale", path, 1.0)
    if scale == 0.0:
        raise ctx.fail(f"{path}.scale", "must not be 0")
    offset = ctx.number(item, "offset", path, 0.0)
    rng = None
    if "range" in item:
        r = item["range"]
        if (not isinstance(r, list) or len(r) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in r)):
            raise ctx.fail(f"{path}.range", f"expected [lo, hi] numbers, got {r!r}")
        lo, hi = float(r[0]), float(r[1])
        if not lo < hi:
            raise ctx.fail(f"{path}.range", f"needs lo < hi, got {r!r}")
        rng = (lo, hi)
    if not name.startswith("axle:"):
        cu = channel_unit(item, ctx.where, path, name, UNITS_BY_PREFIX.get(name.split(":")[0], ""),
                          scale if "scale" in item else None, offset, default_unit)
        scale, offset, label, unit = cu.scale, cu.offset, cu.label, cu.unit
    else:
        label, unit = ctx.get(item, "units", path, str, ""), ""
    kw: dict[str, Any] = {}
    if family == "serial":
        head = ctx.get(item, "head", path, int, 0)
        if not 0 <= head <= 255:
            raise ctx.fail(f"{path}.head", f"must be 0..255, got {head}")
        kw["head"] = head
    elif family == "canopen":
        kw.update(canopen_keys.channel_keywords(ctx, item, path))
    elif family == "can":
        kw["message"] = ctx.get(item, "message", path, str)
        kw["signal"] = ctx.get(item, "signal", path, str)
        kw["counter"] = ctx.get(item, "counter", path, str, "")
        kw["period_ms"] = ctx.number(item, "period_ms", path, None, positive=True)
    return ChannelSpec(name=name, scale=scale, offset=offset, range=rng, units=label, unit=unit,
                       **kw)


def _check_channels(ctx: _Ctx, channels: tuple[ChannelSpec, ...], path: str, family: str,
                    protocol: str, dbc: str, rate_hz: float) -> None:
    names: dict[str, int] = {}
    for j, ch in enumerate(channels):
        if ch.name in names:
            raise ctx.fail(f"{path}.channels[{j}].name", f"duplicate channel {ch.name!r}")
        names[ch.name] = j
    if family == "serial":
        heads: dict[int, int] = {}
        for j, ch in enumerate(channels):
            if ch.is_event:
                raise ctx.fail(f"{path}.channels[{j}].name", "serial devices feed sample "
                                                             "channels only")
            if ch.head in heads:
                raise ctx.fail(f"{path}.channels[{j}].head", f"head {ch.head} already used by "
                                                             f"channels[{heads[ch.head]}]")
            heads[ch.head] = j
        if protocol in ("plain", "plain_ts") and len(channels) != 1:
            raise ctx.fail(f"{path}.channels", f"protocol {protocol!r} carries one channel, "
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
        raise ctx.fail(f"{path}.dbc", f"cannot load DBC {dbc!r}: {exc}") from exc
    for j, ch in enumerate(channels):
        try:
            msg = db.get_message_by_name(ch.message)
        except KeyError:
            raise ctx.fail(f"{path}.channels[{j}].message",
                           f"no message {ch.message!r} in {dbc}") from None
        if ch.signal not in {s.name for s in msg.signals}:
            raise ctx.fail(f"{path}.channels[{j}].signal",
                           f"no signal {ch.signal!r} in message {ch.message!r} of {dbc}")
    can_timing.check_timing(ctx, db, channels, path, rate_hz)


def load_devices_toml(path: str | Path) -> list[DeviceSpec]:
    """Read ``[[devices]]`` from a TOML file (convenience for tools and tests)."""
    import tomllib

    p = Path(path)
    try:
        with p.open("rb") as f:
            doc = tomllib.load(f)
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML: {exc}") from exc
    return parse_devices(doc.get("devices", []), str(p))

