"""``bridgeid example seed``: the seed's worked examples."""

from __future__ import annotations


def run(args) -> int:
    from pipeline.app.examples.seed_bridge import main as seed_main

    return seed_main([])
