"""Serial instrument formats described in the site file, validated before anything starts.

Two descriptions cover instruments without code of their own (the parsers are in
``acquire/serial/ascii.py`` and ``acquire/serial/frames.py``):

``ascii`` -- one record per line, read by a Python regular expression::

    protocol = "ascii"
    pattern = '([-+]?\\d+(?:[.,]\\d+)?)\\s*mm'   # group k (1-based) = the channel with head k-1
    decimal = ","                              # optional, "." (default) or ","
    timestamp_group = 2                        # optional: a device time field, in s
    terminator = ";"                           # optional: a record end besides CR / LF
    sim_format = "{0} mm\\r\\n"                  # what a simulated device prints (sim_serial:
                                               # required; serial: for `bridgeid rehearse`)

  Records end at CR, LF or ``terminator``; spaces and tabs around a record are stripped and the
  pattern must match the whole record (``re.fullmatch``). The value groups are the capturing
  groups other than ``timestamp_group``, in order: the j-th (0-based) feeds the channel with
  ``head = j``; every value group must feed a channel (write ``(?:...)`` for a group that is
  not a value). A group's text must be a decimal number ``[+-]digits[<decimal>digits][e±N]``.

``frame`` -- fixed-length binary frames (``[devices.frame]``)::

    [devices.frame]
    length = 8                  # bytes per frame
    sync = [0xAA, 0x55]         # bytes at the frame's start (optional)
    flag_mask = 0xC0            # high bits of every byte that are flags, not data (optional)
    flags = [0x00, 0x40, 0x80]  # per byte, the flag bits it must carry (with flag_mask)
    checksum = "crc8"           # none | xor | sum8 | crc8 | crc16_modbus, in the last byte(s)
    checksum_start = 2          # first byte covered (default: after sync); ends before it
    [[devices.frame.fields]]    # field k feeds the channel with head k
    offset = 2                  # byte offset in the frame
    width = 2                   # bytes
    signed = true               # two's complement over the field's data bits
    byte_order = "little"       # little | big
    error_above = 65520         # optional: raw values above are device error codes ("alarm")

  A byte carries ``8 - popcount(flag_mask)`` data bits (its low bits); a field's value is its
  bytes' data bits, the least significant byte first for ``little``. Checksums: ``xor`` and
  ``sum8`` (mod 256) of the covered bytes; ``crc8`` = CRC-8/SMBUS (poly 0x07, init 0, as the
  ``binary`` protocol); ``crc16_modbus`` = CRC-16/MODBUS (poly 0xA001 reflected, init 0xFFFF,
  low byte first; check value of ``b"123456789"`` is 0x4B37).

Presets (``protocol = "<name>"``, no ``[devices.frame]``):

``optoncdt`` -- Micro-Epsilon optoNCDT ILD 1320/1420 RS422 output (manual "optoNCDT 1420",
  §8.2 "Measurement Data Format" and §7.5.2.1 "Values, Ranges"): each output value is three
  bytes sent L, M, H, told apart by their two top bits -- L = ``00 D5..D0``, M = ``01
  D11..D6``, H = ``10 D17..D12`` (H = ``11`` marks an additional output value, which this preset
  does not read). The distance (without mastering) is the 16-bit digital value ``x``::

      d [mm] = (102 / 65520 · x − 1) · MR / 100,     x ∈ [0, 65520]  →  d ∈ [−0.01 MR, 1.01 MR]

  with ``MR = measuring_range_mm`` (a device key). Values above 65520 are the sensor's error
  codes (18 bit: 262075 data rate too high, 262076 no peak, 262077 peak before the measuring
  range, 262078 peak behind it, 262080 not computable, 262081 peak too large, 262082 laser off)
  and are rejected as ``"alarm"``. The channel's value is in mm (its unit defaults to ``mm``).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

from pipeline.core.site.schema import NUM, Key, declare
from pipeline.core.site.table import Table

CHECKSUMS = {"none": 0, "xor": 1, "sum8": 1, "crc8": 1, "crc16_modbus": 2}
PRESETS = ("optoncdt",)
#: the optoNCDT 16-bit distance range (ILD 1420 manual §7.5.2.1)
OPTONCDT_MAX = 65520
_NUMBER = {".": r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?",
           ",": r"[+-]?(?:\d+(?:,\d*)?|,\d+)(?:[eE][+-]?\d+)?"}


FRAME = declare(
    "devices.frame", "A fixed-length binary frame (`protocol = \"frame\"`); it needs sync "
    "bytes, flag bits or a checksum to find its start.",
    Key("length", int, unit="byte", doc="bytes per frame, 1..256"),
    Key("sync", list, [], doc="bytes at the frame's start, 0..255 each"),
    Key("flag_mask", int, 0, doc="high bits of every byte that are flags: 0, 0x80, 0xC0, 0xE0, "
        "0xF0"),
    Key("flags", list, [], doc="per byte, the flag bits it must carry (with flag_mask)"),
    Key("checksum", str, "none", choices=tuple(CHECKSUMS), doc="in the last byte(s)"),
    Key("checksum_start", int, None, default_doc="after sync", doc="first byte covered"),
    Key("fields", list, doc="the fields ([[devices.frame.fields]]); field k feeds head k"),
)
FIELD = declare(
    "devices.frame.fields", "One integer field of a frame.",
    Key("offset", int, unit="byte", doc="byte offset in the frame"),
    Key("width", int, unit="byte", doc="bytes (≤ 48 data bits)"),
    Key("signed", bool, False, doc="two's complement over the field's data bits"),
    Key("byte_order", str, "little", doc="'little' or 'big'"),
    Key("error_above", NUM, None, doc="raw values above are device error codes (alarm)"),
    array=True,
)


@dataclass(frozen=True)
class AsciiFormat:
    """A validated ``ascii`` description (see the module docstring)."""

    pattern: str
    decimal: str = "."
    timestamp_group: int | None = None
    terminator: str = ""
    sim_format: str = ""
    n_groups: int = 1

    @property
    def value_groups(self) -> tuple[int, ...]:
        """Group numbers of heads 0, 1, ... (the groups other than ``timestamp_group``)."""
        return tuple(g for g in range(1, self.n_groups + 1) if g != self.timestamp_group)


@dataclass(frozen=True)
class FrameField:
    """One integer field of a frame; ``value = raw · factor + zero`` in the device's unit."""

    offset: int
    width: int
    signed: bool = False
    byte_order: str = "little"
    error_above: int | None = None
    factor: float = 1.0
    zero: float = 0.0


