"""Demo coverage: ``python -m benchmarks.bench_demo_coverage [--seeds N] [--first S]``; prints
figures, asserts nothing.

The demo's configuration (pipeline/sites/demo.toml: three passages, laser and LVDT, two axle
detectors) simulated with seeds S … S+N−1 and streamed in-process through the PassagePipeline
(blocks of 50 samples, axle hits and the acquisition's vehicle events once the data have
reached them; no Zenoh, no serial/CAN framing). Per seed: each passage's error against the
simulated EI, in % and in its reported σ; then the mean error with its standard error, the RMS
of z, ±2σ coverage, and how many seeds have all three passages within 2σ.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pipeline.sim.streams import passage_series
from tests.support.streamed_demo import demo_site, stream


def demo_passages(seed: int) -> list[tuple[float, float]]:
    """(relative error, z) of each identified passage of the demo simulated with ``seed``."""
    site = demo_site(seed=seed)
    series = passage_series(site)
    pipe = stream(site, series)
    EI = series.recording.EI
    return [((r["EI"] - EI) / EI, (r["EI"] - EI) / r["EI_std"]) for r in pipe.results
            if r.get("stage") == "identify" and r["status"] == "ok"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=60)
    ap.add_argument("--first", type=int, default=100)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    errors, zs, all_within = [], [], 0
    for seed in range(args.first, args.first + args.seeds):
        got = demo_passages(seed)
        print(f"seed {seed}: " + "  ".join(f"{e:+.4%} ({z:+.2f}σ)" for e, z in got), flush=True)
        errors += [e for e, _ in got]
        zs += [z for _, z in got]
        all_within += len(got) == 3 and all(abs(z) <= 2 for _, z in got)
    e, z = np.array(errors), np.array(zs)
    print(f"{len(z)} passages over {args.seeds} seeds: mean error {e.mean():+.4%} ± "
          f"{e.std(ddof=1) / np.sqrt(e.size):.4%}, mean z {z.mean():+.3f} ± "
          f"{z.std(ddof=1) / np.sqrt(z.size):.3f}, RMS z {np.sqrt(np.mean(z**2)):.3f}, ±2σ "
          f"coverage {np.mean(np.abs(z) <= 2):.1%}, largest z {z.max():+.2f}; all three within "
          f"2σ on {all_within}/{args.seeds} seeds; {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
