"""Site-file keys of a ``kind = "canopen"`` device: a CANopen node whose TPDO mapping is read
from its EDS/DCF (``pipeline/core/eds.py``), on any python-can bus like a ``can`` device.

Example::

    [[devices]]
    id = "node5"
    kind = "canopen"
    interface = "socketcan"      # any python-can interface (virtual in tests, slcan, ...)
    channel = "can0"
    eds = "node5.eds"            # EDS or DCF; relative to this site file
    node_id = 5                  # resolves $NODEID in the file (COB-IDs 0x180 + 5, ...)
    rate_hz = 100.0              # must agree with the TPDO's event timer (10 ms here)
    [[devices.channels]]
    name = "w:s4"
    object = "Displacement 1"    # the object's name, or "0x2000" / "0x2001:02"
    unit = "mm"                  # raw object value in mm -> SI; scale, offset, range too
    # counter = "Sample counter" # a mapped object counting the TPDO's frames (lost frames)
    # period_ms = 10.0           # ... or the TPDO's period (default: its event timer)

Each channel becomes the CAN channel (TPDO message, object signal) of the database built from
the EDS, so every rule of the CAN adapter holds (``acquire/can/adapter.py``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import pipeline.core.site.can_timing as can_timing  # noqa: PLR0402
from pipeline.core.errors import ConfigError
from pipeline.core.site.paths import site_relative

KINDS = ("canopen",)


@dataclass(frozen=True)
class CanopenSettings:
    """The node: ``eds`` (absolute path of its EDS/DCF) and ``node_id`` (1..127)."""

    eds: str
    node_id: int


def device_keywords(ctx: Any, item: Mapping[str, Any], path: str, where: str,
                    check_files: bool) -> dict[str, Any]:
    """``canopen`` (:class:`CanopenSettings`) of a device table; the EDS must exist when
    ``check_files``."""
    import os

    eds = ctx.get(item, "eds", path, str)
    node_id = ctx.get(item, "node_id", path, int)
    if not 1 <= node_id <= 127:
        raise ctx.fail(f"{path}.node_id", f"CANopen node ids are 1..127, got {node_id}")
    eds_path = site_relative(eds, where)
    if check_files and not os.path.isfile(eds_path):
        raise ctx.fail(f"{path}.eds", f"EDS/DCF file {eds_path!r} not found")
    return {"canopen": CanopenSettings(eds_path, node_id)}


def channel_keywords(ctx: Any, item: Mapping[str, Any], path: str) -> dict[str, Any]:
    """A channel's object (kept as the ChannelSpec's ``signal`` until resolved), counter
    object and period."""
    obj = ctx.get(item, "object", path, str)
    if not obj.strip():
        raise ctx.fail(f"{path}.object", "must not be empty")
    return {"message": "", "signal": obj, "counter": ctx.get(item, "counter", path, str, ""),
            "period_ms": ctx.number(item, "period_ms", path, None, positive=True)}


def resolve(ctx: Any, channels: Sequence[Any], settings: CanopenSettings, path: str,
            rate_hz: float, check_files: bool) -> tuple[Any, ...]:
    """The channels with ``message``/``signal`` (and ``counter``) naming the TPDO and object
    that carry them, and the CAN timing checked (``can_timing``). Without ``check_files`` the
    objects stay as written; the adapter resolves them when it reads the EDS."""
    can_timing.check_timing_keys(ctx, channels, path)
    if not check_files:
        return tuple(channels)
    from pipeline.core.eds import EdsError, find_object, tpdo_database

    try:
        db = tpdo_database(settings.eds, settings.node_id)
    except EdsError as exc:
        raise ctx.fail(f"{path}.eds", str(exc)) from None
    out = []
    for j, ch in enumerate(channels):
        try:
            obj = find_object(settings.eds, settings.node_id, ch.signal)
        except EdsError as exc:
            raise ctx.fail(f"{path}.channels[{j}].object", str(exc)) from None
        counter = ch.counter
        if counter:
            try:
                cobj = find_object(settings.eds, settings.node_id, counter)
            except EdsError as exc:
                raise ctx.fail(f"{path}.channels[{j}].counter", str(exc)) from None
            if cobj.message != obj.message:
                raise ctx.fail(f"{path}.channels[{j}].counter",
                               f"{counter!r} is sent in {cobj.message}, the channel's object "
                               f"in {obj.message}")
            counter = cobj.signal
        out.append(replace(ch, message=obj.message, signal=obj.signal, counter=counter))
    try:
        can_timing.check_timing(ctx, db, out, path, rate_hz)
    except ConfigError as exc:  # said in the words of this kind's keys and file
        raise ConfigError(str(exc).replace("].message:", "].object:").replace(
            "GenMsgCycleTime", "event timer in the EDS")) from None
    return tuple(out)
