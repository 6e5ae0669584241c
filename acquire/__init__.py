"""bridgeid acquisition: device adapters (serial, CAN, simulated) that turn sensor output into
timestamped, numbered sample blocks and publish them."""
