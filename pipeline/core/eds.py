"""A CANopen node's transmit PDOs, read from its EDS/DCF with the ``canopen`` package, as a
cantools database the CAN adapter decodes like a DBC.

``canopen.import_od(eds, node_id)`` parses the file (``$NODEID`` resolved); the node's TPDO
communication (0x1800..) and mapping (0x1A00..) records are read from the object dictionary,
not over SDO (``tpdo.read(from_od=True)``: a DCF's ParameterValue where it has one, else the
EDS default). Every enabled TPDO becomes one message: frame id its COB-ID, named as canopen
names it (``TxPDO1_node5``), one little-endian signal per mapped object, named by the object
(``"Displacement 1"``; a sub-object ``"Record.Sub"``), integer or float as its data type, its
raw value unscaled. The message's cycle time is the TPDO's event timer (ms) for the
event-driven transmission types 254/255, so the CAN adapter counts lost frames by the period
(``pipeline/core/dbc``'s ``message_timing``) unless a mapped counter object is named.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

#: an object named by index (and subindex) instead of its name: "0x2000", "0x2001:02"
_INDEX_RE = re.compile(r"^0x([0-9A-Fa-f]{1,4})(?::(?:0x)?([0-9A-Fa-f]{1,2}))?$")


class EdsError(ValueError):
    """An EDS/DCF that cannot be read, or an object it does not transmit."""


@dataclass(frozen=True)
class MappedObject:
    """Where one object lies in the node's TPDOs: the message and signal that carry it."""

    message: str
    signal: str
    index: int
    subindex: int
    unit: str


@lru_cache(maxsize=16)
def _load(path: str, mtime_ns: int, node_id: int):
    import canopen
    import cantools
    from canopen import objectdictionary as odt
    from cantools.database.conversion import IdentityConversion

    try:
        od = canopen.import_od(path, node_id)
    except Exception as exc:  # canopen raises parser errors of many kinds
        raise EdsError(f"cannot read EDS/DCF {path!r}: {type(exc).__name__}: {exc}") from exc
    network = canopen.Network()  # never connected: it only lets the PDOs read themselves
    node = canopen.RemoteNode(node_id, od)
    network.add_node(node)
    try:
        node.tpdo.read(from_od=True)
    except Exception as exc:
        raise EdsError(f"{path}: cannot read the TPDO records: {exc}") from exc
    messages, objects = [], {}
    for pdo in node.tpdo.map.values():
        if not pdo.enabled or not pdo.map:
            continue
        signals = []
        for var in pdo.map:
            dt = var.od.data_type
            if dt not in odt.NUMBER_TYPES:
                raise EdsError(f"{path}: {pdo.name} maps {var.name!r}, which is not a number")
            signals.append(cantools.database.can.Signal(
                var.name, var.offset, var.length, byte_order="little_endian",
                is_signed=dt in odt.SIGNED_TYPES,
                conversion=IdentityConversion(is_float=dt in odt.FLOAT_TYPES),
                unit=var.od.unit or None))
            objects[var.name] = MappedObject(pdo.name, var.name, var.index, var.subindex,
                                             var.od.unit or "")
        periodic = pdo.trans_type is not None and pdo.trans_type >= 254 and pdo.event_timer
        messages.append(cantools.database.can.Message(
            frame_id=pdo.cob_id, name=pdo.name, length=(pdo.length + 7) // 8, signals=signals,
            cycle_time=pdo.event_timer if periodic else None,
            is_extended_frame=pdo.cob_id > 0x7FF))
    if not messages:
        raise EdsError(f"{path}: node {node_id} transmits no PDO with mapped objects")
    return cantools.database.can.Database(messages=messages), objects


def tpdo_database(path: str | Path, node_id: int):
    """The TPDOs of node ``node_id`` described by ``path`` (EDS or DCF) as a cantools Database
    (cached by path, modification time and node id). Raises EdsError."""
    p = os.path.abspath(path)
    try:
        mtime = os.stat(p).st_mtime_ns
    except OSError as exc:
        raise EdsError(f"cannot read EDS/DCF {str(path)!r}: {exc.strerror}") from None
    return _load(p, mtime, int(node_id))[0]


def find_object(path: str | Path, node_id: int, ref: str) -> MappedObject:
    """The TPDO message and signal that carry the object ``ref``: its name (``"Strain 1"``) or
    its index and subindex (``"0x2002"``, ``"0x2001:02"``). Raises EdsError naming the objects
    the node does transmit."""
    tpdo_database(path, node_id)
    objects = _load(os.path.abspath(path), os.stat(os.path.abspath(path)).st_mtime_ns,
                    int(node_id))[1]
    if ref in objects:
        return objects[ref]
    m = _INDEX_RE.match(ref.strip())
    if m:
        index, sub = int(m.group(1), 16), int(m.group(2) or "0", 16)
        for obj in objects.values():
            if (obj.index, obj.subindex) == (index, sub):
                return obj
    known = ", ".join(f"{name!r} (0x{o.index:04X}:{o.subindex:02X})"
                      for name, o in objects.items())
    raise EdsError(f"object {ref!r} is not mapped to a TPDO of node {node_id} in {path} "
                   f"(mapped: {known})")