@dataclass(frozen=True)
class FrameFormat:
    """A validated fixed-length frame (see the module docstring); ``unit``: the unit of the
    fields' values as the preset defines them ("" = as the channel declares)."""

    length: int
    fields: tuple[FrameField, ...]
    sync: bytes = b""
    flag_mask: int = 0
    flags: tuple[int, ...] = ()
    checksum: str = "none"
    checksum_start: int = 0
    unit: str = ""

    @property
    def data_bits(self) -> int:
        return 8 - self.flag_mask.bit_count()

    @property
    def checksum_width(self) -> int:
        return CHECKSUMS[self.checksum]


def optoncdt(measuring_range_mm: float) -> FrameFormat:
    """The optoNCDT ILD 1320/1420 preset (module docstring): x → mm over the measuring range."""
    mr = float(measuring_range_mm)
    field = FrameField(0, 3, error_above=OPTONCDT_MAX, factor=102.0 / OPTONCDT_MAX * mr / 100.0,
                       zero=-mr / 100.0)
    return FrameFormat(length=3, fields=(field,), flag_mask=0xC0, flags=(0x00, 0x40, 0x80),
                       unit="mm")


def preset_unit(protocol: str):  # -> channel_units.DeviceUnit
    """The unit a protocol's values come in, for channels that declare none."""
    sent = {"optoncdt": "mm"}.get(protocol, "")
    return lambda _ch: (sent, f"protocol {protocol!r} sends {sent}")


