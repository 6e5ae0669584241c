"""Throughput of the streaming integrator and detector: ``python -m benchmarks.bench_stream``.

16 channels × 1 kHz × 600 s (9.6 M samples, with a few synthetic passages) fed in 100-sample
blocks; each figure is the best of ``--repeat`` rounds (every measurement once per round, so
all see the same load), and is set against ``numpy.cumsum`` over the same (16, 600000) array.
Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pipeline.core.block import SampleBlock
from pipeline.stream.align import ChannelAligner
from pipeline.stream.detect.detector import DecayDetector
from pipeline.stream.detect.types import DetectParams
from pipeline.stream.integrator import RunningIntegrator
from tests.support.oracles import FullScanAligner
from tests.support.synth import SynthPassage, synth_record


def _best(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def _best_interleaved(fns: dict, repeat: int) -> dict[str, float]:
    """Best time of each function over ``repeat`` rounds, each round running every function
    once: on a shared machine the load changes between rounds, and a ratio of two bests taken
    in the same rounds compares like with like."""
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeat):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--channels", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--block", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    passages = [SynthPassage(t, 3.0) for t in np.arange(30.0, args.seconds - 60.0, 90.0)]
    rec = synth_record(0, args.seconds, passages, rate_hz=args.rate, n_response=args.channels)
    names = list(rec.channels)
    y = np.stack([rec.channels[c] for c in names])
    nch, n = y.shape
    total = nch * n
    blocks = [y[:, p:p + args.block] for p in range(0, n, args.block)]
    frames = [{c: y[k, p:p + args.block] for k, c in enumerate(names)}
              for p in range(0, n, args.block)]

    def run_integrator():
        integ = RunningIntegrator(args.rate, rec.t0_ns, nch)
        for b in blocks:
            integ.update(b)
        return integ

    params = DetectParams(f1_hz=3.0)
    fired = []

    def run_detector():
        det = DecayDetector(args.rate, rec.t0_ns, names, params)
        for f in frames:
            det.update(f)
        fired.append(det.fired)

    def run_detector_stacked():
        det = DecayDetector(args.rate, rec.t0_ns, names, params)
        for b in blocks:
            det.update_stacked(b)

    best = _best_interleaved({
        "cumsum": lambda: np.cumsum(y, axis=1),
        "int": run_integrator,
        "int_one": lambda: RunningIntegrator(args.rate, rec.t0_ns, nch).update(y),
        "det": run_detector,
        "det2": run_detector_stacked,
    }, args.repeat)
    t_cumsum, t_int, t_int_one = best["cumsum"], best["int"], best["int_one"]
    t_det, t_det2 = best["det"], best["det2"]

    print(f"data: {nch} channels x {args.rate:g} Hz x {args.seconds:g} s = {total / 1e6:.1f} M "
          f"samples, {len(blocks)} blocks of {args.block} samples")
    print(f"numpy.cumsum (one call)      : {t_cumsum * 1e3:8.1f} ms  "
          f"{total / t_cumsum / 1e6:8.1f} M samples/s")
    print(f"RunningIntegrator (blocks)   : {t_int * 1e3:8.1f} ms  "
          f"{total / t_int / 1e6:8.1f} M samples/s  ratio to cumsum {t_int / t_cumsum:5.2f}x")
    print(f"RunningIntegrator (one call) : {t_int_one * 1e3:8.1f} ms  "
          f"{total / t_int_one / 1e6:8.1f} M samples/s  ratio to cumsum {t_int_one / t_cumsum:5.2f}x")
    print(f"DecayDetector (dict blocks)  : {t_det * 1e3:8.1f} ms  "
          f"{total / t_det / 1e6:8.1f} M samples/s  ratio to cumsum {t_det / t_cumsum:5.2f}x"
          f"  ({fired[-1]} passages of {len(passages)} simulated)")
    print(f"DecayDetector (stacked)      : {t_det2 * 1e3:8.1f} ms  "
          f"{total / t_det2 / 1e6:8.1f} M samples/s  ratio to cumsum {t_det2 / t_cumsum:5.2f}x")
    print(f"real-time factor (integrator + detector): "
          f"{args.seconds / (t_int + t_det2):.0f}x")
    bench_aligner(args.block, args.rate, args.repeat)
    return 0


def bench_aligner(block: int, rate: float, repeat: int) -> None:
    """ChannelAligner cost per block, channels in round robin (one block each per round), for
    16 to 2048 channels; the full-scan variant shows what the shortcut saves."""
    print(f"ChannelAligner, {block}-sample blocks in round robin (µs per block):")
    for nch in (16, 256, 2048):
        names = [f"w:{i}" for i in range(nch)]
        rounds = max(4, 20_000 // nch)
        values = np.zeros(block)
        blocks = [SampleBlock(c, int(r * block * 1e9 / rate), rate, values, r)
                  for r in range(rounds) for c in names]
        cost = {}
        for label, cls in (("shortcut", ChannelAligner), ("full scan", FullScanAligner)):
            def run(cls=cls, names=names, blocks=blocks):
                al = cls(names, rate)
                for b in blocks:
                    al.update(b)
                    al.pop()
            cost[label] = _best(run, repeat) / len(blocks) * 1e6
        print(f"  {nch:5d} channels: {cost['shortcut']:8.1f} with the shortcut, "
              f"{cost['full scan']:8.1f} scanning every channel "
              f"({cost['full scan'] / cost['shortcut']:.0f}x)")


if __name__ == "__main__":
    raise SystemExit(main())
