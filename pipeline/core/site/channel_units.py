"""A device channel's unit, converted to SI when the site file is read.

``[[devices.channels]]`` may say in which unit the device sends (``unit = "mm"``); the value is
then converted with :func:`pipeline.core.units.convert` to the SI unit of the channel's family
(from the name's prefix: ``w:`` length, ``F:`` force, ``e:`` strain, ...)::

    si = raw · scale_u + offset_u + offset           (scale_u, offset_u from the unit)

A ``scale`` given beside a unit of the family's dimension must agree with it (else an error); a
unit of another dimension (``V`` for a strain gauge) makes ``scale`` its calibration. Without a
unit, ``scale`` is raw → SI as before. ``offset`` is in SI, added after the conversion.

The older key ``units`` was a label. It now means: the family's SI unit (``units = "m"``) -- a
label as before, ``scale`` stays raw → SI -- or any other unit, read as ``unit``; never both
keys. A device may say which unit it sends (a preset such as ``optoncdt``: mm; a CAN signal's
DBC unit): that is the default, and a declared unit that contradicts it is an error.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from pipeline.core import units
from pipeline.core.site.table import Table

#: channel table -> (unit the device sends for it, how that is known) or ("", "")
DeviceUnit = Callable[[Mapping[str, Any]], tuple[str, str]]


@dataclass(frozen=True)
class ChannelUnit:
    """raw → SI of one channel: ``si = raw · scale + offset``; ``label``: the SI unit label
    (``""`` = the family's default); ``unit``: the unit converted from (``""`` = none)."""

    scale: float
    offset: float
    label: str = ""
    unit: str = ""


def no_device_unit(_ch: Mapping[str, Any]) -> tuple[str, str]:
    return "", ""


def channel_unit(item: Mapping[str, Any], where: str, path: str, name: str, si_label: str,
                 scale: float | None, offset: float, device: DeviceUnit) -> ChannelUnit:
    """The channel's conversion (module docstring). ``scale`` None = not given; ``si_label``:
    the family's SI label (e.g. ``"m"``). Raises ConfigError ``<where>: <path>.<key>: why``."""
    t = Table(dict(item), where, path)
    unit = t.get("unit", str, "")
    legacy = t.get("units", str, "")
    key = "unit"
    if unit and legacy:
        t.fail(t.key("units"), "give 'unit' only ('units' is its older spelling)")
    if legacy:
        if legacy == si_label:  # the SI label of old: scale stays raw -> SI
            return ChannelUnit(1.0 if scale is None else scale, offset, legacy)
        unit, key = legacy, "units"
    declared = unit
    sent, how = device(item)
    if not unit and sent:
        unit, key = sent, f"unit ({how})"
    if not unit:
        return ChannelUnit(1.0 if scale is None else scale, offset)
    kind = units.kind_of(name)
    if kind is None:
        t.fail(f"{path}.{key}", f"no unit conversion for channel {name!r} (its prefix names no "
                                f"quantity family); give scale (raw -> {si_label or 'SI'})")
    conv = units.convert(unit, kind, what=f"{where}: {path}.{key}", scale=scale)
    if declared and sent:
        dev = units.convert(sent, kind, what=f"{where}: {path}")
        if (dev.scale, dev.offset) != (conv.scale, conv.offset):
            t.fail(f"{path}.{key}", f"{declared!r} contradicts the device: {how}")
    return ChannelUnit(conv.scale, conv.offset + offset, "", unit)


def dbc_units(dbc: str) -> DeviceUnit:
    """Channel table -> the unit of its DBC signal (``message``, ``signal``), from cantools."""
    from pipeline.core.dbc import load_dbc  # cantools is imported only for CAN devices

    try:
        db = load_dbc(dbc)
    except Exception:  # noqa: BLE001 - the device check reports a DBC that does not load
        return no_device_unit

    def unit_of(ch: Mapping[str, Any]) -> tuple[str, str]:
        try:
            sig = db.get_message_by_name(ch.get("message")).get_signal_by_name(ch.get("signal"))
        except (KeyError, TypeError):
            return "", ""  # a missing message or signal is reported by the device check
        return sig.unit or "", f"DBC signal {ch.get('signal')!r} is in {sig.unit!r}"
    return unit_of