def device_format(item: dict[str, Any], where: str, path: str, protocol: str,
                  heads: list[int], simulated: bool) -> AsciiFormat | FrameFormat | None:
    """The description of a serial device's ``protocol`` (None for the built-in ones), its
    heads checked against it: value group / field k feeds the channel with head k."""
    t = Table(item, where, path)
    if protocol == "ascii":
        fmt: AsciiFormat | FrameFormat = parse_ascii(item, where, path, len(heads), simulated)
        n, what = len(fmt.value_groups), "value groups of pattern"
    elif protocol == "frame":
        fmt = parse_frame(t.get("frame", dict), where, t.key("frame"))
        n, what = len(fmt.fields), "frame.fields"
        if n != len(heads):
            t.fail(t.key("frame.fields"), f"{n} field(s) for {len(heads)} channel(s); field k "
                                          "feeds the channel with head k")
    elif protocol == "optoncdt":
        fmt = optoncdt(t.get("measuring_range_mm", NUM, positive=True))
        n, what = 1, "the optoNCDT distance"
        if len(heads) != 1:
            t.fail(t.key("channels"), f"protocol 'optoncdt' carries one channel, got {len(heads)}")
    else:
        return None
    for j, head in enumerate(heads):
        if not head < n:
            t.fail(f"{path}.channels[{j}].head", f"must be 0..{n - 1} (index into the {n} {what}),"
                                                 f" got {head}")
    return fmt


def number_text(value: float, decimals: int, decimal: str = ".") -> str:
    """A number as an instrument prints it: fixed ``decimals``, ``decimal`` separator."""
    if math.isnan(value):
        return "nan"
    if math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return f"{value:.{decimals}f}".replace(".", decimal)


def record_end(terminator: str) -> re.Pattern:
    """The bytes that end an ``ascii`` record: CR, LF and ``terminator``."""
    return re.compile(b"[\r\n" + re.escape(terminator.encode("utf-8")) + b"]")


def number_pattern(decimal: str) -> re.Pattern:
    """A decimal number with ``decimal`` as separator (bytes)."""
    return re.compile(_NUMBER[decimal].encode("ascii"))


def parse_ascii(item: dict[str, Any], where: str, path: str, n_channels: int,
                simulated: bool) -> AsciiFormat:
    """Validate the ``ascii`` keys of a device table (unknown keys are checked by the caller)."""
    t = Table(item, where, path)
    pattern = t.get("pattern")
    try:
        rx = re.compile(pattern.encode("utf-8"))
    except re.error as exc:
        t.fail(t.key("pattern"), f"not a valid regular expression: {exc}")
    decimal = t.get("decimal")
    if decimal not in _NUMBER:
        t.fail(t.key("decimal"), f'must be "." or ",", got {decimal!r}')
    ts = t.get("timestamp_group")
    n = rx.groups
    if ts is not None and not 1 <= ts <= n:
        t.fail(t.key("timestamp_group"), f"must be a group of the pattern (1..{n}), got {ts}")
    values = n - (ts is not None)
    if values != n_channels:
        t.fail(t.key("pattern"), f"has {values} value group(s) (capturing groups other than "
                                 f"timestamp_group) for {n_channels} channel(s); each value "
                                 "group feeds the channel with head = its index (0-based); "
                                 "write (?:...) for a group that is not a value")
    term = t.get("terminator")
    if term and (len(term.encode("utf-8")) > 1 or term.isalnum() or term in ".,+-"):
        t.fail(t.key("terminator"), f"must be one punctuation byte such as ';', got {term!r}")
    sim_format = t.get("sim_format")
    fmt = AsciiFormat(pattern=pattern, decimal=decimal, timestamp_group=ts, terminator=term,
                      sim_format=sim_format, n_groups=n)
    if simulated and not sim_format:
        t.fail(t.key("sim_format"), "missing required key (what the simulated device prints, "
                                    "e.g. '{0} mm\\r\\n')")
    if sim_format:
        _check_sim_format(t, fmt, rx)
    return fmt


def sim_record(fmt: AsciiFormat, values: list[str], t_s: str) -> str:
    """One record the simulator prints: ``sim_format`` with ``{k}`` = channel k's text and
    ``{t}`` = the device time's text."""
    return fmt.sim_format.format(*values, t=t_s)


