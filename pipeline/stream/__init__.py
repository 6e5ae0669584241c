"""Streaming stages: alignment (align), running integrals (integrator), baseline and noise
(baseline), passage detection (the detect package), window assembly (windows) and the
streaming identifier that runs them block by block (identifier).

Each stage is an object owning explicit state (``update(...) -> self`` and named results) with a
pure batch twin, and gives the batch result whatever the block sizes (see tests/test_stream_*.py).
"""
