"""CANopen nodes: TPDOs mapped from the node's EDS/DCF and decoded by the CAN adapter
(``adapter``); a simulated node sending its TPDOs with the canopen package (``simulated``)."""
