"""A simulated CANopen node: the ``canopen`` package's own LocalNode fills its TPDOs from the
node's EDS, sample by sample, and the frames go out on a python-can bus like
:class:`~acquire.can.simulated.SimulatedCanNode`'s (virtual bus, stamped ``i / rate_hz`` from
the start, paced by ``pace``).

Encoding is canopen's (``PdoMap[...].raw = value``), independent of the cantools decoding of
the adapter: a test of one is a test of the other. A channel's raw value is
``(si - offset) / scale``, rounded for integer objects; a mapped object that no channel feeds
counts the samples (``start_counter + i`` modulo its width) when a channel names it as its
``counter``, else it is 0. Only TPDOs carrying a channel are sent, in COB-ID order.
``faults={i: "drop"}``: the frames of sample ``i`` are not sent.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import can
import canopen
import numpy as np
from canopen import objectdictionary as odt

from acquire.can.simulated import SimulatedCanNode
from acquire.canopen.adapter import CanopenAdapter, resolved
from acquire.sim_device import require_signals
from pipeline.core.site.devices import DeviceSpec

#: the node of the tests and the demo: two displacements in TPDO1 (10 ms), a strain gauge
#: and a sample counter in TPDO2 (10 ms)
NODE_EDS = str(Path(__file__).with_name("bridgeid_node.eds"))


def tpdo_frames(spec: DeviceSpec, signals: Mapping[str, np.ndarray], *,
                start_counter: int = 0, faults: Mapping[int, str] | None = None
                ) -> list[can.Message]:
    """Every TPDO frame of the simulated stream, in send order (see the module docstring)."""
    spec = resolved(spec)
    co = spec.canopen
    assert co is not None
    network = canopen.Network()  # never connected: the PDOs only need one to exist
    node = canopen.LocalNode(co.node_id, canopen.import_od(co.eds, co.node_id))
    network.add_node(node)
    node.tpdo.read(from_od=True)
    faults = dict(faults or {})
    for i, what in faults.items():
        if what != "drop":
            raise ValueError(f"unknown fault {what!r} at sample {i} (known: 'drop')")
    by_msg: dict[str, dict[str, np.ndarray]] = {}
    counters = {ch.counter for ch in spec.channels if ch.counter}
    lengths = set()
    for ch in spec.channels:
        x = np.asarray(signals[ch.name], dtype=np.float64)
        lengths.add(x.size)
        by_msg.setdefault(ch.message, {})[ch.signal] = x if ch.is_event else \
            (x - ch.offset) / ch.scale
    if len(lengths) != 1:
        raise ValueError(f"signals must all have one length, got {sorted(lengths)}")
    n = lengths.pop()
    maps = sorted((m for m in node.tpdo.map.values() if m.enabled and m.name in by_msg),
                  key=lambda m: m.cob_id)
    frames = []
    for i in range(n):
        if faults.get(i) == "drop":
            continue
        for pdo in maps:
            cols = by_msg[pdo.name]
            for var in pdo.map:
                integer = var.od.data_type not in odt.FLOAT_TYPES
                if var.name in cols:
                    v = cols[var.name][i]
                    var.raw = round(v) if integer else float(v)
                elif var.name in counters:
                    var.raw = (start_counter + i) % (1 << var.length)
                else:
                    var.raw = 0
            frames.append(can.Message(arbitration_id=pdo.cob_id, is_extended_id=False,
                                      data=bytes(pdo.data), timestamp=i / spec.rate_hz))
    return frames


class SimulatedCanopenNode(SimulatedCanNode):
    """Sends the TPDOs of ``spec`` (a canopen DeviceSpec) for ``signals`` (channel -> SI
    array) on a python-can bus (``bus_kwargs``, default the spec's interface and channel);
    ``pace``: None = as fast as possible, else × real time."""

    thread_name = "sim-canopen"

    def __init__(self, spec: DeviceSpec, signals: Mapping[str, np.ndarray],
                 bus_kwargs: Mapping[str, object] | None = None, pace: float | None = None, *,
                 start_counter: int = 0, faults: Mapping[int, str] | None = None) -> None:
        self.rate_hz = float(spec.rate_hz)
        self.pace = pace
        self.frames = tpdo_frames(spec, require_signals(spec, signals),
                                  start_counter=start_counter, faults=faults)
        kwargs = dict(bus_kwargs or {"interface": spec.interface, "channel": spec.can_channel})
        if kwargs.get("interface") == "virtual":
            kwargs.setdefault("preserve_timestamps", True)
        self.bus = can.Bus(**kwargs)
        self.sent = 0
        self._init_device()


__all__ = ["NODE_EDS", "CanopenAdapter", "SimulatedCanopenNode", "tpdo_frames"]
