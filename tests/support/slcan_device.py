"""A simulated slcan USB-CAN adapter on a pty, in a process of its own:
``python -m tests.support.slcan_device --n N --rate HZ``. It prints its pty path, serves
DBC-encoded demo frames once the host opens the channel, and exits when its stdin closes."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from acquire.can.simulated import DEMO_CHANNELS, SlcanPtyNode, encode_frames


def demo_signals(n: int, rate_hz: float, seed: int) -> dict[str, np.ndarray]:
    """Deterministic test signals for DEMO_CHANNELS (m): a sine plus seeded noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate_hz
    return {"w:s1": 0.004 * np.sin(2 * np.pi * 2.0 * t) + 1e-4 * rng.standard_normal(n),
            "w:s2": -0.003 * np.sin(2 * np.pi * 3.0 * t) + 1e-4 * rng.standard_normal(n)}


def main(argv: list[str] | None = None) -> int:
    """Run an SlcanPtyNode with demo signals; print its pty path; exit
    when stdin closes."""
    p = argparse.ArgumentParser(prog="python -m tests.support.slcan_device",
                                description="serve demo frames as an slcan adapter on a pty")
    p.add_argument("--n", type=int, default=1000, help="samples")
    p.add_argument("--rate", type=float, default=1000.0, help="sample rate, Hz")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--pace", type=float, default=None, help="× real time (default: unpaced)")
    p.add_argument("--faults", default="", help="comma list i:kind, e.g. 10:unknown_id")
    args = p.parse_args(argv)
    faults = {int(k): v for k, v in (f.split(":") for f in args.faults.split(",") if f)}
    frames = encode_frames(demo_signals(args.n, args.rate, args.seed), DEMO_CHANNELS,
                           faults=faults)
    with SlcanPtyNode(frames, args.rate, args.pace) as node:
        print(node.port_path, flush=True)
        sys.stdin.read()  # the parent closes stdin to stop us
    return 0


if __name__ == "__main__":
    sys.exit(main())