def _check_sim_format(t: Table, fmt: AsciiFormat, rx: re.Pattern) -> None:
    """What the simulator prints must be what the parser reads back."""
    k = len(fmt.value_groups)
    try:
        text = sim_record(fmt, [number_text(1.5, 3, fmt.decimal)] * k,
                          number_text(2.25, 3, fmt.decimal))
    except (IndexError, KeyError, ValueError) as exc:
        t.fail(t.key("sim_format"), f"cannot format {k} value(s) and t: {exc!r}")
    records = [r.strip(b" \t") for r in record_end(fmt.terminator).split(text.encode("utf-8"))]
    records = [r for r in records if r]
    m = rx.fullmatch(records[0]) if len(records) == 1 else None
    if m is None:
        t.fail(t.key("sim_format"), f"prints {text!r}, which is not one record the pattern "
                                    "matches")


def parse_frame(raw: Any, where: str, path: str) -> FrameFormat:
    """Validate a ``[devices.frame]`` table into a :class:`FrameFormat`."""
    t = Table(raw, where, path)
    length = t.get("length")
    if not 1 <= length <= 256:
        t.fail(t.key("length"), f"must be 1..256 bytes, got {length}")
    sync = bytes(_bytes(t, "sync", []))
    flag_mask = t.get("flag_mask")
    if flag_mask not in (0, 0x80, 0xC0, 0xE0, 0xF0):
        t.fail(t.key("flag_mask"), f"must be the high bits of a byte (0, 0x80, 0xC0, 0xE0, "
                                   f"0xF0), got {flag_mask:#x}")
    flags = tuple(_bytes(t, "flags", []))
    if flag_mask and len(flags) != length:
        t.fail(t.key("flags"), f"needs one entry per byte ({length}), got {len(flags)}")
    if not flag_mask and flags:
        t.fail(t.key("flags"), "needs flag_mask")
    for i, f in enumerate(flags):
        if f & ~flag_mask:
            t.fail(f"{t.key('flags')}[{i}]", f"{f:#x} has bits outside flag_mask {flag_mask:#x}")
    checksum = t.get("checksum")
    ck_width = CHECKSUMS[checksum]
    start = t.get("checksum_start", int, len(sync))
    body_end = length - ck_width
    if ck_width and not 0 <= start < body_end:
        t.fail(t.key("checksum_start"), f"must be in 0..{body_end - 1}, got {start}")
    if len(sync) > body_end:
        t.fail(t.key("sync"), f"{len(sync)} sync bytes do not fit a {length}-byte frame")
    if not (sync or flag_mask or ck_width):
        t.fail(t.path, "a frame needs sync bytes, flag bits or a checksum to find its start")
    bits = 8 - flag_mask.bit_count()
    fields = tuple(_field(ft, len(sync), body_end, bits) for ft in t.list_of_tables("fields"))
    if not fields:
        t.fail(t.key("fields"), "needs at least one field")
    used: dict[int, int] = {}
    for k, f in enumerate(fields):
        for b in range(f.offset, f.offset + f.width):
            if b in used:
                t.fail(f"{t.key('fields')}[{k}].offset", f"byte {b} is also in fields[{used[b]}]")
            used[b] = k
    t.done()
    return FrameFormat(length=length, fields=fields, sync=sync, flag_mask=flag_mask,
                       flags=flags, checksum=checksum, checksum_start=start)


def _bytes(t: Table, key: str, default: list) -> list[int]:
    values = t.get(key, list, default)
    for i, v in enumerate(values):
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 255:
            t.fail(f"{t.key(key)}[{i}]", f"expected a byte 0..255, got {v!r}")
    return list(values)


def _field(t: Table, lo: int, hi: int, bits: int) -> FrameField:
    offset = t.get("offset")
    width = t.get("width")
    if width < 1 or width * bits > 48:
        t.fail(t.key("width"), f"must be 1..{48 // bits} bytes ({bits} data bits each), "
                               f"got {width}")
    if offset < lo or offset + width > hi:
        t.fail(t.key("offset"), f"bytes {offset}..{offset + width - 1} are outside the data "
                                f"bytes {lo}..{hi - 1} (between sync and checksum)")
    signed = t.get("signed")
    order = t.get("byte_order")
    if order not in ("little", "big"):
        t.fail(t.key("byte_order"), f'must be "little" or "big", got {order!r}')
    err = t.get("error_above")
    t.done()
    return FrameField(offset=offset, width=width, signed=signed, byte_order=order,
                      error_above=None if err is None else int(err))
