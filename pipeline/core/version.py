"""The version of bridgeid, for every layer (the face :mod:`pipeline` re-exports it)."""

__version__ = "0.1.0"
