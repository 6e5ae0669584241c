"""CANopen adapter: the CAN adapter on a database built from the node's EDS/DCF.

The node's enabled TPDOs become messages and their mapped objects signals
(:func:`pipeline.core.eds.tpdo_database`); a channel names an object (``object`` in the site
file), which the site validator resolves to its (TPDO, object) pair. Everything else -- the
bus, lost-frame counting by a counter object or the TPDO's period, rejects, events, the time
base -- is the CAN adapter's (``acquire/can/adapter.py``). Frames of other nodes and of the
node's other COB-IDs (heartbeat, EMCY, SDO) are counted as ``unknown_id`` rejects.
"""

from __future__ import annotations

from dataclasses import replace

from acquire.can.adapter import CanAdapter
from pipeline.core.eds import EdsError, find_object, tpdo_database
from pipeline.core.errors import ConfigError
from pipeline.core.site.devices import DeviceSpec


def resolved(spec: DeviceSpec) -> DeviceSpec:
    """``spec`` with every channel's object resolved to its TPDO message and signal (a site
    read without its files leaves them as written). Raises ConfigError naming the device."""
    co = spec.canopen
    if co is None:
        raise ConfigError(f"device {spec.id!r}: kind 'canopen' needs an eds and a node_id")
    chans = []
    try:
        for ch in spec.channels:
            if ch.message:
                chans.append(ch)
                continue
            obj = find_object(co.eds, co.node_id, ch.signal)
            counter = find_object(co.eds, co.node_id, ch.counter).signal if ch.counter else ""
            chans.append(replace(ch, message=obj.message, signal=obj.signal, counter=counter))
    except EdsError as exc:
        raise ConfigError(f"device {spec.id!r}: {exc}") from None
    return replace(spec, channels=tuple(chans))


class CanopenAdapter(CanAdapter):
    """Registry kind ``canopen`` (see the module docstring)."""

    kind = "canopen"

    def __init__(self, spec: DeviceSpec) -> None:
        super().__init__(resolved(spec))

    def _database(self):
        co = self.spec.canopen
        assert co is not None
        try:
            return tpdo_database(co.eds, co.node_id)
        except EdsError as exc:
            raise ConfigError(f"device {self.id!r}: {exc}") from None
