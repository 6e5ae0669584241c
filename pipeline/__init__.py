"""bridgeid pipeline: the science core (structure models, static-substitute identification,
simulator) and the streaming stages (integrators, decay detection) that call it."""

__version__ = "0.1.0"
