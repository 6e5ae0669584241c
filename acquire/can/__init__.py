"""CAN sensors read with python-can and decoded with a DBC database (cantools).

:class:`CanAdapter` (:mod:`.adapter`) reads any python-can bus; :class:`SimulatedCanNode`
(:mod:`.simulated`) sends DBC-encoded frames on python-can's virtual bus, and
:class:`SlcanPtyNode` presents an slcan adapter on a pty, for tests and the demo.
"""

from acquire.can.adapter import CanAdapter
from acquire.can.simulated import SimCanAdapter, SimulatedCanNode, SlcanPtyNode

__all__ = ["CanAdapter", "SimCanAdapter", "SimulatedCanNode", "SlcanPtyNode"]
