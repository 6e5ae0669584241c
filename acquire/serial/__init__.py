"""Serial sensors (RS-232/RS-422/USB-serial) read with pyserial.

:class:`SerialAdapter` (:mod:`.adapter`) reads a port and turns its bytes into sample blocks
through a protocol parser: the built-in protocols (:mod:`.protocols`), the site file's ``ascii``
line format (:mod:`.ascii`) and fixed-length binary ``frame`` format (:mod:`.frames`).
:class:`SimulatedSerialSensor` (:mod:`.simulated`) speaks the same protocols on a real pty, for
tests, ``bridgeid demo`` and ``bridgeid simulate``.
"""

from acquire.serial.adapter import SerialAdapter
from acquire.serial.protocols import Conversion, Parser, ParseResult, make_parser
from acquire.serial.simulated import SimSerialAdapter, SimulatedSerialSensor

__all__ = ["Conversion", "ParseResult", "Parser", "SerialAdapter", "SimSerialAdapter",
           "SimulatedSerialSensor", "make_parser"]
